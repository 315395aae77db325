"""nanocal calibrate, end to end, as a user runs it (issue 7).

The virtual rig's truth is read here from its one place (nanocal/resources/virtual_rig.toml, or a
rig file written here) and compared with what the calibration recovered from its records.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from nanocal.model import Effect, LawSide, load
from tests.helpers import RESOURCES, run_cli

TIMEOUT = 600
#: issue 25: every recovered value within 0.1 % of the truth (the calibration ends with m, c, the law and
#: the effects fitted together on all its records)
TOL = {key: 1e-3 for key in ("mass_kg", "damping_Ns_per_m", "errorL_positive_N_per_m", "errorL_negative_N_per_m",
                             "errorN_positive", "errorN_negative", "stiffness_N_per_m")}
INDEPENDENT_RIG = Path(__file__).resolve().parents[1] / "data" / "independent_rig"
INDEPENDENT_RIG2 = Path(__file__).resolve().parents[1] / "data" / "independent_rig2"


def run(args, cwd):
    return run_cli(args, cwd, timeout=TIMEOUT)


def truth_values(model):
    k0 = model.flexure.k_cbpm_N_per_m + model.flexure.k_xyz_N_per_m
    res = sorted(e.params["frequency_hz"] for e in model.effects if e.name == "resonance")
    return {"mass_kg": model.linear.mass_kg, "damping_Ns_per_m": model.linear.damping_Ns_per_m,
            "errorL_positive_N_per_m": model.force_law.positive.errorL_N_per_m,
            "errorL_negative_N_per_m": model.force_law.negative.errorL_N_per_m,
            "errorN_positive": model.force_law.positive.errorN, "errorN_negative": model.force_law.negative.errorN,
            "stiffness_N_per_m": k0 + 0.5 * (model.force_law.positive.errorL_N_per_m + model.force_law.negative.errorL_N_per_m),
            "resonance_frequencies_hz": res}


def check_accuracy(out, truth):
    rec = out["recovered"]
    for key, tol in TOL.items():
        assert rec[key] == pytest.approx(truth[key], rel=tol), key
    assert len(truth["resonance_frequencies_hz"]) == 1
    f_true = truth["resonance_frequencies_hz"][0]
    assert min(abs(f / f_true - 1) for f in rec["resonance_frequencies_hz"]) < 1e-3
    after = out["max_transient_error_percent"]["after"]
    assert len(after) == 8 and all(abs(v) <= 2.0 for v in after.values()), after


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("calibrate")
    p = run(["calibrate", "--json"], cwd)
    assert p.returncode == 0, p.stderr
    return cwd, json.loads(p.stdout)


def test_virtual_rig_calibration_recovers_the_truth(default_run):
    cwd, out = default_run
    shipped = RESOURCES / "virtual_rig.toml"
    truth = truth_values(load(shipped))
    check_accuracy(out, truth)
    # the JSON keys of the contract; truth and recovered comparable key by key
    assert set(out) >= {"model_file", "report", "stages", "truth", "recovered"}
    assert set(out["truth"]) == set(out["recovered"])
    assert out["truth"]["mass_kg"] == pytest.approx(truth["mass_kg"])
    names = [s["name"] for s in out["stages"]]
    assert names == ["identify", "tune-pid", "tune-feedforward", "chirp-test", "diagnose", "joint-fit"]
    assert all("fit_percent" in s for s in out["stages"])
    assert out["stages"][-1]["kept"] is True, out["stages"][-1]["rejected_because"]
    # before calibration (theoretical law) the large steps were off by more than the 2 % after
    assert max(abs(v) for v in out["max_transient_error_percent"]["before"].values()) > 5.0
    # the report: every figure embedded, links to every stage's own report, the model file
    report = Path(out["report"])
    html = (report / "report.html").read_text("utf-8")
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert len(pngs) >= 5
    assert html.count('<img src="data:image/png;base64,') == len(pngs)
    for s in out["stages"][:-1]:
        assert (report / s["report"]).is_file() and f'href="{s["report"]}"' in html
    assert out["stages"][-1]["report"] is None and "Joint fit" in html  # the joint fit is in this report
    assert load(out["model_file"]).effect("resonance") is not None
    assert Path(out["model_file"]).parent == report
    # the stage reports name their published place, not the work folder they were written in
    for f in list(report.glob("stages/*/run.json")) + list(report.glob("stages/*/report.html")):
        assert ".partial" not in f.read_text("utf-8"), f


def test_calibrate_from_the_data_folder(default_run, tmp_path):
    """The same story from measured records: the virtual rig's data/ folder as if measured."""
    cwd, first = default_run
    data = tmp_path / "measured"
    shutil.copytree(Path(first["report"]) / "data", data)
    shutil.rmtree(data / "steps_after")
    p = run(["calibrate", "--data", str(data), "--json", "--report-dir", str(tmp_path / "rep")], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["truth"] is None and out["virtual_rig"] is False
    truth = truth_values(load(RESOURCES / "virtual_rig.toml"))
    check_accuracy(out, truth)
    assert "predicted" in out["max_transient_error_percent"]["after_is"]


def calibrate_independent(folder: Path, tmp_path) -> tuple[dict, dict]:
    """calibrate --data on a copy of an independent simulator's folder (its generator, truth and README
    left behind); every recovered value within 0.1 % of its truth.json. (The JSON output, the truth.)"""
    t = json.loads((folder / "truth.json").read_text())
    data = tmp_path / "measured"
    shutil.copytree(folder, data, ignore=shutil.ignore_patterns("*.py", "*.json", "*.md"))
    p = run(["calibrate", "--data", str(data), "--json", "--no-report"], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    rec = out["recovered"]
    truth = {"mass_kg": t["m_kg"], "damping_Ns_per_m": t["c_Ns_per_m"]}
    for side in ("positive", "negative"):
        truth[f"errorL_{side}_N_per_m"] = t[f"errorL_{side}_N_per_m"]
        truth[f"errorN_{side}"] = t[f"errorN_{side}"]
    truth["stiffness_N_per_m"] = t["k0_N_per_m"] + 0.5 * (t["errorL_positive_N_per_m"] + t["errorL_negative_N_per_m"])
    for key, tol in TOL.items():
        assert rec[key] == pytest.approx(truth[key], rel=tol), key
    return out, t


def test_calibrate_recovers_an_independent_simulator_s_truth(tmp_path):
    """A --data folder made by a simulator that shares no code with nanocal (tests/data/independent_rig:
    its own plant, loop and instruments, truth beside it), every value within 0.1 %."""
    out, t = calibrate_independent(INDEPENDENT_RIG, tmp_path)
    f_true = t["resonance"]["frequency_hz"]
    assert min(abs(f / f_true - 1) for f in out["recovered"]["resonance_frequencies_hz"]) < 1e-3


def test_calibrate_recovers_a_second_independent_simulator_s_truth(tmp_path):
    """Issue 34: a second independent folder (tests/data/independent_rig2: 5 um PRBS and chirp, a wide
    record ramped to 0.9 mm, steps from another loop, no mode, gzipped CSV) on which the joint fit used to
    run on the PRBS alone and move errorN to 2.5 / 0.29: every value within 0.1 %, the joint fit kept on
    every record and its checks in the JSON."""
    out, _ = calibrate_independent(INDEPENDENT_RIG2, tmp_path)
    assert out["recovered"]["resonance_frequencies_hz"] == []
    joint = next(s for s in out["stages"] if s["name"] == "joint-fit")
    assert joint["kept"] is True and joint["rejected_because"] is None
    assert len(joint["records"]) == 11  # prbs, chirp, wide and the eight steps
    assert joint["checks"]["held_out_fit"]["after"] > joint["checks"]["held_out_fit"]["before"]


@pytest.mark.slow  # a third whole calibration, about 50 s (the virtual rig, its data folder and the two independent folders run by default)
def test_another_truth_from_a_rig_file_and_the_command_line(tmp_path):
    shipped = load(RESOURCES / "virtual_rig.toml")
    other = shipped.replace(force_law=type(shipped.force_law)(LawSide(31000.0, 2.1), LawSide(17500.0, 0.9)))
    other = other.with_effects([Effect("resonance", {"frequency_hz": 190.0, "damping_ratio": 0.03, "weight": 0.04})])
    other.save(tmp_path / "rig.toml")
    # the controller it tunes and runs feeds its observer the applied force (README "Velocity estimate")
    p = run(["calibrate", "--rig", str(tmp_path / "rig.toml"), "--rig-mass", "2.05", "--rig-damping", "58",
             "--rig-resonance", "151", "--seed", "7", "--observer-force", "applied", "--json", "--report-dir",
             str(tmp_path / "rep")], tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert load(out["model_file"]).controller.observer_force == "applied"
    assert out["max_step_error_after_percent"] <= 2.0
    truth = truth_values(other.with_linear(mass_kg=2.05, damping_Ns_per_m=58.0).with_effects(
        [Effect("resonance", {"frequency_hz": 151.0, "damping_ratio": 0.03, "weight": 0.04})]))
    assert out["truth"]["mass_kg"] == pytest.approx(2.05)
    assert out["truth"]["resonance_frequencies_hz"] == pytest.approx([151.0])
    check_accuracy(out, truth)


@pytest.mark.parametrize("layout, culprit", [
    ("nothing", "no prbs"),
    ("no_chirp", "no chirp"),
    ("no_steps", "no steps/"),
    ("two_prbs", "2 prbs"),
    ("bad_chirp", "chirp.csv"),
    ("bad_step", "step_1.csv"),
    ("not_a_folder", "is a file"),
    ("step_to_zero", "ends at 0 m"),
    ("two_steps_same_target", "a second step record"),
])
def test_data_folder_problems_are_named(tmp_path, layout, culprit):
    good = "time_s,voltage_V,position_m\n" + "".join(f"{i * 0.001:.3f},{0.01 * (i % 7)},{1e-7 * (i % 5)}\n" for i in range(3000))
    step = "time_s,reference_m,position_m,voltage_V\n" + "".join(f"{i * 0.001:.3f},1e-4,1e-4,0.5\n" for i in range(1500))
    d = tmp_path / "data"
    d.mkdir()
    if layout != "nothing":
        (d / "prbs.csv").write_text(good)
        (d / "chirp.csv").write_text(good if layout != "bad_chirp" else "time_s,voltage_V\n0,1\n")
        (d / "steps").mkdir()
        (d / "steps" / "step_1.csv").write_text(step if layout != "bad_step" else "time_s;reference_m\n0;1\n")
    if layout == "no_chirp":
        (d / "chirp.csv").unlink()
    if layout == "no_steps":
        shutil.rmtree(d / "steps")
    if layout == "step_to_zero":
        (d / "steps" / "step_1.csv").write_text(step.replace(",1e-4,1e-4,", ",0,0,"))
    if layout == "two_steps_same_target":
        (d / "steps" / "step_2.csv").write_text(step)
    if layout == "two_prbs":
        (d / "prbs_2.csv").write_text(good)
    target = d if layout != "not_a_folder" else d / "prbs.csv"
    if layout == "not_a_folder":
        (d / "prbs.csv").write_text(good)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    p = run(["calibrate", "--data", str(target)], tmp_path)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and culprit in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


def test_rig_options_are_checked(tmp_path):
    for args, culprit in ((["--rig-mass", "-1"], "--rig-mass"), (["--rig-resonance", "480"], "--rig-resonance"),
                          (["--data", str(tmp_path), "--rig-mass", "2"], "--rig")):
        p = run(["calibrate", *args], tmp_path)
        assert p.returncode == 2 and re.match(r"error: .*" + re.escape(culprit), p.stderr.strip()), p.stderr


def test_a_calibrate_report_can_be_rerun(default_run, tmp_path):
    """run.json of calibrate holds everything to repeat it: the same numbers (wall time aside)."""
    cwd, out = default_run
    p = run(["rerun", str(Path(out["report"]) / "run.json"), "--report-dir", str(tmp_path / "rr"), "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["identical"] is True and r["differences"] == []


def test_the_library_call_gives_the_command_s_numbers(default_run):
    """nanocal.calibrate() in memory: the same recovered model and step errors as `nanocal calibrate`."""
    import nanocal

    _cwd, out = default_run
    cal = nanocal.calibrate(seed=0)
    d = cal.to_dict()
    assert set(d) <= set(out) and "model_file" not in d and "model_file" in out  # the command adds the file
    assert all("report" not in s for s in d["stages"]) and all("report" in s for s in out["stages"])
    for name, value in d["fit_percent_by_model"].items():
        assert value == pytest.approx(out["fit_percent_by_model"][name], rel=1e-12), name
    for key, value in d["recovered"].items():
        assert value == pytest.approx(out["recovered"][key], rel=1e-12), key
    for phase in ("before", "after"):
        for target, value in d["max_transient_error_percent"][phase].items():
            assert value == pytest.approx(out["max_transient_error_percent"][phase][target], rel=1e-12)
    assert [s["name"] for s in d["stages"]] == [s["name"] for s in out["stages"]]
    assert cal.model.effect("resonance") is not None and [f.name for f in cal.figures()] == ["bode", "step_errors"]
