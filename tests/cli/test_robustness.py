"""Robustness (issue 15, items 2 and 6 to 10): records whose output does not respond, bad input that
crashed inside (exit 1) instead of being refused (exit 2), concurrent runs, interrupts and what
killed runs leave behind.

The records whose truth nanocal did not choose are the devset's (a truth simulator that shares no
code with nanocal) and Silverbox (a real circuit); closed-loop records come from ``nanocal step``.
A noise-only position is the devset's voltage with a position that is noise (white, AR(1) or a
random walk), unrelated to it.
"""

from __future__ import annotations

import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter

from tests.cli.test_reliability import Held, _is_complete, _reports
from tests.helpers import TEST_DATA, run_cli, snapshot

DEVSET = TEST_DATA / "devset"
TIMEOUT = 900


def nanocal(args, cwd, rc=None):
    return run_cli(args, cwd, check_rc=rc, timeout=TIMEOUT)


def _devset(case: str, name: str) -> pd.DataFrame:
    with gzip.open(DEVSET / case / name, "rt") as f:
        return pd.read_csv(f)


def _noise(n: int, kind: str, seed: int, rms: float = 20e-9) -> np.ndarray:
    e = np.random.default_rng(seed).normal(0.0, rms, n)
    return {"white": e, "ar": lfilter([1.0], [1.0, -0.95], e), "walk": np.cumsum(e)}[kind]


def _refused(p, name: str) -> str:
    """Exit 2, one line starting 'error:' that names the file, no traceback."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert len(lines) == 1 and lines[0].startswith("error:") and name in lines[0], p.stderr
    return lines[0]


# ---- item 6: an output that does not respond is refused, a responding one never ---------------------------


@pytest.fixture(scope="module")
def step_records(tmp_path_factory):
    """Closed-loop step records of nanocal's own simulator (+0.5 mm, -0.3 mm)."""
    d = tmp_path_factory.mktemp("steps")
    nanocal(["step", "--target", "0.0005", "--out", "s5.csv", "--no-report"], d, 0)
    nanocal(["step", "--target", "-0.0003", "--out", "sm3.csv", "--no-report"], d, 0)
    return d


def test_every_devset_record_and_silverbox_respond():
    """The check never refuses a real record: every devset record (PRBS, low-pass bursts, each effect) and
    Silverbox explain far more than the same input shifted in time; the margin is printed in the assert."""
    from nanocal.analysis import response

    for f in sorted(DEVSET.glob("*/*.csv.gz")):
        d = _devset(f.parent.name, f.name)
        u, y = d["voltage_V"].to_numpy(), d["position_m"].to_numpy()
        t = response.response_test(u, y)
        rate = response.response_test(u[1:], np.diff(y))  # the drive without a spring integrates its input
        best = max(t.explained / t.noise_max, rate.explained / rate.noise_max)
        # far from the threshold (the Stribeck drive's closed-loop record, the least: 8 times it)
        assert best > 3 * response.MARGIN, (f, t, rate)
        assert response.check_response(u, y, 1000.0, str(f)) is not None


def test_noise_only_positions_are_all_refused():
    """60 noise-only positions of three kinds against a PRBS and a low-pass input: all refused (the chance
    level of the test is far below 1/60, see nanocal.analysis.response)."""
    from nanocal.analysis import response

    inputs = [_devset("none", "identify.csv.gz")["voltage_V"].to_numpy(),
              _devset("none", "measured.csv.gz")["voltage_V"].to_numpy()[:20000]]
    for u in inputs:
        for kind in ("white", "ar", "walk"):
            for seed in range(10):
                t = response.response_test(u, _noise(u.size, kind, seed))
                assert t.decided and not t.responds, (kind, seed, t)


def test_noise_only_positions_are_refused_by_the_position_and_by_its_increments():
    """The check's second chance for integrating plants (the position's increments) refuses noise too: 60
    noise-only positions (white, AR(1), random walk: a walk's increments are white) through check_response."""
    from nanocal.analysis import response
    from nanocal.errors import InputError

    u = _devset("none", "identify.csv.gz")["voltage_V"].to_numpy()
    for kind in ("white", "ar", "walk"):
        for seed in range(20):
            y = _noise(u.size, kind, seed)
            assert not response.response_test(u[1:], np.diff(y)).responds, (kind, seed)
            with pytest.raises(InputError, match="does not respond"):
                response.check_response(u, y, 1000.0, "noise.csv")


def test_closed_loop_records_respond_through_their_reference(step_records):
    """A closed-loop record's voltage follows its position through the controller, noise or not: what must
    respond is the position to the reference. Real step records pass, a noise position does not."""
    from nanocal import records
    from nanocal.analysis import response
    from nanocal.errors import InputError

    rec = records.read_record(step_records / "s5.csv", "closed")
    response.check_record(rec)
    ref, x = rec.reference_m, rec.position_m
    with pytest.raises(InputError, match="does not follow reference_m"):
        response.check_closed_loop(ref, _noise(x.size, "walk", 1), "noise.csv")


def _noise_copy(src: pd.DataFrame, path: Path, kind: str = "white", seed: int = 3) -> Path:
    """The record with its position replaced by noise of 1 um rms (as large as the devset's motion)."""
    d = src.copy()
    d["position_m"] = _noise(len(d), kind, seed, 1e-6 if kind == "white" else 1e-8)
    d.to_csv(path, index=False)
    return path


@pytest.mark.parametrize("case", ["identify", "diagnose", "prbs-test", "chirp-test", "tune-feedforward",
                                  "cross-coupling"])
def test_every_reading_command_refuses_a_noise_position(tmp_path, step_records, case):
    """exit 2, one line naming the file and saying the position does not respond, nothing written."""
    if case in ("tune-feedforward", "cross-coupling"):
        d = pd.read_csv(step_records / "s5.csv")
        if case == "cross-coupling":
            d["position_y_m"] = 0.0
        f = _noise_copy(d, tmp_path / "noise.csv", "walk")
    else:
        f = _noise_copy(_devset("none", "identify.csv.gz"), tmp_path / "noise.csv")
    args = {"identify": ["identify", f], "diagnose": ["diagnose", f], "prbs-test": ["prbs-test", "--measured", f],
            "chirp-test": ["chirp-test", "--measured", f], "tune-feedforward": ["tune-feedforward", f],
            "cross-coupling": ["cross-coupling", f]}[case]
    before = snapshot(tmp_path)
    line = _refused(nanocal(args, tmp_path), "noise.csv")
    assert "does not respond" in line or "does not follow" in line, line
    assert snapshot(tmp_path) == before


def test_calibrate_data_refuses_a_noise_prbs(tmp_path, step_records):
    data = tmp_path / "data"
    (data / "steps").mkdir(parents=True)
    _noise_copy(_devset("none", "identify.csv.gz"), data / "prbs.csv")
    _devset("none", "measured.csv.gz").to_csv(data / "chirp.csv", index=False)
    shutil.copy(step_records / "s5.csv", data / "steps" / "s5.csv")
    before = snapshot(tmp_path)
    line = _refused(nanocal(["calibrate", "--data", data], tmp_path), "prbs.csv")
    assert "does not respond" in line
    assert snapshot(tmp_path) == before


def test_chirp_test_on_a_constant_input_is_refused(tmp_path):
    d = _devset("none", "identify.csv.gz")
    d["voltage_V"] = 0.05
    d.to_csv(tmp_path / "const.csv", index=False)
    line = _refused(nanocal(["chirp-test", "--measured", "const.csv"], tmp_path), "const.csv")
    assert "voltage_V is constant" in line


def test_one_segment_coherence_is_not_evidence(tmp_path):
    """prbs-test on two periods averages one period (after the transient): its coherence is 1 by
    construction, so it is not shown (NaN in frf.csv), no resonance is listed, and a warning says why."""
    r = json.loads(nanocal(["prbs-test", "--periods", "2", "--json"], tmp_path, 0).stdout)
    assert r["averages"] == 1 and r["coherence_is_evidence"] is False
    assert r["resonances_hz"] == []
    assert any("coherence is 1 by construction" in w and "no resonance" in w for w in r["warnings"])
    frf = pd.read_csv(r["frf_file"])
    assert frf["coherence"].isna().all()
    r4 = json.loads(nanocal(["prbs-test", "--periods", "4", "--json"], tmp_path, 0).stdout)
    assert r4["coherence_is_evidence"] is True and r4["resonances_hz"]  # the 42 Hz mode with 3 averages


def test_one_period_record_is_analysed_with_several_segments(tmp_path):
    """A one-period PRBS record: Welch with three segments, never one (whose coherence would be 1)."""
    nanocal(["prbs-test", "--periods", "1", "--out", "one.csv", "--no-report"], tmp_path, 0)
    r = json.loads(nanocal(["prbs-test", "--measured", "one.csv", "--json", "--no-report"], tmp_path, 0).stdout)
    assert r["averages"] == 3 and r["coherence_is_evidence"] is True


# ---- item 2: the refusal of an offset or drifting position names --detrend --------------------------------


@pytest.mark.parametrize("kind, option", [("offset", "--detrend offset"), ("drift", "--detrend linear")])
def test_offset_or_drift_refusal_names_detrend(tmp_path, kind, option):
    d = _devset("none", "identify.csv.gz")
    t = d["time_s"] - d["time_s"].iloc[0]
    d["position_m"] += 2e-4 if kind == "offset" else 2e-4 * t / t.iloc[-1]
    d.to_csv(tmp_path / "rec.csv", index=False)
    line = _refused(nanocal(["identify", "rec.csv"], tmp_path), "rec.csv")
    assert option in line, line
    nanocal(["identify", "rec.csv", *option.split(), "--no-report"], tmp_path, 0)  # the remedy works


# ---- item 7: bad input that crashed inside is refused -----------------------------------------------------


def test_tune_feedforward_bad_step_files(tmp_path, step_records):
    s5 = pd.read_csv(step_records / "s5.csv")
    shutil.copy(step_records / "s5.csv", tmp_path / "s5.csv")
    shutil.copy(step_records / "s5.csv", tmp_path / "copy.csv")
    zero, flip = s5.copy(), s5.copy()
    zero["voltage_V"] = 0.0
    flip["voltage_V"] = -flip["voltage_V"]
    zero.to_csv(tmp_path / "zero.csv", index=False)
    flip.to_csv(tmp_path / "flip.csv", index=False)
    before = snapshot(tmp_path)
    for files, name, what in ((["s5.csv", "s5.csv"], "s5.csv", "given twice"),
                              (["s5.csv", "copy.csv"], "copy.csv", "same samples as s5.csv"),
                              (["zero.csv"], "zero.csv", "voltage_V is zero"),
                              (["flip.csv"], "flip.csv", "voltage_V has the wrong sign")):
        line = _refused(nanocal(["tune-feedforward", *files], tmp_path), name)
        assert what in line, line
        assert snapshot(tmp_path) == before


def test_the_same_target_twice_is_no_singular_matrix(tmp_path, step_records):
    """Two distinct records of one target (a repeat) do not separate errorL from errorN: errorN is kept."""
    d = pd.read_csv(step_records / "s5.csv")
    d.to_csv(tmp_path / "a.csv", index=False)
    d["position_m"] += np.random.default_rng(1).normal(0, 5e-9, len(d))
    d.to_csv(tmp_path / "b.csv", index=False)
    r = json.loads(nanocal(["tune-feedforward", "a.csv", "b.csv", "--json", "--no-report"], tmp_path, 0).stdout)
    assert r["positive"]["errorN"] is None or np.isfinite(r["positive"]["errorN"])


_RIG = (Path(__file__).resolve().parents[2] / "nanocal" / "resources" / "thesis_rig.toml").read_text()


@pytest.mark.parametrize("key, value, what", [
    ("mass_kg", "1e-300", "outside the magnitudes"),
    ("mass_kg", "1e-9", "times the sample rate"),
    ("damping_Ns_per_m", "1e31", "outside the magnitudes"),
    ("stiffness_N_per_m", "123456789012345678901234567890123456789", "outside the magnitudes"),
    ("kp", "1e40", "outside the magnitudes"),
    ("mass_kg", '"heavy"', "must be a number"),
    ("mass_kg", "1" + "0" * 400, "an integer of 401 digits"),  # was OverflowError, an internal error
])
def test_absurd_model_values_are_refused_with_the_allowed_range(tmp_path, key, value, what):
    import re

    (tmp_path / "m.toml").write_text(re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", _RIG, count=1))
    for args in (["range"], ["step", "--target", "0.0001"], ["simulate", "--out", "x.csv"]):
        line = _refused(nanocal([*args, "--model", "m.toml"], tmp_path), "m.toml")
        assert what in line and key in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.toml"]


def test_generic_models_with_odd_units_are_not_refused(tmp_path):
    """Silverbox (volts in, volts out) identified with --generic: the model it writes (m = 1.8e-4 "kg" at
    610 Hz) passes the validation and is read back (diagnose --generic uses it)."""
    from nanocal.model import load

    with gzip.open(DEVSET / "silverbox" / "schroeder80mV.csv.gz", "rb") as f:
        (tmp_path / "sb.csv").write_bytes(f.read())
    nanocal(["identify", "sb.csv", "--generic", "--intersample", "foh", "--out", "sb.toml", "--no-report"], tmp_path, 0)
    m = load(tmp_path / "sb.toml")
    assert m.linear.mass_kg < 1e-2 and m.with_rig(sample_rate_Hz=610.3515625).linear == m.linear


@pytest.mark.parametrize("where", ["input", "out", "report_dir", "cwd"])
def test_a_non_utf8_byte_in_a_path_works(tmp_path, where):
    """A name with the byte 0xff (not UTF-8) in the record, --out, --report-dir or the working folder:
    the run completes (it failed with UnicodeEncodeError after --out was written); the report shows the
    name with U+FFFD and run.json keeps it exactly (JSON escapes)."""
    root = os.fsencode(tmp_path)
    cwd = os.path.join(root, b"dir\xff") if where == "cwd" else root
    os.makedirs(cwd, exist_ok=True)
    rec = b"rec\xff.csv" if where == "input" else b"rec.csv"
    _devset("none", "identify.csv.gz").to_csv(os.fsdecode(os.path.join(cwd, rec)), index=False)
    args = [b"identify", rec, b"--json"]
    args += {"out": [b"--out", b"m\xff.toml"], "report_dir": [b"--report-dir", b"rep\xff"]}.get(where, [])
    p = subprocess.run([os.fsencode(sys.executable), b"-m", b"nanocal", *args], cwd=cwd, capture_output=True,
                       timeout=TIMEOUT)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    report = Path(r["report"])
    assert _is_complete(report)
    html = (report / "report.html").read_text("utf-8")  # valid UTF-8
    if where != "report_dir":
        assert "\ufffd" in html
    meta = json.loads((report / "run.json").read_text())
    if where == "input":
        assert os.fsencode(meta["inputs"][0]["path"]) == rec  # the exact name survives for a re-run


_FORGERIES = {
    "a wrong type": lambda m: m["call"]["arguments"].__setitem__("rule", 5),
    "a list for a path": lambda m: m["call"]["arguments"].__setitem__("out", ["a", "b"]),
    "an unknown command": lambda m: (m.__setitem__("command", "wipe"), m["argv"].__setitem__(1, "wipe"),
                                     m["call"].__setitem__("command", "wipe")),
    "another command's argument": lambda m: m["call"]["arguments"].__setitem__("law", "model"),
    "a progress callback": lambda m: m["call"]["arguments"].__setitem__("progress", 3),
    "arguments not a table": lambda m: m["call"].__setitem__("arguments", [1]),
    "a number as the model path": lambda m: m["call"]["arguments"].__setitem__("model_file", 7),
    "a changed input": lambda m: m.__setitem__("inputs", [{"path": "/etc/hostname", "sha256": "0" * 64}]),
}


def test_forged_run_json_is_refused_in_one_line_and_writes_nothing(tmp_path):
    nanocal(["tune-pid", "--report-dir", "base"], tmp_path, 0)
    meta = json.loads((tmp_path / "base" / "run.json").read_text())
    for i, (what, forge) in enumerate(_FORGERIES.items()):
        m = json.loads(json.dumps(meta))
        forge(m)
        (tmp_path / f"f{i}.json").write_text(json.dumps(m))
        before = snapshot(tmp_path)
        _refused(nanocal(["rerun", f"f{i}.json"], tmp_path), f"f{i}.json")
        assert snapshot(tmp_path) == before, what


def test_rerun_outputs_never_leave_its_folder(tmp_path):
    """A forged --out outside: the re-run writes inside its own folder only."""
    nanocal(["tune-pid", "--report-dir", "base"], tmp_path, 0)
    meta = json.loads((tmp_path / "base" / "run.json").read_text())
    meta["call"]["arguments"]["out"] = str(tmp_path.parent / "outside.toml")
    (tmp_path / "f.json").write_text(json.dumps(meta))
    nanocal(["rerun", "f.json", "--report-dir", "again"], tmp_path)
    assert not (tmp_path.parent / "outside.toml").exists()
    assert (tmp_path / "again" / "outside.toml").is_file()


# ---- item 8: runs started together never collide ---------------------------------------------------------


@pytest.mark.parametrize("command", ["prbs-test", "chirp-test"])
def test_three_runs_with_one_seed_started_together_all_succeed(tmp_path, command):
    """Three runs started at once (no sleeps): all exit 0 with their own record. The default names are
    unique by construction (the process id is part of them), not by the luck of timing."""
    extra = ["--f0", "5", "--f1", "60", "--rate", "20"] if command == "chirp-test" else ["--order", "8"]
    procs = [subprocess.Popen([sys.executable, "-m", "nanocal", command, "--seed", "7", *extra, "--json"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=TIMEOUT) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [e for _, e in outs]
    files = {json.loads(o)["data_file"] for o, _ in outs}
    assert len(files) == 3 and all((tmp_path / f).is_file() for f in files)
    assert len({(tmp_path / f).read_bytes() for f in files}) == 1  # the same seed: the same data
    assert sorted(p.name for p in _records(tmp_path)) == sorted(Path(f).name for f in files)
    assert not (tmp_path / "data").exists()  # the working directory, never a data/ folder


def _records(folder: Path) -> list[Path]:
    """The simulated records (and their temporary files) a chirp-test or prbs-test wrote in ``folder``."""
    return [p for p in folder.iterdir() if p.is_file() and ("prbs-" in p.name or "chirp-" in p.name)]


def test_default_record_names_differ_within_one_process(tmp_path, monkeypatch):
    from nanocal.commands._excitation import default_out

    monkeypatch.chdir(tmp_path)
    assert len({default_out("prbs", 7) for _ in range(50)}) == 50


# ---- item 9: interrupts leave nothing unfinished under a finished-looking name --------------------------

HELD_PRBS = ["prbs-test", "--order", "8"]
HELD_AT_ANALYSIS = "nanocal.analysis.frequency:analyse_prbs"  # after the record is simulated and written


def test_interrupted_prbs_test_leaves_no_record(tmp_path):
    run = Held(tmp_path, HELD_PRBS, hold=HELD_AT_ANALYSIS).wait_until_held()
    staged = [p.name for p in _records(tmp_path)]
    assert len(staged) == 1 and staged[0].startswith(".") and staged[0].endswith(".tmp")  # written, hidden
    _out, err = run.signal(signal.SIGINT).communicate()
    assert run.proc.returncode == 130 and "error: interrupted (SIGINT)" in err
    assert list(_records(tmp_path)) == []  # removed on the interrupt
    assert all(f.name.startswith(".") for f in _reports(tmp_path))


def test_a_killed_runs_leftovers_are_removed_by_the_next_run_but_a_live_runs_are_kept(tmp_path):
    dead = Held(tmp_path, HELD_PRBS, hold=HELD_AT_ANALYSIS).wait_until_held()
    dead.signal(signal.SIGKILL).communicate()
    left_data = sorted(p.name for p in _records(tmp_path))
    left_reports = sorted(p.name for p in _reports(tmp_path))
    assert len(left_data) == 1 and len(left_reports) == 1  # SIGKILL: nothing could unwind
    r = json.loads(nanocal([*HELD_PRBS, "--json"], tmp_path, 0).stdout)
    assert sorted(p.name for p in _records(tmp_path)) == [Path(r["data_file"]).name]
    assert _reports(tmp_path) == [Path(r["report"])]  # the dead run's folder is gone ...
    assert left_reports[0] in (Path(r["report"]) / "report.html").read_text("utf-8")  # ... and the report says so
    live = Held(tmp_path, HELD_PRBS, hold=HELD_AT_ANALYSIS).wait_until_held()
    try:
        live_data = {p.name for p in _records(tmp_path)} - {Path(r["data_file"]).name}
        live_reports = {p.name for p in _reports(tmp_path)} - {Path(r["report"]).name}
        assert len(live_data) == 1 and len(live_reports) == 1
        nanocal([*HELD_PRBS, "--json"], tmp_path, 0)
        assert live_data <= {p.name for p in _records(tmp_path)}  # a live run's files are kept
        assert live_reports <= {p.name for p in _reports(tmp_path)}
    finally:
        live.signal(signal.SIGINT).communicate()


def test_interrupted_rerun_leaves_no_normally_named_folder(tmp_path):
    r = json.loads(nanocal([*HELD_PRBS, "--json"], tmp_path, 0).stdout)
    first = Path(r["report"])
    run = Held(tmp_path, ["rerun", first / "run.json"], hold=HELD_AT_ANALYSIS).wait_until_held()
    _out, err = run.signal(signal.SIGINT).communicate()
    assert run.proc.returncode == 130 and "Traceback" not in err
    new = [f for f in _reports(tmp_path) if f != first]
    assert new and all(f.name.startswith(".") and f.name.endswith(".partial") for f in new), new
    assert all("interrupted" in (f / "INCOMPLETE").read_text() for f in new)
    # and a completed re-run is published under its name, its paths naming where it is now
    out = json.loads(nanocal(["rerun", first / "run.json", "--json"], tmp_path, 0).stdout)
    assert out["identical"] is True and Path(out["folder"]).is_dir() and not Path(out["folder"]).name.startswith(".")
    meta = json.loads((Path(out["report"]) / "run.json").read_text())
    assert ".partial" not in json.dumps(meta)
