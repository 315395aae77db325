"""The batch's acceptance (issue 35), marked slow (`pytest -m slow`): 16 stages of the independent fleet
generator (tests/data/fleet/make_fleet.py: a production spread of m, c, k; one with a loose end mass, one with
friction, one whose measured record a crashed logger cut), through the CLI on a local cluster and on an external
one (`dask scheduler` and `dask worker --nworkers 2`, started here), and the store on a second run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "data" / "fleet"))
import make_fleet  # noqa: E402

pytestmark = pytest.mark.slow
N = 16
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
DASK = Path(sys.executable).with_name("dask")


def _batch(folder: Path, *args: str) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, "-m", "nanocal", "batch", str(folder), "--json", "--no-report", *args],
                       capture_output=True, text=True, timeout=1800, env=ENV)
    assert p.returncode in (0, 1), p.stderr
    return p.returncode, json.loads(p.stdout)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet16") / "fleet"
    make_fleet.make(d, N, seed=7)  # stages 14, 15, 16: loose end mass, friction, crashed logger
    return d


@pytest.fixture(scope="module")
def local(fleet, tmp_path_factory):
    store = tmp_path_factory.mktemp("store") / "local.sqlite"
    return _batch(fleet, "--workers", "2", "--store", str(store)), store


def test_sixteen_stages_named_right_with_every_mass_within_1_percent(fleet, local):
    (code, out), _ = local
    assert code == 1  # one item failed; the others are kept
    by = {it["id"]: it for it in out["items"]}
    assert len(by) == N
    for i in range(1, N + 1):
        item, t = by[f"stage_{i:02d}"], json.loads((fleet / f"stage_{i:02d}" / "truth.json").read_text())
        if t["defect"] == "crashed_logger":
            assert item["status"] == "failed" and str(fleet / f"stage_{i:02d}" / "measured.csv") in item["error"]
            continue
        assert item["status"] == "done", item
        assert abs(item["physical"]["mass_kg"] / t["m_kg"] - 1) < 0.01, (item["id"], item["physical"], t["m_kg"])
        names = [e["effect"] for e in item["effects"]]
        expected = {None: [], "loose_end_mass": ["coupled_mass"], "friction": ["coulomb_friction"]}[t["defect"]]
        assert names == expected, (item["id"], names)
    flagged = {o["id"] for o in out["fleet"]["outliers"] if o["parameter"] == "effect"}
    assert flagged == {"stage_14", "stage_15"}


def test_a_second_run_takes_every_finished_item_from_the_store(fleet, local):
    (_, first), store = local
    code, again = _batch(fleet, "--workers", "2", "--store", str(store))
    assert code == 1 and again["engine"]["workers"] == 0  # nothing computed: no cluster was started
    assert [it["status"] for it in again["items"]] == ["stored" if it["status"] == "done" else "failed"
                                                       for it in first["items"]]


def test_an_external_cluster_gives_the_same_numbers(fleet, local, tmp_path):
    (_, first), _ = local
    sched_file = tmp_path / "scheduler.json"
    procs = [subprocess.Popen([str(DASK), "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                               "--no-dashboard"], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120
        while not sched_file.is_file() and time.monotonic() < deadline:  # (a file the scheduler writes, not a race)
            assert procs[0].poll() is None, "dask scheduler ended"
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"], env=ENV,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        code, out = _batch(fleet, "--scheduler", address, "--store", str(tmp_path / "ext.sqlite"))
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=60)
    assert code == 1 and out["engine"]["kind"] == "dask" and out["engine"]["address"] == address
    for a, b in zip(first["items"], out["items"]):
        assert (a["id"], a["status"], a["error"]) == (b["id"], b["status"], b["error"])
        if a["status"] == "done":
            assert a["physical"] == pytest.approx(b["physical"], rel=1e-9)
            assert [e["effect"] for e in a["effects"]] == [e["effect"] for e in b["effects"]]
