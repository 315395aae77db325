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
    # a drive without a spring (its search starts from the mass, not a static stiffness it lacks)
    import nanocal

    drive = nanocal.new_model(6.0, mass_kg=5.0, damping_Ns_per_m=30.0, stiffness_N_per_m=0.0)
    a, b = ultimate_by_simulation(drive), ultimate_by_margin(drive)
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
# Figures from an independent re-simulation (no nanocal code, the issue of --observer-force): a
# 100 nm hold on the thesis rig, 1 kHz, amplifier noise calibrated on the derivative.
RESIM_COMMANDED_NM = {"observer-low": 155.0, "observer-medium": 50.0, "observer-high": 22.0}
RESIM_APPLIED_MEDIUM_NM = 7.9
HOLD_SEEDS = range(16)  # one seed's spread is about 0.2 nm (applied) to 3 nm (low, commanded)


def _hold_std(velocity, observer_force="commanded", seeds=HOLD_SEEDS, model=None):
    """The rms over seeds of the encoder's standard deviation during a 100 nm hold (after 1 s)."""
    m = (default_model() if model is None else model).with_controller(velocity=velocity, observer_force=observer_force)
    refs = step_references(1e-7, 0.1, 10.15, FS)
    s = [np.std(simulate_closed_loop(m, refs, seed=k).position_m[1000:] - 1e-7) for k in seeds]
    return float(np.sqrt(np.mean(np.square(s))))


def _observer_matrices(gains):
    """(A, B) of the kernel's observer step as a linear map of its state [x^, S, e_prev] and input y,
    probed one unit vector at a time (no acceleration input)."""
    from nanocal.sim.kernels import _observer_step

    L1, L2 = OBSERVER_GAINS[gains]
    A = np.empty((3, 3))
    for j in range(3):
        obs = np.zeros(3)
        obs[j] = 1.0
        _observer_step(obs, 0.0, 0.0, L1, L2, 1e-3)
        A[:, j] = obs
    obs = np.zeros(3)
    _observer_step(obs, 1.0, 0.0, L1, L2, 1e-3)
    return A, obs.copy()


@pytest.mark.parametrize("gains", list(OBSERVER_GAINS))
def test_observer_poles_are_those_of_fig_4_12(gains):
    import control

    L1, L2 = OBSERVER_GAINS[gains]
    z = control.tf([1, 0], [1], 1e-3)
    closed = control.minreal(control.feedback((z + 1) / (z - 1) * (L1 / (z * (z - 1)) + L2 / z), 1),
                             verbose=False)  # Fig. 4.12 (minreal drops the pole-zero pair at z = 0 of the sum)
    want = np.sort_complex(control.poles(closed))
    A, _ = _observer_matrices(gains)
    got = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_medium_observer_poles_as_the_independent_resimulation():
    # |z| = 0.821 at +-31.0 Hz plus a real pole at 0.218
    A, _ = _observer_matrices("medium")
    p = np.linalg.eigvals(A)
    osc = p[np.abs(p.imag) > 0]
    real = p[np.abs(p.imag) == 0]
    assert np.abs(osc) == pytest.approx([0.821, 0.821], abs=5e-4)
    assert np.abs(np.angle(osc)) / (2 * np.pi * 1e-3) == pytest.approx([31.0, 31.0], abs=0.05)
    assert real == pytest.approx([0.218], abs=5e-4)


def test_medium_observer_lags_the_42_hz_mode_four_times_the_derivative():
    # at 42.4 Hz (the stage's mode) the medium observer's velocity lags 31 deg, the backward
    # difference's omega T / 2 = 7.6 deg
    f, T, n = 42.4, 1e-3, 20000
    t = np.arange(n) * T
    x = 1e-6 * np.sin(2 * np.pi * f * t)
    ref = np.exp(-2j * np.pi * f * t[n // 2:])

    def lag_deg(v):  # the estimate's phase behind the true velocity cos(w t)
        return -np.degrees(np.angle(np.sum(v[n // 2:] * ref) / np.sum(np.cos(2 * np.pi * f * t[n // 2:]) * ref)))

    _, vh = observe(x, "medium")
    assert lag_deg(vh) == pytest.approx(31.0, abs=1.0)
    assert lag_deg(np.r_[0.0, np.diff(x) / T]) == pytest.approx(np.degrees(np.pi * f * T), abs=0.01)


def test_calibrated_noise_gives_the_thesis_derivative_resolution():
    # the calibrated amplifier noise reproduces the 16.9 nm the thesis measured with the derivative
    assert _hold_std("derivative") == pytest.approx(16.9e-9, rel=0.2)


@pytest.mark.parametrize("velocity", list(RESIM_COMMANDED_NM))
def test_observer_fed_the_commanded_force_holds_as_the_independent_resimulation(velocity):
    assert _hold_std(velocity) == pytest.approx(RESIM_COMMANDED_NM[velocity] * 1e-9, rel=0.2)


def test_medium_observer_with_the_commanded_force_sustains_a_limit_cycle():
    # without amplifier noise the DAC and encoder rounding alone keep the stage moving: the
    # commanded observer's lag drives a limit cycle far above the 5 nm encoder step
    import dataclasses

    m = default_model()
    quiet = m.replace(rig=dataclasses.replace(m.rig, amplifier_noise_V_rms=0.0))
    cycle = _hold_std("observer-medium", seeds=[0], model=quiet)
    assert cycle > 40e-9
    assert cycle > 2 * _hold_std("derivative", seeds=[0], model=quiet)
    assert _hold_std("observer-medium", "applied", seeds=[0], model=quiet) < cycle / 5  # fed the DAC: no cycle


def test_observer_fed_the_applied_force_beats_the_derivative_as_in_the_thesis():
    obs = _hold_std("observer-medium", "applied")
    assert obs == pytest.approx(9.7e-9, rel=0.2)  # the thesis, section 4.1.4
    assert obs == pytest.approx(RESIM_APPLIED_MEDIUM_NM * 1e-9, rel=0.1)  # the independent re-simulation
    assert obs < _hold_std("derivative")


@pytest.mark.parametrize("delay", [1, 2, 0])
def test_applied_observer_is_fed_the_dac_code_at_the_amplifier(delay):
    # re-run the observer outside the loop on the loop's own encoder record with kf kd u / m, u the
    # record's voltage_V (CONTRACT: the DAC code at the amplifier during each sample): it must give
    # the loop's velocity estimate sample for sample. Without a computation delay the code of a
    # sample is computed from that sample's estimate, so the observer can only have the one before.
    m = default_model().with_controller(observer_force="applied", computation_delay_samples=delay)
    res = simulate_closed_loop(m, step_references(2e-4, 0.1, 0.6, FS), seed=5)
    assert res.unstable_at < 0
    u = res.voltage_V
    assert np.all(np.abs(u / m.rig.dac_step_V - np.round(u / m.rig.dac_step_V)) < 1e-6)  # DAC codes
    if delay == 0:
        u = np.r_[0.0, u[:-1]]
    applied = u * m.linear.gain_N_per_V / m.linear.mass_kg
    _, vh = observe(res.position_m, "medium", acceleration_mps2=applied)
    np.testing.assert_allclose(res.velocity_estimate_mps, vh, rtol=0, atol=1e-12)
    commanded = simulate_closed_loop(m.with_controller(observer_force="commanded"),
                                     step_references(2e-4, 0.1, 0.6, FS), seed=5)
    assert np.max(np.abs(commanded.velocity_estimate_mps - res.velocity_estimate_mps)) > 1e-5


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


def test_step_observer_force_option(tmp_path):
    p = cli(["step", "--target", "1e-7", "--duration", "3", "--observer-force", "applied", "--json", "--no-report"],
            tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["controller"]["observer_force"] == "applied" and r["controller"]["velocity"] == "observer-medium"
    assert {"kp_V_per_m", "ki_V_per_m_s", "kd_V_s_per_m"} <= set(r["controller"])
    assert r["warnings"] == []
    q = json.loads(cli(["step", "--target", "1e-7", "--duration", "3", "--json", "--no-report"], tmp_path).stdout)
    assert q["controller"]["observer_force"] == "commanded"  # the model's default, as the thesis
    assert r["noise_std_m"] < q["noise_std_m"] / 3  # the hold's limit cycle is gone
    # with the backward-difference velocity there is no observer to feed: said, not silently ignored
    d = cli(["step", "--target", "1e-4", "--velocity", "derivative", "--observer-force", "applied", "--json",
             "--no-report"], tmp_path)
    assert d.returncode == 0, d.stderr
    assert "changes nothing" in d.stderr and "derivative" in d.stderr
    assert "changes nothing" in json.loads(d.stdout)["warnings"][0]


def test_closed_loop_record_voltage_is_what_drives_the_plant():
    # CONTRACT: voltage_V is the command at the amplifier input. Replaying it open loop on the
    # same plant must give the same positions (ideal instruments, so nothing is random).
    from nanocal.sim.plant import simulate_open_loop

    m = default_model()
    res = simulate_closed_loop(m, step_references(6e-4, 0.1, 0.8, FS), ideal=True)
    replay = simulate_open_loop(m, res.voltage_V, ideal=True)
    np.testing.assert_allclose(replay.position_m, res.true_position_m, rtol=0, atol=1e-13)
    assert res.command_V[0 : res.time_s.size - 1] == pytest.approx(res.voltage_V[1:])
