"""Records that do not start at rest, through the CLI (issue 15, item 3): a validation record cut
mid-motion (`nanocal identify --validation`) and a development record cut mid-motion (`nanocal
diagnose`) are simulated from an estimated initial state, and the JSON, the report and stderr say so."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.analysis.test_devset import unpack
from tests.helpers import run_cli

COLS = ["time_s", "voltage_V", "position_m"]


def _cut(src, dst, t_cut_s, rezero, t_end_s=None):
    df = pd.read_csv(src)[COLS]
    df = df[(df.time_s >= t_cut_s - 1e-9) & ((df.time_s <= t_end_s + 1e-9) if t_end_s is not None else True)].copy()
    if rezero:
        df["time_s"] = df.time_s - df.time_s.iloc[0]
    df.to_csv(dst, index=False)
    return dst


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    d = tmp_path_factory.mktemp("state")
    run_cli(["simulate", "--signal", "prbs", "--duration", "10", "--amplitude", "0.05", "--seed", "2",
             "--out", d / "work.csv", "--report-dir", d / "r_work"], check_rc=0)
    # a 1 -> 60 Hz chirp: at 3 s the stage moves at about 30 Hz
    run_cli(["simulate", "--signal", "chirp", "--f0", "1", "--f1", "60", "--duration", "6", "--amplitude", "0.02",
             "--seed", "1", "--out", d / "val.csv", "--report-dir", d / "r_val"], check_rc=0)
    return d


def _identify(d, validation, name):
    p = run_cli(["identify", d / "work.csv", "--validation", validation, "--json", "--report-dir", d / name],
                check_rc=0)
    return json.loads(p.stdout), p.stderr, d / name


@pytest.mark.parametrize("rezero", [False, True])
def test_identify_validation_cut_mid_motion(records, rezero):
    d = records
    whole, _, _ = _identify(d, d / "val.csv", f"r_whole_{rezero}")
    assert whole["initial_state"]["validation"]["state"] == "rest"
    assert whole["initial_state"]["working"]["state"] == "rest"
    cut = _cut(d / "val.csv", d / f"cut_{rezero}.csv", 3.0, rezero)
    out, err, folder = _identify(d, cut, f"r_cut_{rezero}")
    st = out["initial_state"]["validation"]
    assert st["state"] == "estimated" and st["p_value"] < st["level"]
    # the simulator's state at 3 s (its velocity column is the true velocity)
    v_true = float(pd.read_csv(d / "val.csv").velocity_mps.iloc[3000])
    assert st["velocity_mps"] == pytest.approx(v_true, rel=0.05)
    assert st["position_m"] == pytest.approx(float(pd.read_csv(d / "val.csv").position_m.iloc[3000]), rel=0.05)
    # the same identified model; the cut part fits as well as the whole chirp, not 4 points worse
    assert out["physical"] == whole["physical"]
    assert out["fit_percent"]["validation"] > whole["fit_percent"]["validation"] - 0.5
    assert any("does not start at rest" in w for w in out["warnings"])
    assert "does not start at rest" in err
    html = (folder / "report.html").read_text(encoding="utf-8")
    assert "Initial state" in html and "estimated initial state" in html


def test_diagnose_cut_devset_record(tmp_path):
    ident = unpack("none/identify.csv.gz", tmp_path)
    meas = unpack("none/measured.csv.gz", tmp_path)
    run_cli(["identify", ident, "--out", tmp_path / "m.toml", "--report-dir", tmp_path / "rid", "--json"], check_rc=0)
    cut = _cut(meas, tmp_path / "cut.csv", 10.3, False, 30.0)  # inside the second burst, moving
    p = run_cli(["diagnose", cut, "--model", tmp_path / "m.toml", "--report-dir", tmp_path / "rdg", "--json"],
                check_rc=0)
    out = json.loads(p.stdout)
    st = out["records"][0]["initial_state"]
    assert st["state"] == "estimated" and st["p_value"] < st["level"]
    # the linear plant's right model: nothing missing, and it fits the cut record as the whole one
    assert out["effects"] == []
    assert out["fit_percent"]["before"] > 99.9 and out["fit_percent"]["after"] >= out["fit_percent"]["before"] - 1e-9
    y = pd.read_csv(cut).position_m.to_numpy()
    assert abs(st["position_m"] - y[0]) < 0.02 * np.ptp(y)
    assert "does not start at rest" in p.stderr
    assert "Initial state" in (tmp_path / "rdg" / "report.html").read_text(encoding="utf-8")
    # from rest the same model fits the cut record clearly worse (what the estimate repairs)
    from nanocal.analysis import diagnose as dg
    from nanocal.model import load
    from nanocal.records import read_record

    from nanocal.analysis.diagnose.search import _prepare

    segs, model = _prepare([read_record(cut)], load(tmp_path / "m.toml"), False)
    from_rest = dg.fit_percent(segs[0].y, dg.simulate(model, segs[0]))
    assert from_rest < out["fit_percent"]["before"] - 2.0
