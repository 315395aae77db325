"""Independent peers of nanocal's compiled kernels, written from the specification only.

`python_control_closed_loop` is the closed loop of Fig. 4.5 (controller) with the stage
(plant) as a discrete-time python-control `nlsys`. It shares no code with
`nanocal.sim.controller._closed_loop_kernel`: the controller equations are written out here and the
plant is integrated per sample with scipy's adaptive DOP853 instead of nanocal's fixed-step RK4.
It serves as a correctness check of that kernel (tests/test_control_peer.py) and as the peer of
a performance benchmark. It is slow (one `solve_ivp` per sample): keep records short.

Scope: ideal instruments (no amplifier noise, no DAC or encoder quantisation), no effects.
"""

from __future__ import annotations

import numpy as np

# Table 4.3, (L1, L2) of the discrete observer, copied from the thesis (not from nanocal.control)
_OBSERVER_GAINS = {"low": (0.01125, 0.10), "medium": (0.024726, 0.1715728), "high": (0.035, 0.3)}
_U_MAX_V = 10.0  # DAC range: the command is clipped to +-10 V, anti-windup threshold


def _law_numbers(model, law):
    """(k0, EI, L^5/d, L^3/700, positive side, negative side) of eq. 5.3 for `law`."""
    fx = model.flexure
    k0 = fx.k_cbpm_N_per_m + fx.k_xyz_N_per_m
    return (k0, fx.EI_Nm2, fx.cubic_denominator_m5, fx.cubic_x2_coefficient_m3,
            (law.positive.errorL_N_per_m, law.positive.errorN),
            (law.negative.errorL_N_per_m, law.negative.errorN))


def _law_force(x, numbers, side_of):
    """Eq. 5.3: (k0 + errorL) x + errorN EI x^3 / (L^5/d + L^3 x^2/700), side by sign of `side_of`."""
    k0, EI, den, x2, pos, neg = numbers
    eL, eN = pos if side_of >= 0 else neg
    return (k0 + eL) * x + eN * EI * x**3 / (den + x2 * x * x)


def _law_stiffness(x, numbers, side_of):
    """dF/dx of eq. 5.3 at x (eq. 3.19 with errorL, errorN), side by sign of `side_of`."""
    k0, EI, den, x2, pos, neg = numbers
    eL, eN = pos if side_of >= 0 else neg
    D = den + x2 * x * x
    return k0 + eL + EI * (3.0 * eN * x * x / D - 2.0 * eN * x2 * x**4 / (D * D))


def python_control_closed_loop(model, refs, *, law=None) -> dict:
    """Simulate the closed loop of Fig. 4.5 with python-control; ideal instruments.

    model: a nanocal StageModel without effects; it is both the plant (its own physics,
    model.spring "law" or "linear", the true law is always model.force_law) and what the
    controller believes (m, c, k, kf kd, law, model.controller's gains and modes).
    refs: nanocal.sim.controller.References (position, velocity, acceleration per sample).
    law: override of the force law the controller's feedforward and Newton block use.

    Returns {"time_s", "position_m" (y_k = x(t_k)), "voltage_V" (command u_k)}.

    The system is a discrete-time `control.nlsys` (dt = 1/fs) whose three inputs are the
    references X, V, A. Because the controller looks ahead by the computation delay d (one
    sample by default), the inputs are fed d samples early (refs[k + d], clamped at the last
    sample) and the state keeps the d references in between, so that at step k the state
    holds X_k..X_{k+d-1} and the input is the look-ahead X_{k+d}.
    State: [x, v, xh, S, e_prev, integ, y_prev, started, ref buffer (3 d), command buffer (d)].
    Outputs: [y_k, u_k].
    """
    import control
    from scipy.integrate import solve_ivp

    if model.effects:
        raise ValueError("python_control_closed_loop models the effect-free plant only")
    ctrl = model.controller
    lin = model.linear
    T = 1.0 / model.rig.sample_rate_Hz
    m, c, k_lin = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m
    gain = lin.force_constant_N_per_A * lin.amplifier_gain_A_per_V  # kf * kd
    d = int(ctrl.computation_delay_samples)

    true_law = _law_numbers(model, model.force_law)
    ctrl_law = _law_numbers(model, model.force_law if law is None else law)
    spring_is_law = model.spring == "law"

    U = ctrl.pid_unit_V_per_m
    KP, KI, KD = ctrl.kp * U, ctrl.ki * U, ctrl.kd * U
    g_newton = ctrl.newton_gain
    ff_mode = ctrl.feedforward
    stiff_mode = ctrl.newton_stiffness
    use_observer = ctrl.velocity.startswith("observer")
    L1, L2 = _OBSERVER_GAINS[ctrl.velocity.split("-", 1)[1]] if use_observer else (0.0, 0.0)

    # state indices
    IX, IV, IXH, IS, IEP, IINT, IYP, ISTART = range(8)
    IREF = 8  # 3 d references: (X, V, A) of samples k .. k+d-1
    IBUF = IREF + 3 * d  # d commands: u_{k-d} .. u_{k-1}
    nstates = IBUF + d

    def spring(x):
        if spring_is_law:
            return _law_force(x, true_law, x)
        return k_lin * x

    def controller(s, r):
        """Command u_k and the controller's next state from the state s and the input r."""
        y = s[IX]  # ideal encoder: y_k = x(t_k)
        Xr, Vr, Ar = r[0], r[1], r[2]  # look-ahead references (sample k + d)
        if d > 0:
            Xk, Vk, Ak = s[IREF], s[IREF + 1], s[IREF + 2]
        else:
            Xk, Vk, Ak = Xr, Vr, Ar
        # velocity estimate
        xh, S, e_prev = s[IXH], s[IS], s[IEP]
        if use_observer:
            e = y - xh
            w = S + L2 * e_prev
            S_next = S + L1 * e_prev + 0.5 * T * T * Ak
            w_next = S_next + L2 * e
            xh, S, e_prev = xh + w_next + w, S_next, e
            vh = 2.0 * w_next / T
        else:
            vh = (y - s[IYP]) / T if s[ISTART] else 0.0
        ex = Xk - y
        ev = Vk - vh
        # feedforward force
        if ff_mode == "none":
            ff = 0.0
        elif ff_mode == "linear":
            ff = m * Ar + c * Vr + k_lin * Xr
        else:
            ff = m * Ar + c * Vr + _law_force(Xr, ctrl_law, Xr)
        # Newton block
        kn = k_lin if stiff_mode == "constant" else _law_stiffness(y, ctrl_law, Xk)
        newton = g_newton * (kn * ex + c * ev)
        # PID with conditional integration
        u_lin = (ff + newton) / gain + KP * ex + KD * ev
        integ = s[IINT]
        integ_try = integ + ex * T
        u_try = u_lin + KI * integ_try
        if abs(u_try) < _U_MAX_V or np.sign(u_try) != np.sign(ex):
            integ = integ_try
        u = min(max(u_lin + KI * integ, -_U_MAX_V), _U_MAX_V)
        return u, (xh, S, e_prev, integ, y)

    def plant_step(x, v, u_applied):
        force = gain * u_applied

        def rhs(_t, z):
            return (z[1], (force - c * z[1] - spring(z[0])) / m)

        sol = solve_ivp(rhs, (0.0, T), (x, v), method="DOP853", rtol=1e-11, atol=1e-16)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        return sol.y[0, -1], sol.y[1, -1]

    def update(t, s, r, params):
        u, (xh, S, e_prev, integ, y) = controller(s, r)
        u_applied = s[IBUF] if d > 0 else u  # command of sample k - d (0 before t_d)
        nxt = np.empty(nstates)
        nxt[IX], nxt[IV] = plant_step(s[IX], s[IV], u_applied)
        nxt[IXH], nxt[IS], nxt[IEP], nxt[IINT], nxt[IYP], nxt[ISTART] = xh, S, e_prev, integ, y, 1.0
        if d > 0:
            nxt[IREF:IBUF - 3] = s[IREF + 3:IBUF]
            nxt[IBUF - 3:IBUF] = r
            nxt[IBUF:nstates - 1] = s[IBUF + 1:]
            nxt[nstates - 1] = u
        return nxt

    def output(t, s, r, params):
        return np.array([s[IX], controller(s, r)[0]])

    sys = control.nlsys(
        update, output, dt=T, name="nanocal_closed_loop",
        inputs=["X", "V", "A"], outputs=["y", "u"], states=nstates,
    )

    X = np.asarray(refs.position_m, dtype=float)
    Vref = np.asarray(refs.velocity_mps, dtype=float)
    Aref = np.asarray(refs.acceleration_mps2, dtype=float)
    N = X.size
    R = np.vstack([X, Vref, Aref])
    lead = np.minimum(np.arange(N) + d, N - 1)
    x0 = np.zeros(nstates)
    for j in range(d):
        x0[IREF + 3 * j:IREF + 3 * j + 3] = R[:, min(j, N - 1)]
    timepts = np.arange(N) * T
    resp = control.input_output_response(sys, timepts, R[:, lead], x0)
    y = np.asarray(resp.outputs)
    return {
        "time_s": np.asarray(refs.time_s, dtype=float).copy(),
        "position_m": y[0].copy(),
        "voltage_V": y[1].copy(),
    }
