"""The plant simulator against independent numbers: exact ZOH discretisation (scipy), the thesis
force law written out here from Appendix D, closed-form effect signatures."""

import math

import numpy as np
import pytest
import scipy.signal as ss

from nanocal.analysis.frequency import find_resonances, h1_estimate
from nanocal.model import Effect, default_model
from nanocal.sim.plant import simulate_open_loop

FS = 1000.0
TS = 1.0 / FS


def prbs_input(seconds=10.0, amp=0.2, hold=3, seed=3):
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    return np.repeat(rng.choice([-amp, amp], n // hold + 1), hold)[:n]


def linear_model(**changes):
    m = default_model().replace(spring="linear")
    return m.with_linear(**changes) if changes else m


def thesis_law_force(x, errorL, errorN):
    """Appendix D's delta(x) with Appendix A values, written out independently of nanocal."""
    E = 69e9
    W, T, l = 0.04, 0.001, 0.05
    kt_cbpm = 4 * (E * W * T**3) / l**3
    ei = E * W * T**3 / 12
    d = 12 / (T / l) ** 2
    kt_xyz = 24 * (E * 0.001 * 0.001**3) / 0.05**3
    D = l**5 / d + x**2 * l**3 / 700
    return (kt_cbpm + kt_xyz + errorL) * x + errorN * ei * x**3 / D


def staircase(levels, dwell_s):
    return np.concatenate([np.full(int(dwell_s * FS), v) for v in levels])


def settled_ends(levels, dwell_s, x):
    n = int(dwell_s * FS)
    return np.array([x[(i + 1) * n - 1] for i in range(len(levels))])


# ---- linear plant -------------------------------------------------------------------------------


def test_linear_matches_exact_zoh_discretisation():
    m = linear_model()
    u = prbs_input(10.0)
    sim = simulate_open_loop(m, u, ideal=True)
    lin = m.linear
    A, B, C, D, _ = ss.cont2discrete(
        ss.tf2ss([lin.gain_N_per_V], [lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m]), TS, method="zoh"
    )
    x = np.zeros(A.shape[0])
    y = np.empty(u.size)
    for k in range(u.size):
        y[k] = (C @ x).item() + D.item() * u[k]
        x = A @ x + B[:, 0] * u[k]
    assert np.max(np.abs(sim.position_m - y)) <= 1e-6 * np.max(np.abs(y))


def test_nonlinear_integrator_converges_to_the_exact_path_with_fourth_order():
    # a negligible friction force forces the RK4 path on a linear plant; against the exact
    # discretisation its error must fall ~16x per halving of the substep (RK4 is 4th order)
    m = linear_model()
    u = prbs_input(3.0)
    exact = simulate_open_loop(m, u, ideal=True).position_m
    mf = m.with_effects([Effect("coulomb_friction", {"force_N": 1e-12})])
    errs = [np.max(np.abs(simulate_open_loop(mf, u, ideal=True, substeps=n).position_m - exact)) for n in (2, 4, 8)]
    peak = np.max(np.abs(exact))
    assert errs[2] <= 1e-6 * peak
    assert 10 < errs[0] / errs[1] < 24 and 10 < errs[1] / errs[2] < 24, errs
    # and the default substep keeps the error small against the response
    default = simulate_open_loop(mf, u, ideal=True).position_m
    assert np.max(np.abs(default - exact)) <= 1e-4 * peak


def test_coulomb_friction_holds_the_stage_when_the_drive_is_too_weak():
    fc = 2.0
    m = linear_model().with_effects([Effect("coulomb_friction", {"force_N": fc})])
    weak = np.full(500, 0.9 * fc / m.linear.gain_N_per_V)  # less force than friction
    assert np.all(simulate_open_loop(m, weak, ideal=True).position_m == 0.0)
    strong = np.full(2000, 3 * fc / m.linear.gain_N_per_V)
    x = simulate_open_loop(m, strong, ideal=True).position_m
    # it moves, and comes to rest where spring + friction balance the drive: x in [(F-Fc)/k, (F+Fc)/k]
    F, k = 3 * fc, m.linear.stiffness_N_per_m
    assert (F - fc) / k * (1 - 1e-9) <= x[-1] <= (F + fc) / k * (1 + 1e-9)
    assert np.all(np.diff(x[-200:]) == 0.0)  # stuck at the end


def test_foh_converges_to_fine_grid_interpolated_input():
    m = linear_model()
    u = prbs_input(1.0, hold=7)
    sim = simulate_open_loop(m, u, ideal=True, intersample="foh")
    R = 400
    tf = np.arange(u.size * R) / R
    uf = np.interp(tf, np.arange(u.size), u)
    lin = m.linear
    sysd = ss.cont2discrete(ss.tf2ss([lin.gain_N_per_V], [lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m]),
                            TS / R, method="zoh")
    _, y, _ = ss.dlsim(sysd, uf, t=tf * TS)
    y = y[::R, 0]
    # the fine ZOH lags the ramp by half a fine step; that bounds the agreement
    assert np.max(np.abs(sim.position_m - y)) <= 5e-4 * np.max(np.abs(y))


# ---- nonlinear force law ------------------------------------------------------------------------


def test_static_force_equals_thesis_law_over_pm_2mm():
    # stronger amplifier so that 445 N is reachable; extra damping only speeds settling
    m = default_model().with_linear(amplifier_gain_A_per_V=2.0, damping_Ns_per_m=500.0)
    m = m.with_rig(amplifier_current_limit_A=30.0)
    law = m.force_law
    targets = np.linspace(-2e-3, 2e-3, 21)
    targets = targets[targets != 0][:20]
    side = [law.positive if x > 0 else law.negative for x in targets]
    forces = np.array([thesis_law_force(x, s.errorL_N_per_m, s.errorN) for x, s in zip(targets, side)])
    volts = forces / m.linear.gain_N_per_V
    dwell = 0.4
    sim = simulate_open_loop(m, staircase(volts, dwell), ideal=True)
    x_end = settled_ends(volts, dwell, sim.position_m)
    law_at_x = np.array(
        [thesis_law_force(x, s.errorL_N_per_m, s.errorN) for x, s in zip(x_end, side)]
    )
    np.testing.assert_allclose(law_at_x, forces, rtol=1e-6)
    np.testing.assert_allclose(x_end, targets, rtol=1e-6)


# ---- effects: each shows its signature ----------------------------------------------------------


def test_resonance_effect_puts_a_peak_at_its_frequency():
    base = linear_model()
    m = base.with_effects([Effect("resonance", {"frequency_hz": 107.0, "damping_ratio": 0.02, "weight": 0.05})])
    u = prbs_input(60.0, amp=0.5, hold=1)
    sim = simulate_open_loop(m, u, seed=11)
    frf = h1_estimate(sim.voltage_V, sim.position_m, FS, segment_s=4.0)
    peaks = [r.frequency_Hz for r in find_resonances(frf, min_prominence_db=6.0)]
    assert any(abs(f - 107.0) <= 1.0 for f in peaks), peaks
    assert any(abs(f - 42.4) <= 1.0 for f in peaks), peaks
    plain = simulate_open_loop(base, u, seed=11)
    plain_peaks = [r.frequency_Hz for r in find_resonances(h1_estimate(plain.voltage_V, plain.position_m, FS, segment_s=4.0), min_prominence_db=6.0)]
    assert not any(abs(f - 107.0) <= 5.0 for f in plain_peaks), plain_peaks


@pytest.mark.parametrize("delay", [2e-3, 2.5e-3])
def test_time_delay_adds_linear_phase_lag(delay):
    base = linear_model()
    u = prbs_input(20.0, hold=1)
    y0 = simulate_open_loop(base, u, ideal=True).position_m
    y1 = simulate_open_loop(base.with_effects([Effect("time_delay", {"delay_s": delay})]), u, ideal=True).position_m
    if delay == 2e-3:  # a whole number of samples: the output is exactly shifted
        np.testing.assert_allclose(y1[2:], y0[:-2], atol=1e-15)
    h0 = h1_estimate(u, y0, FS, segment_s=2.0)
    h1 = h1_estimate(u, y1, FS, segment_s=2.0)
    band = (h0.frequency_Hz > 5) & (h0.frequency_Hz < 200)
    lag = -np.unwrap(np.angle(h1.response[band] / h0.response[band]))
    # Welch segments see a slightly different (delayed) window of the output: a small bias only
    np.testing.assert_allclose(lag, 2 * np.pi * h0.frequency_Hz[band] * delay, atol=0.01)


def test_actuator_lag_is_a_first_order_filter():
    tau = 1.12e-3
    base = linear_model()
    # a sine held by the ZOH; compare the steady-state ratio with 1/(1 + j w tau)
    for f_hz in (20.0, 80.0, 150.0):
        t = np.arange(int(4.0 * FS)) * TS
        u = 0.2 * np.sin(2 * np.pi * f_hz * t)
        y0 = simulate_open_loop(base, u, ideal=True).position_m
        y1 = simulate_open_loop(base.with_effects([Effect("actuator_lag", {"time_constant_s": tau})]), u, ideal=True).position_m
        seg = slice(int(2.0 * FS), None)
        e = np.exp(-2j * np.pi * f_hz * t[seg])
        r = np.sum(y1[seg] * e) / np.sum(y0[seg] * e)
        # the held input is not a pure sine; compare against the exact continuous lag of the
        # ZOH staircase within a small tolerance
        expected = 1 / (1 + 2j * np.pi * f_hz * tau)
        assert abs(r - expected) < 0.01 * abs(expected), (f_hz, r, expected)


def test_saturation_clips_force_at_its_limit():
    m = linear_model().with_effects([Effect("saturation", {"limit_A": 0.5})])
    u = 2.0 * np.sin(2 * np.pi * 5 * np.arange(2000) * TS)
    sim = simulate_open_loop(m, u, ideal=True)
    limit_N = 0.5 * m.linear.force_constant_N_per_A
    assert np.max(np.abs(sim.force_N)) == pytest.approx(limit_N, rel=1e-12)
    assert np.mean(np.abs(sim.force_N) >= limit_N * (1 - 1e-12)) > 0.5  # clipped much of the time
    free = simulate_open_loop(linear_model(), u, ideal=True)
    assert np.max(np.abs(free.force_N)) == pytest.approx(2.0 * m.linear.gain_N_per_V, rel=1e-3)


def test_coulomb_friction_opposes_velocity_with_its_force():
    fc = 0.8
    m = linear_model().with_effects([Effect("coulomb_friction", {"force_N": fc})])
    t = np.arange(int(3.0 * FS)) * TS
    u = 1.0 * np.sin(2 * np.pi * 3.0 * t)
    sim = simulate_open_loop(m, u, ideal=True)
    lin = m.linear
    x, v = sim.true_position_m, sim.velocity_mps
    # residual of eq. 3.2 over each sample interval (force held, mean acceleration, mid-point
    # velocity and position): what the linear model does not explain
    a = np.diff(v) / TS
    vm, xm = 0.5 * (v[1:] + v[:-1]), 0.5 * (x[1:] + x[:-1])
    resid = sim.force_N[:-1] - lin.mass_kg * a - lin.damping_Ns_per_m * vm - lin.stiffness_N_per_m * xm
    moving = (np.abs(v[1:]) > 1e-3) & (np.abs(v[:-1]) > 1e-3)
    moving[: int(0.5 * FS)] = False
    v = vm
    est = np.median(resid[moving] * np.sign(v[moving]))
    assert est == pytest.approx(fc, rel=0.05)


def test_cubic_stiffness_adds_the_cbpm_cubic_term():
    m = linear_model(damping_Ns_per_m=500.0).with_effects([Effect("cubic_stiffness", {"errorN": 2.2})])
    volts = np.array([-8.0, -3.0, 3.0, 8.0])
    dwell = 0.4
    sim = simulate_open_loop(m, staircase(volts, dwell), ideal=True)
    x = settled_ends(volts, dwell, sim.position_m)
    k = m.linear.stiffness_N_per_m
    cubic = thesis_law_force(x, 0.0, 2.2) - thesis_law_force(x, 0.0, 0.0)  # errorN part only
    np.testing.assert_allclose(k * x + cubic, volts * m.linear.gain_N_per_V, rtol=1e-6)


def test_asymmetric_stiffness_by_direction():
    kp, kn = 1.4e5, 1.1e5
    m = linear_model(damping_Ns_per_m=500.0).with_effects(
        [Effect("asymmetric_stiffness", {"stiffness_positive_N_per_m": kp, "stiffness_negative_N_per_m": kn})]
    )
    volts = np.array([2.0, -2.0])
    sim = simulate_open_loop(m, staircase(volts, 0.4), ideal=True)
    x = settled_ends(volts, 0.4, sim.position_m)
    g = m.linear.gain_N_per_V
    np.testing.assert_allclose(x, [2.0 * g / kp, -2.0 * g / kn], rtol=1e-7)


def test_linear_mismatch_behaves_as_the_true_linear_part():
    u = prbs_input(2.0)
    truth = dict(mass_kg=2.4746, damping_Ns_per_m=75.35, stiffness_N_per_m=138457.0)
    a = simulate_open_loop(linear_model().with_effects([Effect("linear_mismatch", truth)]), u, ideal=True)
    b = simulate_open_loop(linear_model(**truth), u, ideal=True)
    np.testing.assert_allclose(a.position_m, b.position_m, rtol=0, atol=1e-15)


# ---- instruments --------------------------------------------------------------------------------


def test_dac_and_encoder_quantisation_and_noise_seed():
    m = default_model()
    u = prbs_input(1.0, amp=0.123456)
    a = simulate_open_loop(m, u, seed=5)
    step = 20.0 / 2**16
    np.testing.assert_allclose(a.voltage_V / step, np.round(a.voltage_V / step), atol=1e-9)
    np.testing.assert_allclose(a.position_m / 5e-9, np.round(a.position_m / 5e-9), atol=1e-6)
    b = simulate_open_loop(m, u, seed=5)
    c = simulate_open_loop(m, u, seed=6)
    assert np.array_equal(a.position_m, b.position_m)
    assert not np.array_equal(a.true_position_m, c.true_position_m)
    # noise is in the plant (amplifier), not in the recorded command
    assert np.array_equal(a.voltage_V, c.voltage_V)


def test_encoder_overspeed_flag():
    m = linear_model()
    t = np.arange(2000) * TS
    u = 3.0 * np.sin(2 * np.pi * 42.4 * t)  # near resonance: fast motion
    sim = simulate_open_loop(m, u, ideal=True)
    assert np.array_equal(sim.overspeed, np.abs(sim.velocity_mps) > 0.135)
    assert sim.overspeed.any()
    slow = simulate_open_loop(m, 0.01 * np.sin(2 * np.pi * 1.0 * t), ideal=True)
    assert not slow.overspeed.any()


def test_resonance_mode_static_gain_is_modal_sum():
    # modal sum at DC: x = F/k + weight * F / (m w_r^2)
    w_r = 2 * math.pi * 150.0
    m = linear_model(damping_Ns_per_m=500.0).with_effects(
        [Effect("resonance", {"frequency_hz": 150.0, "damping_ratio": 0.5, "weight": 0.3})]
    )
    sim = simulate_open_loop(m, np.full(800, 1.0), ideal=True)
    F = m.linear.gain_N_per_V
    expected = F / m.linear.stiffness_N_per_m + 0.3 * F / (m.linear.mass_kg * w_r**2)
    assert sim.position_m[-1] == pytest.approx(expected, rel=1e-7)


# ---- Duffing hysteresis: simulator sweeps against the harmonic-balance curve ---------------------


def _sweep_jump(model, volts, direction, rate=0.1, f0=38.0, f1=54.0):
    from nanocal import signals

    ch = signals.chirp(f0, f1, rate, volts, FS, direction=direction)
    x = simulate_open_loop(model, ch.signal, ideal=True).position_m
    n = 50  # envelope over 50 ms windows (about two periods)
    k = x.size // n
    env = np.abs(x[: k * n]).reshape(k, n).max(axis=1)
    freq = ch.frequency_Hz[: k * n].reshape(k, n).mean(axis=1)
    d = np.diff(env)
    i = np.argmin(d) if direction == "up" else np.argmax(d)
    return 2 * np.pi * freq[i], abs(d[i]) / env.max()


def test_sine_sweeps_jump_at_the_harmonic_balance_fold_points():
    from nanocal import flexure
    from nanocal.model import ForceLaw

    base = default_model()
    av = base.force_law.averaged()  # eq. 3.21 uses the direction average
    m = base.replace(force_law=ForceLaw(av, av)).with_rig(amplifier_current_limit_A=100.0)
    coeffs = flexure.duffing_coefficients(m)
    volts = 0.25
    folds = flexure.duffing_fold_points(m.linear.gain_N_per_V * volts, *coeffs)
    assert len(folds) == 2
    w_low, w_high = sorted(folds)
    w_up, drop = _sweep_jump(m, volts, "up")
    w_down, rise = _sweep_jump(m, volts, "down")
    assert drop > 0.2 and rise > 0.05  # real jumps (per 50 ms window), not a smooth peak
    assert w_up == pytest.approx(w_high, rel=0.03)  # up-sweep falls off the upper branch
    assert w_down == pytest.approx(w_low, rel=0.03)  # down-sweep jumps up at the lower fold
    # and a drive with a single branch gives no jump: up and down sweeps peak at the same place
    assert len(flexure.duffing_fold_points(m.linear.gain_N_per_V * 0.05, *coeffs)) == 0


# --- the extra modes advanced apart from a nonlinear stage -----------------------------------

def _general_path(model, u, intersample="zoh", substeps=None):
    """The same simulation with every mode integrated by RK4 together with the stage."""
    from nanocal.sim.kernels import _open_loop_kernel
    from nanocal.sim.plant import _substeps, compile_plant, measured_point, split_delay

    plant = compile_plant(model)
    Ts = model.rig.sample_time_s
    nd, frac = split_delay(plant, Ts)
    uu = np.concatenate([np.zeros(nd), u[:-nd]]) if nd else np.ascontiguousarray(u, float)
    n = plant.n_state
    nsub = substeps or 4 * _substeps(plant, Ts)
    states, _ = _open_loop_kernel(uu, np.zeros(n), 0, Ts, frac, intersample == "foh", nsub, plant.p, plant.modes,
                                  False, np.zeros((2, n, n + 2)), np.zeros((2, 0, 3, 5)))
    return measured_point(plant, states)[0]


@pytest.mark.parametrize("extra, intersample", [
    ([Effect("cubic_stiffness", {"errorN": 3.1})], "zoh"),
    ([Effect("cubic_stiffness", {"errorN": 3.1})], "foh"),
    ([Effect("coulomb_friction", {"force_N": 0.4})], "zoh"),
    ([Effect("cubic_stiffness", {"errorN": 3.1}), Effect("actuator_lag", {"time_constant_s": 0.9e-3})], "zoh"),
    ([Effect("cubic_stiffness", {"errorN": 3.1}), Effect("actuator_lag", {"time_constant_s": 0.9e-3}),
      Effect("time_delay", {"delay_s": 1.37e-3})], "foh"),
    ([Effect("saturation", {"limit_A": 1.1}), Effect("time_delay", {"delay_s": 0.6e-3})], "zoh"),
])
def test_modes_advanced_apart_from_a_nonlinear_stage_match_joint_rk4(extra, intersample):
    """The split (exact modes, RK4 stage) agrees with integrating everything by RK4 on a fine grid."""
    from nanocal.sim.plant import compile_plant, integration_setup

    model = default_model().with_effects([Effect("resonance", {"frequency_hz": 151.0, "damping_ratio": 0.02, "weight": 0.05}),
                                          Effect("resonance", {"frequency_hz": 88.0, "damping_ratio": 0.03, "weight": 0.02})] + extra)
    rng = np.random.default_rng(4)
    u = ss.lfilter(*ss.butter(2, 0.3), rng.normal(0, 2.0, 4000)) + 1.5 * np.sin(2 * np.pi * 3 * np.arange(4000) * 1e-3)
    ig = integration_setup(compile_plant(model), 1e-3, 0.37, float(np.max(np.abs(u))), foh=intersample == "foh")
    assert ig.mode_mats.shape[1] == 2 and ig.stage_modes.shape[0] == 0  # the split is taken
    # both converged (the law's kink at x = 0 makes RK4 converge slowly, whichever the path)
    split = simulate_open_loop(model, u, ideal=True, intersample=intersample, substeps=160).position_m
    ref = _general_path(model, u, intersample, substeps=160)
    assert np.max(np.abs(split - ref)) < 1e-5 * np.max(np.abs(ref))


def test_closed_loop_with_a_mode_split_matches_joint_rk4(monkeypatch):
    import nanocal.sim.controller as ctl
    from nanocal.sim.plant import Integration

    model = default_model().with_effects([Effect("resonance", {"frequency_hz": 171.0, "damping_ratio": 0.02, "weight": 0.03})])
    refs = ctl.step_references(0.5e-3, rise_s=0.1, duration_s=0.5, fs_Hz=1000.0)
    real = ctl.integration_setup
    monkeypatch.setattr(ctl, "integration_setup", lambda plant, Ts, frac, umax, substeps=None, foh=False:
                        real(plant, Ts, frac, umax, 160, foh))
    a = ctl.simulate_closed_loop(model, refs, seed=3)

    def joint(plant, Ts, frac, umax, substeps=None, foh=False):
        ig = real(plant, Ts, frac, umax, 160, foh)
        assert ig.mode_mats.shape[1] == 1  # the split was taken in the first run
        n = plant.n_state
        return Integration(False, np.zeros((2, n, n + 2)), ig.substeps, plant.modes, np.zeros((2, 0, 3, 5))) \
            if not ig.exact else ig

    monkeypatch.setattr(ctl, "integration_setup", joint)
    b = ctl.simulate_closed_loop(model, refs, seed=3)
    assert np.max(np.abs(a.true_position_m - b.true_position_m)) < 1e-5 * 0.5e-3
