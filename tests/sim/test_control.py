"""The controller pipeline (chapters 4-5) against the thesis's numbers and python-control."""

import json
import os

import numpy as np
import pytest

from nanocal.sim.controller import (
    OBSERVER_GAINS,
    observe,
    simulate_closed_loop,
    step_references,
    ultimate_by_margin,
    ultimate_by_simulation,
    zn_gains,
)
from nanocal.model import THEORETICAL_LAW, default_model
from tests.helpers import run_cli

FS = 1000.0


def cli(args, cwd):
    return run_cli(args, cwd, timeout=300)


# ---- Ziegler-Nichols ----------------------------------------------------------------------------


def test_tune_pid_reproduces_table_4_2(tmp_path):
    # --ultimate-gain is in V/m: Table 4.2's Ku = 1.0639 units of pid_unit_V_per_m
    ku_si = 1.0639 * default_model().controller.pid_unit_V_per_m
    p = cli(["tune-pid", "--ultimate-gain", repr(ku_si), "--ultimate-period", "0.023", "--rule", "no-overshoot",
             "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["kp"] == pytest.approx(0.2128, abs=5e-5)
    assert r["ki"] == pytest.approx(18.50, abs=5e-3)
    assert r["kd"] == pytest.approx(0.001631, abs=5e-7)
    assert r["ultimate_gain"] == pytest.approx(1.0639, rel=1e-12) and r["ultimate_period_s"] == 0.023


@pytest.mark.parametrize("rule,kp,ti,td", [("pi", 0.45, 1 / 1.2, 0), ("classic", 0.6, 0.5, 0.125),
                                           ("pessen", 0.7, 0.4, 0.15), ("no-overshoot", 0.2, 0.5, 1 / 3)])
def test_zn_rules_of_table_4_1(rule, kp, ti, td):
    ku, tu = 2.0, 0.05
    g = zn_gains(ku, tu, rule)
    assert g[0] == pytest.approx(kp * ku)
    assert g[1] == pytest.approx(kp * ku / (ti * tu))
    assert g[2] == pytest.approx(kp * ku * td * tu)


def test_ultimate_gain_by_simulation_agrees_with_gain_margin():
    m = default_model()
    ku_sim, tu_sim = ultimate_by_simulation(m)
    ku_gm, tu_gm = ultimate_by_margin(m)
    assert ku_sim == pytest.approx(ku_gm, rel=1e-3)
    assert tu_sim == pytest.approx(tu_gm, rel=1e-3)
    # the thesis measured Tu = 23 ms on the rig
    assert tu_sim == pytest.approx(0.023, rel=0.05)
    # a plant of other values: the two methods still agree
    other = m.with_linear(mass_kg=3.1, damping_Ns_per_m=60.0, stiffness_N_per_m=90000.0)
    a, b = ultimate_by_simulation(other), ultimate_by_margin(other)
    assert a[0] == pytest.approx(b[0], rel=1e-3) and a[1] == pytest.approx(b[1], rel=1e-3)


def test_tune_pid_search_writes_model(tmp_path):
    p = cli(["tune-pid", "--rule", "classic", "--out", "tuned.toml", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    from nanocal.model import load

    tuned = load(tmp_path / "tuned.toml")
    assert tuned.controller.kp == pytest.approx(0.6 * r["ultimate_gain"])
    assert r["margin_check"]["relative_difference_gain"] < 1e-3


# ---- observer (Fig. 4.12, eq. 4.5) --------------------------------------------------------------


@pytest.mark.parametrize("gains", list(OBSERVER_GAINS))
def test_observer_transfer_function_has_eq_4_5_denominator(gains):
    import control

    L1, L2 = OBSERVER_GAINS[gains]
    T = 1e-3
    z = control.tf([1, 0], [1], T)
    # the block diagram of Fig. 4.12, assembled by python-control
    forward = (z + 1) / (z - 1) * (L1 / (z * (z - 1)) + L2 / z)
    closed = control.minreal(control.feedback(forward, 1), verbose=False)
    den = np.array(closed.den[0][0]) / closed.den[0][0][0]
    np.testing.assert_allclose(den, [1, L2 - 2, L1 + 1, L1 - L2], atol=1e-12)
    num = np.array(closed.num[0][0]) / closed.den[0][0][0]
    np.testing.assert_allclose(num, [L2, L1, L1 - L2], atol=1e-12)  # DESIGN.md's corrected numerator
    # nanocal's observer runs exactly that system
    y = np.random.default_rng(1).normal(size=400).cumsum() * 1e-6
    xh, _ = observe(y, gains)
    resp = control.forced_response(closed, U=y)
    np.testing.assert_allclose(xh, resp.outputs, atol=1e-15)


def test_observer_tracks_a_ramp_velocity():
    v = 0.01
    x = v * np.arange(2000) / FS
    _, vh = observe(x, "medium")
    assert vh[-1] == pytest.approx(v, rel=1e-6)


# ---- references ---------------------------------------------------------------------------------


def test_references_as_fig_4_4():
    from nanocal.signals import s_curve_analytic

    r = step_references(1e-3, 0.1, 0.5, FS, start_s=0.05)
    assert r.position_m[-1] == pytest.approx(1e-3)
    assert r.velocity_mps[-1] == 0 and r.acceleration_mps2[-2:].tolist() == [0.0, 0.0]
    np.testing.assert_allclose(np.cumsum(r.velocity_mps[:-1]) / FS, r.position_m[:-1], atol=1e-15)
    # against the exact derivatives of eq. 4.1: a backward difference is the exact derivative
    # half a sample earlier, so it agrees to O(Ts^2) there
    ex = s_curve_analytic(1e-3, 0.1, FS, start_s=0.05, hold_s=0.35)
    mid = ex.velocity_mps - 0.5 / FS * ex.acceleration_mps2
    k = np.arange(r.velocity_mps.size)
    smooth = (np.abs(k - 50) > 1) & (np.abs(k - 150) > 1) & (k > 0) & (k < k[-1])  # eq. 4.1's acceleration jumps at 50, 150
    np.testing.assert_allclose(r.velocity_mps[smooth], mid[smooth], atol=2e-3 * np.max(ex.velocity_mps))
    assert np.max(r.velocity_mps) == pytest.approx(np.pi * 1e-3 / 0.2, rel=2e-3)  # pi s / (2 t_rise)


# ---- steps on the default rig (truth: the tuned law) --------------------------------------------

TARGETS = (1e-4, -1e-4, 8e-4, -8e-4, 1e-3, -1e-3)
# Table 5.1, pre-tuning: the largest error, as % of the target (sign: reference - position)
THESIS_PRE = {1e-4: 10.0, -1e-4: -9.0, 8e-4: 6.0, -8e-4: -5.0, 1e-3: 6.5, -1e-3: 4.5}


def _max_error_percent(target, law=None, seed=3):
    m = default_model()
    res = simulate_closed_loop(m, step_references(target, 0.1, 1.5, FS), law=law, seed=seed)
    e = res.reference_m - res.position_m
    i = np.argmax(np.abs(e))
    return 100 * e[i] / abs(target)


@pytest.mark.parametrize("target", TARGETS)
def test_tuned_law_keeps_every_step_within_2_percent(target):
    assert abs(_max_error_percent(target)) <= 2.0


@pytest.mark.parametrize("target", TARGETS)
def test_theoretical_law_shows_the_pre_tuning_pattern(target):
    got = _max_error_percent(target, law=THEORETICAL_LAW)
    want = THESIS_PRE[target]
    assert np.sign(got) == np.sign(want), (got, want)
    assert abs(want) / 2 <= abs(got) <= 2 * abs(want), (got, want)


def test_theoretical_law_errors_follow_the_force_mismatch():
    # independent check of the mechanism: at 0.1 mm the theory lacks errorL*x of force,
    # so the stage falls short by about that force over the total stiffness
    m = default_model()
    short_N = m.force_law.positive.errorL_N_per_m * 1e-4
    k_true = m.flexure.k_cbpm_N_per_m + m.flexure.k_xyz_N_per_m + m.force_law.positive.errorL_N_per_m
    bound = short_N / k_true  # no feedback at all
    got = _max_error_percent(1e-4, law=THEORETICAL_LAW) / 100 * 1e-4
    assert 0.5 * bound < got <= bound


# ---- resolution (section 4.1.4) ------------------------------------------------------------------


def _hold_std(velocity, seeds=range(4)):
    m = default_model().with_controller(velocity=velocity)
    refs = step_references(1e-7, 0.1, 10.15, FS)
    s = [np.std(simulate_closed_loop(m, refs, seed=k).position_m[1000:] - 1e-7) for k in seeds]
    return float(np.sqrt(np.mean(np.square(s))))


def test_calibrated_noise_gives_the_thesis_derivative_resolution():
    # the calibrated amplifier noise reproduces the 16.9 nm the thesis measured with the derivative
    assert _hold_std("derivative") == pytest.approx(16.9e-9, rel=0.2)


@pytest.mark.xfail(strict=True, reason="not reproducible with Table 4.2/4.3: the medium observer's poles (31 Hz) "
                   "lie below the 42 Hz mode, its lag removes damping and quantisation sustains a ~47 nm limit "
                   "cycle; the thesis measured 9.7 nm (observer) against 16.9 nm (derivative)")
def test_medium_observer_beats_the_derivative_as_in_the_thesis():
    obs = _hold_std("observer-medium")
    assert obs == pytest.approx(9.7e-9, rel=0.2)
    assert obs < _hold_std("derivative")


# ---- failures -----------------------------------------------------------------------------------


def test_unstable_gains_exit_1(tmp_path):
    # 5 Table 4.2 units (the model's kp is 0.21) in V/m
    p = cli(["step", "--target", "0.0001", "--kp", repr(5 * default_model().controller.pid_unit_V_per_m)], tmp_path)
    assert p.returncode == 1, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "unstable" in lines[0]
    # no report that looks complete: at most a hidden .partial folder marked INCOMPLETE
    reports = tmp_path / "reports"
    left = list(reports.iterdir()) if reports.exists() else []
    assert all(f.name.startswith(".") and (f / "INCOMPLETE").is_file() and not (f / "run.json").exists() for f in left)


def test_step_cli_json_and_report(tmp_path):
    p = cli(["step", "--target", "0.0008", "--json", "--out", "s.csv"], tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    for key in ("target_m", "max_transient_error_m", "max_transient_error_percent", "steady_state_error_m",
                "noise_std_m", "overshoot_percent", "settling_time_s"):
        assert key in r
    assert abs(r["max_transient_error_percent"]) <= 2.0
    chk = json.loads(cli(["check", "s.csv", "--json"], tmp_path).stdout)
    assert chk["kind"] == "closed"
    assert (tmp_path / r["report"] / "step.png").is_file() if not os.path.isabs(r["report"]) else \
        (os.path.isfile(os.path.join(r["report"], "step.png")))


def test_closed_loop_record_voltage_is_what_drives_the_plant():
    # CONTRACT: voltage_V is the command at the amplifier input. Replaying it open loop on the
    # same plant must give the same positions (ideal instruments, so nothing is random).
    from nanocal.sim.plant import simulate_open_loop

    m = default_model()
    res = simulate_closed_loop(m, step_references(6e-4, 0.1, 0.8, FS), ideal=True)
    replay = simulate_open_loop(m, res.voltage_V, ideal=True)
    np.testing.assert_allclose(replay.position_m, res.true_position_m, rtol=0, atol=1e-13)
    assert res.command_V[0 : res.time_s.size - 1] == pytest.approx(res.voltage_V[1:])
