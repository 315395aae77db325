"""A user's own drive (tests/data/independent_drive2, its README: a generator that shares no code with
nanocal, stick-slip Coulomb friction stepped exactly, a PD loop with a one-sample computation delay, a
1 um encoder, ms time, ';', a comment line) through the documented path: identify --generic finds k = 0
by itself, diagnose names coulomb_friction with c/m and Fc/m within 10 % of truth.json, compare on the
second run >= 98 %, and --initial-state estimate no worse than from rest. Also: --keep-stiffness with
a drive model's k = 0, compare's estimate on a record at rest, and diagnose's refusal of an empty list
with tens of points of structure."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tests.helpers import TEST_DATA, run_cli

FOLDER = TEST_DATA / "independent_drive2"
TRUTH = json.loads((FOLDER / "truth.json").read_text())
READ = ["--generic", "--time-unit", "ms", "--sep", ";", "--skip-rows", "1", "--columns", "time_s=time_ms"]
IDENT, MEAS = FOLDER / "identify.csv.gz", FOLDER / "measured.csv.gz"


def _table(path):
    d = pd.read_csv(path, sep=";", comment="#")
    return d["voltage_V"].to_numpy(), d["position_m"].to_numpy(), 1e3 / float(np.median(np.diff(d["time_ms"])))


def test_the_spring_share_tells_drives_from_stages_with_a_spring():
    """The equation-error share of k x beyond the input, velocity and static forces: under the 20 % threshold
    on both runs of this drive and the other independent drive, far above it on a stage with a spring (the
    development set's 'none', a mass-spring-damper)."""
    from nanocal.analysis.identify.record import SPRING_MIN_SHARE, spring_share

    for path in (IDENT, MEAS):
        assert spring_share(*_table(path)) < 0.5 * SPRING_MIN_SHARE  # (measured 0.0021 and 0.055)
    for path in (TEST_DATA / "independent_drive" / "identify.csv.gz", TEST_DATA / "devset" / "none" / "identify.csv.gz"):
        d = pd.read_csv(path)
        share = spring_share(d["voltage_V"].to_numpy(), d["position_m"].to_numpy(), 1.0 / np.median(np.diff(d["time_s"])))
        assert (share < SPRING_MIN_SHARE) == ("drive" in path.parent.name), (path, share)
    # a stage with a spring, simulated here in closed form (exact ZOH of m x'' = kf u - c v - k x)
    from scipy import signal

    m, c, k, kf, fs = 1.8, 20.0, 2.5e4, 35.0, 5000.0
    u = np.random.default_rng(0).normal(0, 0.05, 20000)
    sysd = signal.cont2discrete(([kf / m], [1, c / m, k / m]), 1 / fs, method="zoh")
    y = signal.dlsim((np.squeeze(sysd[0]), sysd[1], 1 / fs), u)[1].ravel()
    assert spring_share(u, y + np.random.default_rng(1).normal(0, 1e-9, y.size), fs) > 0.9


def test_diagnose_refuses_an_empty_list_with_tens_of_points_of_structure():
    """effects [] with structure worth >= 10 points: exit 1 (a failed diagnosis), never `effects: []` beside it."""
    from nanocal.commands.diagnose import UNNAMED_FAILURE_POINTS, _refuse_unnamed_structure
    from nanocal.errors import Failure

    base = {"fit_percent": {"before": 10.0, "after": 13.3}}
    with pytest.raises(Failure, match="named no effect, yet structure worth 59.6 points"):
        _refuse_unnamed_structure({**base, "effects": [], "remaining": {"structured": True, "fit_gain_points": 59.6}}, None)
    # below the threshold, not structured, or with an effect named: no refusal
    _refuse_unnamed_structure({**base, "effects": [], "remaining": {"structured": True,
                                                                    "fit_gain_points": UNNAMED_FAILURE_POINTS / 2}}, None)
    _refuse_unnamed_structure({**base, "effects": [], "remaining": {"structured": False, "fit_gain_points": 0.0}}, None)
    _refuse_unnamed_structure({**base, "effects": [{"effect": "x"}],
                               "remaining": {"structured": True, "fit_gain_points": 59.6}}, None)


def _drive_model(tmp_path, m, c, k=0.0):
    from nanocal.model import default_model

    path = tmp_path / f"drive_{k:g}.toml"
    default_model().replace(spring="linear", effects=()).with_linear(
        mass_kg=m, damping_Ns_per_m=c, stiffness_N_per_m=k).save(path)
    return path


def test_keep_stiffness_accepts_a_drive_models_k_0(tmp_path):
    """--keep-stiffness with a model of k = 0: the integrating fit, k stays 0, m and c estimated (the
    equation-error estimate here, since friction makes a linear integrator's simulation drift)."""
    model = _drive_model(tmp_path, 30.0, 200.0)
    r = run_cli(["identify", IDENT, *READ, "--model", model, "--keep-stiffness", "--out", tmp_path / "k.toml",
                 "--no-report", "--json"], check_rc=0)
    out = json.loads(r.stdout)
    assert out["physical"]["stiffness_N_per_m"] == 0.0 and out["keep_stiffness"] is True
    p = TRUTH["plant"]
    # the model's force unit: kf of the model per newton of the drive; m within 50 % (friction biases the
    # linear equation error; diagnose refines it)
    scale = out["gain_N_per_V"] / p["kf_N_per_V"]
    assert out["physical"]["mass_kg"] == pytest.approx(p["m_kg"] * scale, rel=0.5)
    r = run_cli(["identify", IDENT, *READ, "--model", model, "--keep-stiffness", "--offset", "--no-report"], check_rc=2)
    assert r.stderr.startswith("error:") and len(r.stderr.strip().splitlines()) == 1


def test_compare_estimate_keeps_rest_on_a_record_at_rest(tmp_path):
    """A record that starts at rest (the drive's own runs) and a linear integrator that lacks the friction:
    the least-squares start is ill-determined (it drifts with the missing force); the estimate keeps rest
    and its fit is the fit from rest."""
    import nanocal
    from nanocal.records.loading import read

    p = TRUTH["plant"]
    scale = 35.14 / p["kf_N_per_V"]
    model = nanocal.load_model(_drive_model(tmp_path, 1.3 * p["m_kg"] * scale, 1.9 * p["c_Ns_per_m"] * scale))
    rec = read(MEAS, generic=True, time_unit="ms", sep=";", skip_rows=1, columns={"time_s": "time_ms"})
    zero = nanocal.compare([rec], model, generic=True)
    est = nanocal.compare([rec], model, generic=True, initial_state="estimate")
    state = est.records[0].initial_state
    assert state["state"] == "rest" and state["position_m"] == 0.0 and state["velocity_mps"] == 0.0, state
    assert "rest_kept" in state
    assert est.fit_percent == pytest.approx(zero.fit_percent, abs=1e-9)


@pytest.mark.slow
def test_a_users_drive_through_the_documented_path(tmp_path):
    """identify --generic (k = 0 found by itself) -> diagnose --generic on the first run names
    coulomb_friction, c/m and Fc/m within 10 % of the truth; compare on the second run >= 98 %, and from
    an estimated initial state no worse than from rest by 0.5 point."""
    p = TRUTH["plant"]
    r = run_cli(["identify", IDENT, *READ, "--out", tmp_path / "m.toml", "--no-report", "--json"], check_rc=0)
    ident = json.loads(r.stdout)
    assert ident["physical"]["stiffness_N_per_m"] == 0.0 and ident["transfer_function"]["den"][2] == 0.0
    r = run_cli(["diagnose", IDENT, *READ, "--model", tmp_path / "m.toml", "--out", tmp_path / "d.toml",
                 "--no-report", "--json"], check_rc=0)
    out = json.loads(r.stdout)
    names = [e["effect"] for e in out["effects"]]
    assert "coulomb_friction" in names, out["effects"]
    from nanocal.model import load

    lin = load(tmp_path / "d.toml").linear
    assert lin.stiffness_N_per_m == 0.0
    fc = next(e["params"]["force_N"] for e in out["effects"] if e["effect"] == "coulomb_friction")
    assert lin.damping_Ns_per_m / lin.mass_kg == pytest.approx(p["c_Ns_per_m"] / p["m_kg"], rel=0.10)
    assert fc / lin.mass_kg == pytest.approx(p["Fc_N"] / p["m_kg"], rel=0.10)
    fits = {}
    for state in ("zero", "estimate"):
        r = run_cli(["compare", MEAS, *READ, "--model", tmp_path / "d.toml", "--initial-state", state,
                     "--no-report", "--json"], check_rc=0)
        fits[state] = json.loads(r.stdout)["fit_percent"]
    assert fits["zero"] >= 98.0, fits
    assert fits["estimate"] >= fits["zero"] - 0.5, fits
