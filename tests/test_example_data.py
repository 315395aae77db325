"""The example data in data/ are what the commands of data/README.md write (so that anyone can
regenerate them), and they stay small. The README's examples on them (identify, calibrate --data,
...) are run by tests/test_readme.py."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.helpers import REPO, run_cli

DATA = REPO / "data"


def tracked(folder: Path, pattern: str) -> list[Path]:
    """The files under ``folder`` matching ``pattern`` that git tracks (what a clone ships; a run of the
    README's examples may leave other files there); every match when the tree is not a git clone."""
    r = subprocess.run(["git", "ls-files", "-z", "--", str(folder.relative_to(REPO))], cwd=REPO,
                       capture_output=True, text=True)
    found = sorted(folder.rglob(pattern))
    if r.returncode != 0 or not r.stdout:
        return found
    shipped = {REPO / f for f in r.stdout.split("\0") if f}
    return [p for p in found if p in shipped]
MAX_FILE_BYTES = 400_000  # "a few hundred kB at most" per record


def _regenerate_block() -> str:
    text = (DATA / "README.md").read_text("utf-8")
    m = re.search(r"## Regenerate.*?```bash\n(.*?)```", text, re.S)
    assert m, "data/README.md has no Regenerate block"
    return m.group(1)


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    names = path.read_text("utf-8").splitlines()[0].split(",")
    values = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: values[:, i] for i, n in enumerate(names)}


def test_example_files_are_small_and_in_the_contract_layout():
    files = tracked(DATA / "example-rig", "*.csv")
    assert {p.relative_to(DATA / "example-rig").as_posix() for p in files} >= {"prbs.csv", "chirp.csv"}
    assert any(p.parent.name == "steps" for p in files)
    for p in files + [DATA / "lab_record.csv", DATA / "own_stage_um.csv"]:
        assert p.stat().st_size <= MAX_FILE_BYTES, (p, p.stat().st_size)
    head = (DATA / "example-rig" / "prbs.csv").read_text("utf-8").splitlines()[0].split(",")
    assert head[:3] == ["time_s", "voltage_V", "position_m"]
    step = tracked(DATA / "example-rig" / "steps", "*.csv")[0].read_text("utf-8").splitlines()[0].split(",")
    assert step[:4] == ["time_s", "reference_m", "position_m", "voltage_V"]


def test_the_regenerate_commands_write_the_shipped_files(tmp_path):
    """Each nanocal line of data/README.md, run in a fresh folder, gives the shipped file (the same
    samples: equal time and DAC voltages, positions within one encoder count), and the Python
    snippets give the shipped lab_record.csv and own_stage_um.csv (positions in micrometres) from them; the
    fleet's generator gives data/fleet."""
    block = _regenerate_block()
    env = {"R": str(REPO / "nanocal" / "resources" / "virtual_rig.toml"), "D": "data/example-rig"}
    (tmp_path / "data" / "example-rig" / "steps").mkdir(parents=True)
    outs = []
    for line in block.splitlines():
        if not line.startswith("nanocal "):
            continue
        words = [re.sub(r"\$(\w+)", lambda m: env[m.group(1)], w) for w in shlex.split(line)]
        run_cli(words[1:] + ([] if words[1] == "new-model" else ["--no-report"]), tmp_path, check_rc=0, timeout=600)
        out = words[words.index("--out") + 1]
        if out.startswith("data/"):  # the others are intermediate files of a snippet
            outs.append(out)
    assert len(outs) == 6
    snippets = re.findall(r"python - <<'EOF'\n(.*?)\nEOF", block, re.S)
    assert len(snippets) == 2
    for snippet in snippets:
        subprocess.run([sys.executable, "-c", snippet], cwd=tmp_path, check=True, timeout=120)
    outs += ["data/lab_record.csv", "data/own_stage_um.csv"]
    fleet = [line for line in block.splitlines() if line.startswith("python tests/data/fleet/make_fleet.py ")]
    assert len(fleet) == 1  # (the fleet's own generator, not nanocal's: data/fleet/*/{identify,measured}.csv)
    args = shlex.split(fleet[0])[2:]
    subprocess.run([sys.executable, str(REPO / "tests" / "data" / "fleet" / "make_fleet.py"), *args], cwd=tmp_path,
                   check=True, timeout=600)
    outs += [str(p.relative_to(tmp_path)) for p in sorted((tmp_path / "data" / "fleet").glob("*/*.csv"))]
    shipped = sorted(str(p.relative_to(REPO)) for p in tracked(DATA, "*.csv") if p.name != "table_7_1.csv")
    assert sorted(outs) == shipped
    for rel in outs:
        new, old = _read_csv(tmp_path / rel), _read_csv(REPO / rel)
        assert list(new) == list(old), rel
        t, u, x = (("t_ms", "command", "encoder") if rel.endswith("lab_record.csv")
                   else ("time_s", "voltage_V", "position_m"))
        assert np.array_equal(new[t], old[t]) and np.array_equal(new[u], old[u]), rel
        count = 5e-9 * (1e6 if rel.endswith("_um.csv") else 1.0)  # one encoder count, in the file's unit
        assert np.max(np.abs(new[x] - old[x])) <= count * 1.001, rel
