"""`nanocal compare` as a user runs it: the Silverbox estimate/test split (a real circuit), a model
against its own working record, several models side by side, closed-loop records, and the refusals
(exit 2, one line, nothing written)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.analysis.test_devset import unpack
from tests.helpers import REPO, run_cli, snapshot

RIG = REPO / "data" / "example-rig"
TRUTH = REPO / "nanocal" / "resources" / "virtual_rig.toml"
THESIS = REPO / "nanocal" / "resources" / "thesis_rig.toml"


def _json(args, cwd):
    p = run_cli([*args, "--json"], cwd, check_rc=0)
    return json.loads(p.stdout)


def _refused(args, cwd, *words):
    before = snapshot(cwd)
    p = run_cli(args, cwd)
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "Traceback" not in p.stderr
    assert snapshot(cwd) == before  # nothing written
    return lines[0]


@pytest.mark.slow  # about 65 s; the README's compare example (tests/test_readme.py) runs the same split by default
def test_silverbox_estimated_on_one_part_and_tested_on_the_rest(tmp_path):
    """The README's "Test a model on new data": identify and diagnose on the first 150 s of the real
    Silverbox record, compare on the rest (from an estimated initial state: the test part starts
    mid-motion). The diagnosed model is more than ten times closer than the linear one."""
    rec = unpack("silverbox/schroeder80mV.csv.gz", tmp_path)
    common = ["--generic", "--intersample", "foh", "--no-report"]
    run_cli(["identify", rec, "--window", ":150", "--out", tmp_path / "linear.toml", *common], tmp_path, check_rc=0)
    run_cli(["diagnose", rec, "--window", ":150", "--model", tmp_path / "linear.toml", "--out",
             tmp_path / "diagnosed.toml", *common], tmp_path, check_rc=0)
    r = _json(["compare", rec, "--window", "150:", "--model", "linear.toml", "--model", "diagnosed.toml",
               "--initial-state", "estimate", *common], tmp_path)
    lin, dg = r["models"]
    assert (lin["model"], dg["model"]) == ("linear.toml", "diagnosed.toml")
    assert r["model"] == "linear.toml" and r["rms_error"] == lin["rms_error"]  # the top level is the first model's
    assert dg["rms_error"] < 1.5e-3 and lin["rms_error"] > 10 * dg["rms_error"], (lin["rms_error"], dg["rms_error"])
    assert dg["fit_percent"] > 97.0
    assert r["records"][0]["samples"] == 39519 and r["records"][0]["initial_state"]["state"] == "estimated"
    # the RMS error recomputed here from the model file by the simulator itself on the same samples
    from nanocal.model import load
    from nanocal.sim.plant import simulate_open_loop

    df = pd.read_csv(rec)
    zero = _json(["compare", rec, "--window", "150:", "--model", "diagnosed.toml", *common], tmp_path)
    test = df[df["time_s"] >= 150.0]
    yhat = simulate_open_loop(load(tmp_path / "diagnosed.toml"), test["voltage_V"].to_numpy(), ideal=True,
                              intersample="foh").position_m
    e = test["position_m"].to_numpy() - yhat
    assert zero["rms_error"] == pytest.approx(float(np.sqrt(np.mean(e**2))), rel=1e-9)
    assert zero["records"][0]["initial_state"] is None


def test_report_and_json_of_the_contract(tmp_path):
    r = _json(["compare", RIG / "prbs.csv", RIG / "chirp.csv", "--model", TRUTH, "--model", THESIS,
               "--report-dir", tmp_path / "rep"], tmp_path)
    assert set(r) >= {"fit_percent", "rms_error", "records", "model", "models", "report"}
    assert [x["name"] for x in r["records"]] == [str(RIG / "prbs.csv"), str(RIG / "chirp.csv")]
    for x in r["records"]:
        assert set(x) == {"name", "samples", "fit_percent", "rms_error", "max_abs_error", "initial_state"}
    # the virtual rig's own truth follows its records (noise and quantisation only); the thesis rig does not
    assert r["models"][0]["fit_percent"] > 99.5 and r["models"][1]["fit_percent"] < r["models"][0]["fit_percent"] - 50
    rep = tmp_path / "rep"
    for f in ("report.html", "run.json", "compare_time.png", "compare_residual.png", "compare_spectrum.png",
              "compare_fits.png"):
        assert (rep / f).is_file(), f
    manifest = json.loads((rep / "run.json").read_text("utf-8"))
    assert manifest["results"]["fit_percent"] == r["fit_percent"]
    assert [i["path"] for i in manifest["inputs"]] == [str(RIG / "prbs.csv"), str(RIG / "chirp.csv"), str(TRUTH),
                                                       str(THESIS)]
    assert all(len(i["sha256"]) == 64 for i in manifest["inputs"])
    html = (rep / "report.html").read_text("utf-8")
    assert "Fit of each model on each record" in html and "data:image/png;base64," in html
    again = run_cli(["rerun", rep / "run.json", "--report-dir", tmp_path / "rerun"], tmp_path)
    assert again.returncode == 0 and "identical results" in again.stdout, (again.stdout, again.stderr)


def test_closed_loop_steps_and_the_fit_identify_reported(tmp_path):
    steps = sorted((RIG / "steps").glob("*.csv"))
    r = _json(["compare", *steps, "--model", TRUTH, "--no-report"], tmp_path)
    assert len(r["records"]) == 4 and all(x["fit_percent"] > 98.0 for x in r["records"])
    ident = _json(["identify", RIG / "prbs.csv", "--out", "m.toml", "--no-report"], tmp_path)
    again = _json(["compare", RIG / "prbs.csv", "--model", "m.toml", "--no-report"], tmp_path)
    assert again["fit_percent"] == pytest.approx(ident["fit_percent"]["working"], abs=1e-6)


def test_refusals(tmp_path):
    df = pd.read_csv(RIG / "prbs.csv")
    df.drop(columns=["voltage_V"]).to_csv(tmp_path / "novolt.csv", index=False)
    _refused(["compare", "novolt.csv", "--model", TRUTH], tmp_path, "novolt.csv", "voltage_V")
    # a time column in ms read as s: 1 Hz for a 42 Hz stage
    ms = df[["time_s", "voltage_V", "position_m"]].assign(time_s=df["time_s"] * 1e3)
    ms.to_csv(tmp_path / "ms.csv", index=False)
    _refused(["compare", "ms.csv", "--model", TRUTH], tmp_path, "ms.csv", "--time-unit ms")
    _refused(["compare", "ms.csv", "--model", TRUTH, "--generic"], tmp_path, "ms.csv", "cannot be simulated")
    # the rig's model on a record in other units (µm read as m under --generic)
    df.assign(position_m=df["position_m"] * 1e6).to_csv(tmp_path / "um.csv", index=False)
    _refused(["compare", "um.csv", "--model", TRUTH, "--generic"], tmp_path, "um.csv", "does not match the record")
    _refused(["compare", RIG / "prbs.csv", "--model", TRUTH, "--model", TRUTH], tmp_path, "--model", "twice")
    _refused(["compare", RIG / "prbs.csv"], tmp_path, "--model")
    _refused(["compare", RIG / "prbs.csv", "--model", TRUTH, "--initial-state", "guess"], tmp_path, "--initial-state")
    _refused(["compare", RIG / "prbs.csv", "--model", "missing.toml"], tmp_path, "missing.toml")
    # a failing run leaves no report folder behind
    _refused(["compare", "um.csv", "--model", TRUTH, "--generic", "--report-dir", "rep"], tmp_path, "um.csv")
    assert not (tmp_path / "rep").exists()
