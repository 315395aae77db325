"""The pieces that make a drive's diagnosis cheap (issue 32), each against an independent number: the
linearised velocity kick against its closed form and a perturbed simulation, the batched projection
against numpy's least squares, the equation-error screen on a drive simulated by scipy, the fits that
leave out a parameter the model does not hold.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nanocal.model import Effect, default_model
from nanocal.sim.plant import (
    KICK_KNOWN_SLOTS, N_P, compile_plant, kick_linearisable, param_kick_change, param_kicks, propagate_many,
    velocity_kick,
)

TS = 1e-3


def _drive(effects=()):
    """The thesis stage without its spring (a drive), the rig's current limit out of the way."""
    return default_model().replace(spring="linear", effects=()).for_other_system().with_linear(
        stiffness_N_per_m=0.0).with_effects(list(effects))


def _kicks(model, u, v0, dv):
    """(the linearised kick, the one of a simulation from a start moved by dv, the nominal states)."""
    plant = compile_plant(model)
    s0 = np.zeros(plant.n_state)
    s0[1] = v0
    sp = s0.copy()
    sp[1] += dv
    (st, force), (st2, _) = propagate_many(plant, [(u, s0), (u, sp)], TS, with_force=True)
    return velocity_kick(plant, st, force, TS), (st2[:, 0] - st[:, 0]) / dv, st


def test_a_plant_with_a_slot_the_kick_does_not_know_is_simulated():
    """The slots of revision 4 (kf(x), Stribeck, hysteresis, a coupled body) are not in the kick's variational
    equation: a drive that sets one is not kick-linearisable (its columns are simulated), one that sets none is.
    (Stribeck's was tried: through a reversal inside its low-speed region, where the friction's negative slope
    changes within a sample, its linearisation per sample missed the simulation's sensitivity by most of it.)"""
    assert KICK_KNOWN_SLOTS < N_P
    base = _drive()
    assert kick_linearisable(compile_plant(base))
    for eff in (Effect("stribeck_friction", {"coulomb_force_N": 1.0, "static_force_N": 1.5,
                                             "stribeck_velocity_m_per_s": 0.01}),
                Effect("hysteresis", {"alpha_N_per_m": 1e3, "beta_per_m": 1e3, "gamma": 0.5, "delta": 0.5}),
                Effect("coupled_mass", {"mass_kg": 0.1, "stiffness_N_per_m": 1e4, "damping_Ns_per_m": 1.0})):
        assert not kick_linearisable(compile_plant(base.with_effects([eff]))), eff.name


def test_the_kick_of_a_linear_drive_is_the_closed_form():
    """m v' = F - c v: a unit change of the starting velocity moves x by tau (1 - exp(-t/tau)), tau = m/c,
    whatever the input."""
    model = _drive()
    plant = compile_plant(model)
    assert kick_linearisable(plant)
    u = 0.3 * np.sin(2 * np.pi * 3.0 * np.arange(2000) * TS)
    kick, _, _ = _kicks(model, u, 0.01, 1e-6)
    tau = model.linear.mass_kg / model.linear.damping_Ns_per_m
    t = np.arange(u.size) * TS
    np.testing.assert_allclose(kick, tau * (1 - np.exp(-t / tau)), rtol=1e-5, atol=1e-12)


def test_the_kick_with_a_velocity_force_matches_a_perturbed_simulation():
    """With cubic damping the kick decays faster where the stage moves fast: the variational equation
    against a simulation from a start moved by a small velocity."""
    model = _drive([Effect("force_term", {"term": "v^3", "coefficient": 2.0e4})])
    u = 2.0 * np.sin(2 * np.pi * 2.0 * np.arange(3000) * TS)
    kick, fd, _ = _kicks(model, u, 0.02, 1e-7)
    tau = model.linear.mass_kg / model.linear.damping_Ns_per_m
    linear = tau * (1 - np.exp(-np.arange(u.size) * TS / tau))
    assert np.max(np.abs(kick - linear)) > 0.05 * np.max(linear)  # the term matters here
    np.testing.assert_allclose(kick, fd, rtol=0, atol=2e-3 * np.max(np.abs(fd)))


def test_the_kick_through_coulomb_friction_slips_and_sticks_as_a_simulation_does():
    """Where the velocity crosses zero and the stage slips on, the change of the crossing time changes the
    kick by the ratio of the accelerations (a switched system's saltation); where it sticks, the change is
    absorbed: the position's response stays constant from there."""
    fc = 2.0
    model = _drive([Effect("coulomb_friction", {"force_N": fc})])
    n = 3000
    t = np.arange(n) * TS
    u = 1.5 * np.sin(2 * np.pi * 1.5 * t)  # kf kd u well above F_c: it slips through its reversals
    kick, fd, st = _kicks(model, u, 0.05, 1e-7)
    crossings = np.count_nonzero(st[:-1, 1] * st[1:, 1] < 0)
    assert crossings >= 3 and np.count_nonzero(st[:, 1] == 0.0) < 5
    np.testing.assert_allclose(kick, fd, rtol=0, atol=1e-2 * np.max(np.abs(fd)))
    # a weak input: the stage sticks at its reversals, and a velocity change at the start is forgotten there
    u_weak = 0.08 * np.sin(2 * np.pi * 1.5 * t) + 0.02
    kick, fd, st = _kicks(model, u_weak, 0.01, 1e-8)
    stuck = np.flatnonzero(st[:, 1] == 0.0)
    assert stuck.size > 100
    first = stuck[0]
    assert np.all(kick[first:] == kick[first])
    np.testing.assert_allclose(kick, fd, rtol=0, atol=2e-2 * np.max(np.abs(fd)))


def _encoder(states):
    """The encoder's point: the stage's position and the extra modes' displacements."""
    return states[:, 0] + states[:, 3::2].sum(axis=1)


def _sensitivities(model, changes, u, intersample="zoh"):
    """(param_kicks' dx/dtheta for each (name, changed model, step), central differences of simulations)."""
    plant = compile_plant(model)
    (st, force), = propagate_many(plant, [(u, np.zeros(plant.n_state))], TS, intersample=intersample,
                                  with_force=True)
    rows, fds = [], []
    for plus, minus, step in changes:
        dp = param_kick_change(plant, compile_plant(plus), step, TS)
        assert dp is not None
        rows.append(dp)
        xp, = propagate_many(compile_plant(plus), [(u, np.zeros(plant.n_state))], TS, intersample=intersample)
        xm, = propagate_many(compile_plant(minus), [(u, np.zeros(plant.n_state))], TS, intersample=intersample)
        fds.append((_encoder(xp) - _encoder(xm)) / (2 * step))
    return param_kicks(plant, st, force, TS, rows, intersample), np.column_stack(fds), st


def test_a_linear_drives_parameter_sensitivities_are_the_closed_forms():
    """m v' = F - c v from rest under a constant force: x = (F/c)(t - tau (1 - exp(-t/tau))), tau = m/c;
    its derivatives in m and c (by central differences of the closed form) against the variational equation
    along nanocal's trajectory, held and ramped inputs alike (a constant input ramps nowhere)."""
    model = _drive()
    m, c, g = model.linear.mass_kg, model.linear.damping_Ns_per_m, model.linear.gain_N_per_V
    n, U = 1500, 0.4
    t = np.arange(n) * TS

    def x(mm, cc):
        tau = mm / cc
        return g * U / cc * (t - tau * (1 - np.exp(-t / tau)))

    u = np.full(n, U)
    plant = compile_plant(model)
    for intersample in ("zoh", "foh"):
        (st, force), = propagate_many(plant, [(u, np.zeros(plant.n_state))], TS, intersample=intersample,
                                      with_force=True)
        np.testing.assert_allclose(st[:, 0], x(m, c), rtol=1e-9, atol=1e-15)
        dm, dc = 1e-6 * m, 1e-6 * c
        dp = [param_kick_change(plant, compile_plant(model.with_linear(mass_kg=m + dm)), dm, TS),
              param_kick_change(plant, compile_plant(model.with_linear(damping_Ns_per_m=c + dc)), dc, TS)]
        S = param_kicks(plant, st, force, TS, dp, intersample)
        want = np.column_stack([(x(m + dm, c) - x(m - dm, c)) / (2 * dm), (x(m, c + dc) - x(m, c - dc)) / (2 * dc)])
        for j in range(2):
            np.testing.assert_allclose(S[:, j], want[:, j], rtol=0, atol=1e-4 * np.max(np.abs(want[:, j])))


def test_the_sensitivities_through_friction_a_force_term_and_the_current_limit_match_simulations():
    """A drive with Coulomb friction, cubic damping and its amplifier at its current limit part of the time:
    dx/dm, dx/dc, dx/dF_c, dx/d(coefficient), dx/d(limit) from the variational equation (saltation where it
    slips through zero, the change absorbed where it sticks) against central differences of simulations."""
    effects = [Effect("coulomb_friction", {"force_N": 2.0}), Effect("force_term", {"term": "v^3", "coefficient": 2.0e3})]
    model = _drive(effects)
    n = 3000
    t = np.arange(n) * TS
    kd = compile_plant(model).amplifier_gain_A_per_V
    for amp, offset in ((1.5, 0.0), (0.08, 0.02)):  # slips through its reversals; sticks at them
        u = amp * np.sin(2 * np.pi * 1.5 * t) + offset
        lim = 0.8 * kd * amp  # the current limit cuts the peaks
        base = model.with_rig(amplifier_current_limit_A=lim)
        m, c = base.linear.mass_kg, base.linear.damping_Ns_per_m
        h = 1e-5

        def eff(fc, k3):
            return base.with_effects([Effect("coulomb_friction", {"force_N": fc}),
                                      Effect("force_term", {"term": "v^3", "coefficient": k3})])

        changes = [(base.with_linear(mass_kg=m * (1 + h)), base.with_linear(mass_kg=m * (1 - h)), m * h),
                   (base.with_linear(damping_Ns_per_m=c * (1 + h)), base.with_linear(damping_Ns_per_m=c * (1 - h)), c * h),
                   (eff(2.0 * (1 + h), 2.0e3), eff(2.0 * (1 - h), 2.0e3), 2.0 * h),
                   (eff(2.0, 2.0e3 * (1 + h)), eff(2.0, 2.0e3 * (1 - h)), 2.0e3 * h),
                   (base.with_rig(amplifier_current_limit_A=lim * (1 + h)),
                    base.with_rig(amplifier_current_limit_A=lim * (1 - h)), lim * h)]
        S, fd, st = _sensitivities(base, changes, u)
        if offset:
            assert np.count_nonzero(st[:, 1] == 0.0) > 100  # it sticks
        else:
            assert np.count_nonzero(st[:-1, 1] * st[1:, 1] < 0) >= 3
        for j in range(S.shape[1]):
            scale = np.max(np.abs(fd[:, j]))
            assert scale > 0
            np.testing.assert_allclose(S[:, j], fd[:, j], rtol=0, atol=2e-2 * scale, err_msg=f"column {j}")


def test_the_sensitivities_to_a_modes_frequency_damping_and_weight_match_simulations():
    """A drive with Coulomb friction and a resonance of the base frame: the derivatives of the encoder's
    position in the mode's frequency, damping and weight (the mode's exact response to the trajectory's force)
    and in the mass (which the mode feels too) against central differences of simulations, held and ramped."""
    fc, f_hz, zeta, wt = 1.0, 40.0, 0.05, 0.3

    def drive(m_scale=1.0, f=f_hz, z=zeta, w=wt):
        d = _drive([Effect("coulomb_friction", {"force_N": fc}),
                    Effect("resonance", {"frequency_hz": f, "damping_ratio": z, "weight": w})])
        return d.with_linear(mass_kg=d.linear.mass_kg * m_scale)

    model = drive()
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(-1.0, 1.0, 40), 50)
    h = 1e-5
    m = model.linear.mass_kg
    changes = [(drive(f=f_hz * (1 + h)), drive(f=f_hz * (1 - h)), f_hz * h),
               (drive(z=zeta * (1 + h)), drive(z=zeta * (1 - h)), zeta * h),
               (drive(w=wt * (1 + h)), drive(w=wt * (1 - h)), wt * h),
               (drive(m_scale=1 + h), drive(m_scale=1 - h), m * h)]
    for intersample in ("zoh", "foh"):
        S, fd, st = _sensitivities(model, changes, u, intersample)
        q = st[:, 3]
        assert np.max(np.abs(q)) > 1e-5  # the mode moves the encoder by tens of micrometres
        for j in range(S.shape[1]):
            scale = np.max(np.abs(fd[:, j]))
            assert scale > 0
            np.testing.assert_allclose(S[:, j], fd[:, j], rtol=0, atol=2e-2 * scale, err_msg=f"{intersample} {j}")


def test_the_sensitivities_in_pieces_are_the_ones_of_one_pass(monkeypatch):
    """A long trajectory goes through the kernel in pieces (so that a signal is answered between them): the
    result is the one pass's, sample for sample."""
    import nanocal.sim.plant as plant_mod

    model = _drive([Effect("coulomb_friction", {"force_N": 2.0}), Effect("force_term", {"term": "v|v|", "coefficient": 50.0})])
    t = np.arange(4000) * TS
    u = 0.1 * np.sin(2 * np.pi * 1.5 * t) + 0.03
    m = model.linear.mass_kg
    changes = [(model.with_linear(mass_kg=m * 1.00001), model.with_linear(mass_kg=m * 0.99999), m * 1e-5)]
    whole, _, st = _sensitivities(model, changes, u)
    assert np.count_nonzero(st[:, 1] == 0.0) > 100  # sticks and slips across the pieces' ends
    monkeypatch.setattr(plant_mod, "CHUNK_STEPS", 333)
    pieces, _, _ = _sensitivities(model, changes, u)
    np.testing.assert_array_equal(pieces, whole)


def test_a_change_the_variational_equation_does_not_follow_is_left_to_simulation():
    """A spring, a coil lag added, a delay that changes, the current limit of a stage with a mode (which the
    mode would feel): param_kick_change gives None (the column is simulated)."""
    fc = Effect("coulomb_friction", {"force_N": 1.0})
    model = _drive([fc])
    plant = compile_plant(model)
    assert param_kick_change(plant, compile_plant(model.with_linear(stiffness_N_per_m=10.0)), 10.0, TS) is None
    lagged = model.with_effects([fc, Effect("actuator_lag", {"time_constant_s": 1e-3})])
    assert param_kick_change(plant, compile_plant(lagged), 1e-3, TS) is None
    delayed = model.with_effects([fc, Effect("time_delay", {"delay_s": 2e-3})])
    assert param_kick_change(compile_plant(delayed), compile_plant(
        model.with_effects([fc, Effect("time_delay", {"delay_s": 2.5e-3})])), 5e-4, TS) is None
    moded = model.with_effects([fc, Effect("resonance", {"frequency_hz": 40.0, "damping_ratio": 0.05, "weight": 0.3})])
    limited = moded.with_rig(amplifier_current_limit_A=1.0)
    assert param_kick_change(compile_plant(limited), compile_plant(
        moded.with_rig(amplifier_current_limit_A=1.001)), 1e-3, TS) is None


def test_the_fits_jacobian_from_the_variational_equation_is_the_simulated_one():
    """The diagnosis's own Jacobian of a drive on tiles (Coulomb friction, a constant force, a mode): with the
    columns from the variational equation and all simulated, with the tiles' projections held as the fit
    holds them, in every parameter and through a subset of them (_Reduced)."""
    import nanocal.analysis.diagnose.fit as F
    from nanocal.analysis.diagnose.data import Segment, held_out_mask

    def build(z):
        m = _drive([Effect("coulomb_friction", {"force_N": z[2]}), Effect("force_term", {"term": "1", "coefficient": z[3]}),
                    Effect("resonance", {"frequency_hz": z[4], "damping_ratio": 0.05, "weight": 0.2})])
        return m.with_linear(mass_kg=z[0], damping_Ns_per_m=z[1])

    truth = np.array([2.5, 75.0, 1.5, 0.3, 45.0])
    rng = np.random.default_rng(11)
    n = 8000
    u = np.repeat(rng.uniform(-1.0, 1.0, n // 100), 100)
    plant = compile_plant(build(truth))
    (st,) = propagate_many(plant, [(u, np.zeros(plant.n_state))], TS)
    seg = Segment("drive", u, st[:, 0] + st[:, 3] + 1e-8 * rng.standard_normal(n), 1.0 / TS, held_out_mask(n))
    z = truth * np.array([1.1, 0.9, 1.2, 0.8, 1.05])
    data = F.judge_data([seg], "zoh", build(z))
    assert isinstance(data, F._TiledData)
    for free in (None, np.array([0, 2, 4])):
        jacobians = []
        for given in (True, False):
            obj = F._objective(build, data, float(np.std(data.target)))
            fun = obj if free is None else F._Reduced(obj, z, free)
            zz = z if free is None else z[free]
            prob = F._Problem(fun, 1e-6, frozen=True)
            prob.moving_checked = True
            old = F.PARAM_COLUMNS
            F.PARAM_COLUMNS = given
            try:
                prob.fun(zz)
                jacobians.append(prob.jac(zz))
            finally:
                F.PARAM_COLUMNS = old
        J, Jfd = jacobians
        assert J.shape == Jfd.shape and not np.array_equal(J, Jfd)  # the columns were not simulated
        for j in range(J.shape[1]):
            scale = np.linalg.norm(Jfd[:, j])
            assert scale > 0
            assert np.linalg.norm(J[:, j] - Jfd[:, j]) < 1e-2 * scale, (free, j)


def test_a_plant_whose_forces_depend_on_the_position_is_not_linearised():
    model = _drive([Effect("force_term", {"term": "x^2", "coefficient": 1.0e3})])
    assert not kick_linearisable(compile_plant(model))
    assert not kick_linearisable(compile_plant(default_model()))


def test_the_batched_projection_is_numpys_least_squares_residual():
    """Each window's residual minus its least-squares fit by its columns (numpy's lstsq), windows of
    different lengths, a zero column and two nearly parallel ones (whose weak direction is not fitted)."""
    from nanocal.analysis.diagnose.fit import PROJECTION_RCOND, _project_out

    rng = np.random.default_rng(3)
    rs, phis = [], []
    for w in (400, 397, 401):
        rs.append(rng.standard_normal(w))
        phis.append(rng.standard_normal((w, 3)))
    phis[1][:, 2] = 0.0
    out, bases = _project_out(rs + [rng.standard_normal(50)], phis + [None])  # the last one diverged
    for r, ph, got in zip(rs, phis, out):
        cols = ph[:, np.linalg.norm(ph, axis=0) > 0]
        expected = r - cols @ np.linalg.lstsq(cols, r, rcond=None)[0]
        np.testing.assert_allclose(got, expected, atol=1e-10)
    assert np.all(np.isnan(out[3])) and bases[3] is None
    # nearly the same shape: the weak direction (relative size 1e-5 < PROJECTION_RCOND) is left in the residual
    w = 500
    a = rng.standard_normal(w)
    b = a + 1e-5 * rng.standard_normal(w)
    r = rng.standard_normal(w)
    (got,), _ = _project_out([r], [np.column_stack([a, b])])
    expected = r - a * (a @ r) / (a @ a)
    assert 1e-5 < PROJECTION_RCOND
    np.testing.assert_allclose(got, expected, atol=1e-4 * np.linalg.norm(r))


def test_a_modes_free_response_from_its_eigenvalues_is_the_matrix_power():
    from scipy.linalg import expm

    from nanocal.analysis.diagnose.fit import _first_row_powers

    for om, z in ((2 * np.pi * 172.0, 0.02), (2 * np.pi * 40.0, 1.0), (2 * np.pi * 5.0, 3.0)):
        F = expm(np.array([[0.0, 1.0], [-om * om, -2 * z * om]]) * TS)
        expected = np.array([np.linalg.matrix_power(F, k)[0] for k in range(300)])
        np.testing.assert_allclose(_first_row_powers(F, 300), expected, atol=1e-10 * np.max(np.abs(expected)))


def test_a_parameter_the_model_does_not_hold_is_left_out_of_the_fit():
    """A linear least-squares problem whose third parameter changes nothing (as a drive's k-scale): the fit
    keeps it where it started, gives it a zero Jacobian column, and finds the others' exact solution."""
    from nanocal.analysis.diagnose.fit import _moving_parameters, _least_squares

    rng = np.random.default_rng(1)
    A = rng.standard_normal((200, 2))
    y = A @ np.array([0.7, -1.3]) + 0.01 * rng.standard_normal(200)

    class Linear:
        data = None

        def __call__(self, z):
            return self.evaluate(z)

        def evaluate(self, z, store=True):
            return y - A @ np.asarray(z)[:2]

        def same_model(self, z, zi):
            return np.array_equal(np.asarray(z)[:2], np.asarray(zi)[:2])

        def frozen(self, z):
            return self

    z0 = np.array([0.0, 0.0, 0.4])
    assert list(_moving_parameters(Linear(), z0, 1e-6)) == [0, 1]
    assert list(_moving_parameters(Linear(), z0[:2], 1e-6)) == [0, 1]
    sol = _least_squares(Linear(), [z0], 1.0, 50, 1e-6, 1e-12)
    np.testing.assert_allclose(sol.z[:2], np.linalg.lstsq(A, y, rcond=None)[0], rtol=1e-6)
    assert sol.z[2] == 0.4
    assert np.all(sol.jac[:, 2] == 0.0) and sol.jac.shape == (200, 3)


def test_the_equation_error_screen_ranks_a_constant_force_first_on_a_drive_scipy_simulated():
    """A drive with a constant force F0 (m x'' + c x' + F0 = kf kd u), integrated by scipy's solve_ivp
    (not nanocal's simulator) and sampled at 1 kHz: screened by equation error, the force-term library's
    constant term wins, with about F0 as its coefficient added to the model as it stands."""
    from nanocal.analysis.diagnose.candidates import equation_error_scores, term_candidates
    from nanocal.analysis.diagnose.data import Segment

    model = _drive()
    m, c, g = model.linear.mass_kg, model.linear.damping_Ns_per_m, model.linear.gain_N_per_V
    F0 = 0.4
    rng = np.random.default_rng(7)
    n = 8000
    levels = np.repeat(rng.uniform(-1.0, 1.0, n // 200), 200)

    def rhs(t, s):
        k = min(int(t / TS), n - 1)
        return [s[1], (g * levels[k] - c * s[1] - F0) / m]

    sol = solve_ivp(rhs, (0, n * TS), [0.0, 0.0], t_eval=np.arange(n) * TS, max_step=TS / 4, rtol=1e-10, atol=1e-13)
    y = sol.y[0] + 5e-9 * rng.standard_normal(n)
    seg = Segment("scipy drive", levels, y, 1.0 / TS, np.zeros(n, dtype=bool))
    cands = term_candidates(True, None)
    n_moving, scores = equation_error_scores(model, cands, [seg])
    assert 0.5 * n < n_moving <= n
    best = min(range(len(cands)), key=lambda j: scores[j][0])
    assert cands[best].variant == "1"
    assert scores[best][1] == pytest.approx(F0, rel=0.05)
    assert scores[best][0] < -1000  # far beyond the criterion's 10


def test_the_held_out_tiles_alone_give_the_tiles_held_out_residual():
    """A drive's held-out residual from its held-out tiles alone equals the one of all the tiles."""
    from nanocal.analysis.diagnose.data import Segment, held_out_mask
    from nanocal.analysis.diagnose.fit import _evaluate, judge_data

    model = _drive([Effect("coulomb_friction", {"force_N": 1.0})])
    rng = np.random.default_rng(5)
    n = 6000
    u = np.repeat(rng.uniform(-1.0, 1.0, n // 100), 100)
    plant = compile_plant(model)
    (st,) = propagate_many(plant, [(u, np.zeros(plant.n_state))], TS)
    seg = Segment("drive", u, st[:, 0] + 1e-8 * rng.standard_normal(n), 1.0 / TS, held_out_mask(n))
    wrong = model.with_linear(damping_Ns_per_m=1.3 * model.linear.damping_Ns_per_m)
    full = judge_data([seg], "zoh", wrong)
    e_t, e_h, _ = _evaluate(wrong, full)
    np.testing.assert_allclose(full.held_residual(wrong), e_h, atol=1e-15)
    np.testing.assert_allclose(full.residual(wrong), e_t, atol=1e-15)
    assert np.linalg.norm(e_h) > 0
