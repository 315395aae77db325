"""`nanocal batch` (CONTRACT rev. 4): the items of a folder on a local Dask cluster, the store, the fleet view.

The fleet is data/fleet (made by tests/data/fleet/make_fleet.py, an RK4 of its own that shares no code with
nanocal: four healthy stages of a production spread and one with a loose end mass), its truth.json beside each
record. The 16-stage acceptance batch and the external cluster are in tests/workflows/test_batch_slow.py.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nanocal
from nanocal.workflows.batch import ROBUST_Z_OUTLIER, fleet_view

ROOT = Path(__file__).resolve().parents[2]
FLEET = ROOT / "data" / "fleet"


def _truth(folder: Path, item: str) -> dict:
    return json.loads((folder / item / "truth.json").read_text())


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """data/fleet copied, with a sixth item whose measured record a crashed logger cut mid-line, batched once
    with a store: (folder, store, the result)."""
    d = tmp_path_factory.mktemp("fleet") / "fleet"
    shutil.copytree(FLEET, d)
    shutil.copytree(d / "stage_01", d / "stage_06")
    text = (d / "stage_06" / "measured.csv").read_text().splitlines()
    (d / "stage_06" / "measured.csv").write_text("\n".join(text[:1200]) + "\n" + text[1200][: len(text[1200]) // 2])
    store = d.parent / "batch.sqlite"
    return d, store, nanocal.batch(d, workers=2, store=store)


def test_the_fleet_is_named_right_and_its_masses_within_1_percent(fleet):
    d, _, res = fleet
    by = {it["id"]: it for it in res.items}
    assert [it["id"] for it in res.items] == [f"stage_{i:02d}" for i in range(1, 7)]
    for i in range(1, 6):
        it, t = by[f"stage_{i:02d}"], _truth(d, f"stage_{i:02d}")
        assert it["status"] == "done", it
        assert abs(it["physical"]["mass_kg"] / t["m_kg"] - 1) < 0.01, (it["id"], it["physical"], t["m_kg"])
        names = [e["effect"] for e in it["effects"]]
        if t["defect"] == "loose_end_mass":
            assert names == ["coupled_mass"], it
            me = it["effects"][0]["params"]["mass_kg"]
            assert abs(me / t["end_mass_kg"] - 1) < 0.05, (me, t["end_mass_kg"])
        else:
            assert names == [], it
    assert res.engine == {"kind": "local", "workers": 2, "address": None}


def test_a_broken_item_fails_alone_with_its_file_named(fleet):
    d, _, res = fleet
    bad = [it for it in res.items if it["status"] == "failed"]
    assert [it["id"] for it in bad] == ["stage_06"]
    assert str(d / "stage_06" / "measured.csv") in bad[0]["error"] and "\n" not in bad[0]["error"]


def test_the_outliers_name_the_effect_its_siblings_lack(fleet):
    _, _, res = fleet
    eff = [o for o in res.fleet["outliers"] if o["parameter"] == "effect"]
    assert [(o["id"], o["value"]) for o in eff] == [("stage_04", "coupled_mass")]
    assert res.fleet["n_finished"] == 5
    assert res.fleet["median"]["mass_kg"] == pytest.approx(
        float(np.median([it["physical"]["mass_kg"] for it in res.items if it["status"] == "done"])))


def test_a_second_run_takes_every_finished_item_from_the_store(fleet):
    d, store, res = fleet
    again = nanocal.batch(d, workers=2, store=store)
    assert [it["status"] for it in again.items] == ["stored"] * 5 + ["failed"]
    assert again.engine["workers"] == 0  # nothing computed: no cluster started
    for a, b in zip(res.items, again.items):
        assert a["physical"] == b["physical"] and a["effects"] == b["effects"] and a["error"] == b["error"]


def test_a_changed_input_is_computed_again(fleet, tmp_path):
    d0, store0, _ = fleet
    d = tmp_path / "f"
    shutil.copytree(d0, d, ignore=shutil.ignore_patterns("stage_02", "stage_03", "stage_04", "stage_05", "stage_06"))
    store = tmp_path / "s.sqlite"
    shutil.copy(store0, store)
    lines = (d / "stage_01" / "measured.csv").read_text().splitlines()
    (d / "stage_01" / "measured.csv").write_text("\n".join(lines[:-200]) + "\n")  # a shorter record: new SHA-256
    got = nanocal.batch(d, workers=1, store=store)
    assert [it["status"] for it in got.items] == ["done"]


def test_an_interruption_keeps_what_finished(fleet, tmp_path, monkeypatch):
    """Ctrl-C while items are in flight (here: raised as the first finished item is stored, deterministically):
    the batch stops, the cluster is closed, the store holds that item, and the next run computes only the rest."""
    from nanocal.report import store as store_mod

    d0, _, _ = fleet
    d = tmp_path / "f"
    shutil.copytree(d0, d, ignore=shutil.ignore_patterns("stage_04", "stage_05", "stage_06"))
    db = tmp_path / "s.sqlite"
    put = store_mod.BatchStore.put

    def put_then_interrupt(self, key, result):
        put(self, key, result)
        raise KeyboardInterrupt

    monkeypatch.setattr(store_mod.BatchStore, "put", put_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        nanocal.batch(d, workers=2, store=db)
    monkeypatch.setattr(store_mod.BatchStore, "put", put)
    with store_mod.BatchStore(db) as s:
        assert s.count() == 1
    got = nanocal.batch(d, workers=2, store=db)
    assert sorted(it["status"] for it in got.items) == ["done", "done", "stored"]


def test_the_fleet_view_by_hand():
    """Robust z = (x - median) / (1.4826 MAD), from eight items on; computed here by hand."""
    m = [1.0, 1.1, 0.9, 1.05, 0.95, 1.0, 1.02, 3.0]
    items = [{"id": f"s{i}", "status": "done", "effects": [], "physical": {"mass_kg": v, "damping_Ns_per_m": 1.0,
                                                                           "stiffness_N_per_m": 1.0}}
             for i, v in enumerate(m)]
    items[2]["effects"] = [{"effect": "coulomb_friction", "params": {}}]
    fl = fleet_view(items)
    # sorted: 0.9 0.95 1.0 1.0 1.02 1.05 1.1 3.0 -> median 1.01; |x - 1.01|: .09 .06 .01 .01 .01 .04 .09 1.99
    # -> sorted .01 .01 .01 .04 .06 .09 .09 1.99 -> MAD .05
    assert fl["median"]["mass_kg"] == pytest.approx(1.01)
    assert fl["spread"]["mass_kg"] == pytest.approx(1.4826 * 0.05)
    outs = {(o["id"], o["parameter"]): o for o in fl["outliers"]}
    assert set(outs) == {("s7", "mass_kg"), ("s2", "effect")}
    assert outs[("s7", "mass_kg")]["robust_z"] == pytest.approx((3.0 - 1.01) / (1.4826 * 0.05))
    assert (1.1 - 1.01) / (1.4826 * 0.05) < ROBUST_Z_OUTLIER  # the largest healthy one stays in


def test_the_cli_exits_1_with_the_failed_item_and_writes_the_report(fleet, tmp_path):
    d0, store0, _ = fleet
    d = tmp_path / "f"
    shutil.copytree(d0, d, ignore=shutil.ignore_patterns("stage_02", "stage_03", "stage_04", "stage_05"))
    shutil.copy(store0, d / "nanocal-batch.sqlite")  # the default store: FOLDER/nanocal-batch.sqlite
    rep = tmp_path / "rep"
    p = subprocess.run([sys.executable, "-m", "nanocal", "batch", str(d), "--json", "--report-dir", str(rep)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 1, p.stderr
    out = json.loads(p.stdout)
    assert [(it["id"], it["status"]) for it in out["items"]] == [("stage_01", "stored"), ("stage_06", "failed")]
    assert set(out) >= {"items", "fleet", "engine", "store"} and out["store"] == str(d / "nanocal-batch.sqlite")
    assert set(out["items"][0]) >= {"id", "status", "error", "physical", "effects", "fit_percent", "wall_s"}
    assert (rep / "run.json").is_file() and (rep / "report.html").is_file() and (rep / "fleet_spread.png").is_file()


@pytest.mark.parametrize("argv, needle", [
    (["--workers", "0"], "--workers"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler"),
])
def test_bad_options_are_refused_in_one_line(argv, needle, tmp_path):
    p = subprocess.run([sys.executable, "-m", "nanocal", "batch", str(FLEET), "--no-report", *argv],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and needle in p.stderr, p.stderr


def test_a_store_that_is_not_a_database_is_refused_and_kept(tmp_path):
    f = tmp_path / "notes.sqlite"
    f.write_text("my notes\n")
    p = subprocess.run([sys.executable, "-m", "nanocal", "batch", str(FLEET), "--no-report", "--store", str(f)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--store" in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert f.read_text() == "my notes\n"


def test_a_folder_without_items_is_refused(tmp_path):
    p = subprocess.run([sys.executable, "-m", "nanocal", "batch", str(tmp_path), "--no-report"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "sub-folder" in p.stderr, p.stderr


def test_rerun_replays_a_batch_with_a_store_of_its_own(fleet, tmp_path):
    d0, _, _ = fleet
    d = tmp_path / "f"
    shutil.copytree(d0, d, ignore=shutil.ignore_patterns("stage_03", "stage_04", "stage_05", "stage_06"))
    run = lambda *a: subprocess.run([sys.executable, "-m", "nanocal", *a], capture_output=True, text=True,
                                    timeout=600, cwd=tmp_path)
    p = run("batch", str(d), "--workers", "1", "--report-dir", "rep")
    assert p.returncode == 0, p.stderr
    p = run("rerun", "rep/run.json", "--report-dir", "again", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["identical"] is True, out
    assert (tmp_path / "again" / "nanocal-batch.sqlite").is_file()  # computed anew: not the folder's store


def test_a_sub_folder_without_records_is_not_an_item(tmp_path):
    """(the reports/ folder of runs started inside the batch folder, a notes folder)"""
    from nanocal.workflows.batch import find_items

    shutil.copytree(FLEET / "stage_01", tmp_path / "stage_01")
    (tmp_path / "reports" / "20261222T000000Z-batch-ab12").mkdir(parents=True)
    (tmp_path / "reports" / "20261222T000000Z-batch-ab12" / "run.json").write_text("{}")
    (tmp_path / "stage_02").mkdir()
    (tmp_path / "stage_02" / "measured.csv").write_text("time_s,voltage_V,position_m\n")
    items = find_items(tmp_path)
    assert [(it.id, [f.name for f in it.files]) for it in items] == [
        ("stage_01", ["identify.csv", "measured.csv"]), ("stage_02", ["measured.csv"])]
