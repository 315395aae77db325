"""tune-feedforward and cross-coupling (chapters 5 and 7) on data whose truth the tuner did not see."""

import json

import numpy as np
import pytest

from nanocal import records as data
from nanocal.sim.controller import simulate_closed_loop, step_references
from nanocal.errors import InputError
from nanocal.analysis.feedforward import STANDARD_TARGETS_M, fit_feedforward
from nanocal.model import THEORETICAL_LAW, ForceLaw, LawSide, default_model
from tests.helpers import REPO, run_cli


def cli(args, cwd):
    return run_cli(args, cwd, timeout=600)


def step_records(truth, controller_model, targets, seed=20, duration=1.5):
    out = []
    for i, t in enumerate(targets):
        res = simulate_closed_loop(truth, step_references(t, 0.1, duration, 1000.0), controller_model=controller_model,
                                   seed=seed + i)
        out.append(data.record_from_arrays(res.to_columns(), kind="closed", source=f"step {t:+g} m"))
    return out


def test_simulate_recovers_the_thesis_law_from_the_theory(tmp_path):
    p = cli(["tune-feedforward", "--simulate", "--law", "theoretical", "--json", "--out", "tuned.toml"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    truth = {"positive": (2.5432e4, 1.6), "negative": (2.19e4, 1.18)}  # chapter 5
    for side, (eL, eN) in truth.items():
        assert r[side]["errorL"] == pytest.approx(eL, rel=0.03)
        assert r[side]["errorN"] == pytest.approx(eN, rel=0.05)
        # the truth lies within 3 reported standard deviations
        assert abs(r[side]["errorL"] - eL) <= 3 * r[side]["uncertainty"]["errorL"]
        assert abs(r[side]["errorN"] - eN) <= 3 * r[side]["uncertainty"]["errorN"]
    before, after = r["max_transient_error_percent"]["before"], r["max_transient_error_percent"]["after"]
    assert set(before) == {"+0.1", "-0.1", "+0.5", "-0.5", "+0.8", "-0.8", "+1", "-1"}
    assert all(abs(v) <= 2.0 for v in after.values()), after
    assert max(abs(v) for v in before.values()) > 5.0  # the theory really was off
    from nanocal.model import load

    tuned = load(tmp_path / "tuned.toml")
    assert tuned.force_law.positive.errorN == pytest.approx(r["positive"]["errorN"])
    assert r["actuator_range_m"]["continuous"]["positive"] == pytest.approx(0.8717e-3, rel=0.01)


def test_a_different_truth_is_recovered_equally():
    truth = default_model()
    truth = truth.replace(force_law=ForceLaw(LawSide(5.0e3, 2.2), LawSide(3.1e4, 0.7)))
    start = truth.replace(force_law=THEORETICAL_LAW)
    fit = fit_feedforward(step_records(truth, start, STANDARD_TARGETS_M), start)
    assert fit.positive.errorL_N_per_m == pytest.approx(5.0e3, rel=0.03)
    assert fit.positive.errorN == pytest.approx(2.2, rel=0.05)
    assert fit.negative.errorL_N_per_m == pytest.approx(3.1e4, rel=0.03)
    assert fit.negative.errorN == pytest.approx(0.7, rel=0.05)


def test_small_steps_cannot_inform_errorN():
    truth = default_model()
    start = truth.replace(force_law=THEORETICAL_LAW)
    fit = fit_feedforward(step_records(truth, start, (1e-4, -1e-4, 1.8e-4, -1.8e-4)), start)
    for est in (fit.positive, fit.negative):
        assert est.errorN is None and not est.errorN_identifiable
        assert "not identifiable" in est.statement
        assert np.isfinite(est.errorL_N_per_m)


def test_refusals_name_the_file(tmp_path):
    truth = default_model()
    (rec,) = step_records(truth, truth, (5e-4,))
    open_cols = {k: rec.frame[k].to_numpy() for k in ("time_s", "voltage_V", "position_m")}
    data.write_record(tmp_path / "open.csv", open_cols)
    p = cli(["tune-feedforward", "open.csv"], tmp_path)
    assert p.returncode == 2 and "open.csv" in p.stderr and "reference_m" in p.stderr, p.stderr
    # a step cut off during its rise never settles
    cut = {k: rec.frame[k].to_numpy()[:140] for k in rec.frame.columns}
    data.write_record(tmp_path / "cut.csv", cut)
    p = cli(["tune-feedforward", "cut.csv"], tmp_path)
    assert p.returncode == 2 and "cut.csv" in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:")


def test_measured_records_give_the_same_estimates(tmp_path):
    truth = default_model()
    start = truth.replace(force_law=THEORETICAL_LAW)
    names = []
    for i, rec in enumerate(step_records(truth, start, STANDARD_TARGETS_M)):
        name = f"s{i}.csv"
        data.write_record(tmp_path / name, rec)
        names.append(name)
    p = cli(["tune-feedforward", *names, "--law", "theoretical", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["positive"]["errorL"] == pytest.approx(2.5432e4, rel=0.03)
    assert r["negative"]["errorN"] == pytest.approx(1.18, rel=0.05)
    assert r["after_is"].startswith("predicted")


# ---- cross-coupling -----------------------------------------------------------------------------


def test_table_7_1_regression_lines_reproduce_their_delta_F(tmp_path):
    p = cli(["cross-coupling", "--table-7-1", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    import pandas as pd

    printed = pd.read_csv(REPO / "data" / "table_7_1.csv")
    assert len(r["lines"]) == len(printed) == 16
    for ln, (_, row) in zip(r["lines"], printed.iterrows()):
        assert ln["x_m"] == pytest.approx(row["x_m"])
        assert ln["delta_F_at_ymax_N"] == pytest.approx(row["delta_F_at_y2mm_N"], abs=0.011)  # printed to 2 decimals
    # eq. 7.5 at X = 1 mm, Y = 2 mm beside the measured 2.74 N
    first = r["lines"][0]
    assert first["x_m"] == pytest.approx(1e-3) and first["theory_delta_F_N"] == pytest.approx(5.76, abs=0.01)


@pytest.mark.parametrize("scale", [0.37, 1.25])
def test_simulated_coupling_is_recovered(tmp_path, scale):
    p = cli(["cross-coupling", "--simulate", "--coupling-scale", str(scale), "--x-targets",
             "0.0002,0.0006,0.001,-0.0004,-0.0009", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["coupling_scale"]["scale"] == pytest.approx(scale, rel=0.10)


def test_cross_coupling_needs_position_y(tmp_path):
    truth = default_model()
    (rec,) = step_records(truth, truth, (5e-4,))
    data.write_record(tmp_path / "noy.csv", rec)
    p = cli(["cross-coupling", "noy.csv"], tmp_path)
    assert p.returncode == 2 and "noy.csv" in p.stderr and "position_y_m" in p.stderr


def test_settled_point_refuses_open_loop_record():
    from nanocal.analysis.feedforward import settled_point

    rec = data.record_from_arrays({"time_s": np.arange(100) / 1000.0, "voltage_V": np.zeros(100),
                                   "position_m": np.zeros(100)}, kind="open", source="ol.csv")
    with pytest.raises(InputError, match="ol.csv"):
        settled_point(rec, default_model())
