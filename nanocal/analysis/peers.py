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

__all__ = ["IREF", "python_control_closed_loop"]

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


# indices of the peer's state (see python_control_closed_loop)
IX, IV, IXH, IS, IEP, IINT, IYP, ISTART = range(8)
IREF = 8  # 3 d references: (X, V, A) of samples k .. k+d-1


class _Loop:
    """The closed loop of Fig. 4.5 written out for one model: its constants, the controller's
    step, the plant's step and the discrete-time update and output of the `nlsys`."""

    def __init__(self, model, law) -> None:
        ctrl = model.controller
        lin = model.linear
        self.T = 1.0 / model.rig.sample_rate_Hz
        self.m, self.c, self.k_lin = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m
        self.gain = lin.force_constant_N_per_A * lin.amplifier_gain_A_per_V  # kf * kd
        self.d = int(ctrl.computation_delay_samples)
        self.true_law = _law_numbers(model, model.force_law)
        self.ctrl_law = _law_numbers(model, model.force_law if law is None else law)
        self.spring_is_law = model.spring == "law"
        U = ctrl.pid_unit_V_per_m
        self.KP, self.KI, self.KD = ctrl.kp * U, ctrl.ki * U, ctrl.kd * U
        self.g_newton = ctrl.newton_gain
        self.ff_mode = ctrl.feedforward
        self.stiff_mode = ctrl.newton_stiffness
        self.use_observer = ctrl.velocity.startswith("observer")
        self.L1, self.L2 = _OBSERVER_GAINS[ctrl.velocity.split("-", 1)[1]] if self.use_observer else (0.0, 0.0)
        self.IBUF = IREF + 3 * self.d  # d commands: u_{k-d} .. u_{k-1}
        self.nstates = self.IBUF + self.d

    def spring(self, x):
        if self.spring_is_law:
            return _law_force(x, self.true_law, x)
        return self.k_lin * x

    def _velocity(self, s, y, Ak):
        """(velocity estimate, observer state (xh, S, e_prev)) at sample k."""
        T = self.T
        xh, S, e_prev = s[IXH], s[IS], s[IEP]
        if self.use_observer:
            e = y - xh
            w = S + self.L2 * e_prev
            S_next = S + self.L1 * e_prev + 0.5 * T * T * Ak
            w_next = S_next + self.L2 * e
            xh, S, e_prev = xh + w_next + w, S_next, e
            vh = 2.0 * w_next / T
        else:
            vh = (y - s[IYP]) / T if s[ISTART] else 0.0
        return vh, (xh, S, e_prev)

    def controller(self, s, r):
        """Command u_k and the controller's next state from the state s and the input r."""
        m, c, k_lin, T = self.m, self.c, self.k_lin, self.T
        y = s[IX]  # ideal encoder: y_k = x(t_k)
        Xr, Vr, Ar = r[0], r[1], r[2]  # look-ahead references (sample k + d)
        if self.d > 0:
            Xk, Vk, Ak = s[IREF], s[IREF + 1], s[IREF + 2]
        else:
            Xk, Vk, Ak = Xr, Vr, Ar
        vh, (xh, S, e_prev) = self._velocity(s, y, Ak)
        ex = Xk - y
        ev = Vk - vh
        # feedforward force
        if self.ff_mode == "none":
            ff = 0.0
        elif self.ff_mode == "linear":
            ff = m * Ar + c * Vr + k_lin * Xr
        else:
            ff = m * Ar + c * Vr + _law_force(Xr, self.ctrl_law, Xr)
        # Newton block
        kn = k_lin if self.stiff_mode == "constant" else _law_stiffness(y, self.ctrl_law, Xk)
        newton = self.g_newton * (kn * ex + c * ev)
        # PID with conditional integration
        u_lin = (ff + newton) / self.gain + self.KP * ex + self.KD * ev
        integ = s[IINT]
        integ_try = integ + ex * T
        u_try = u_lin + self.KI * integ_try
        if abs(u_try) < _U_MAX_V or np.sign(u_try) != np.sign(ex):
            integ = integ_try
        u = min(max(u_lin + self.KI * integ, -_U_MAX_V), _U_MAX_V)
        return u, (xh, S, e_prev, integ, y)

    def plant_step(self, x, v, u_applied):
        from scipy.integrate import solve_ivp

        force = self.gain * u_applied
        m, c = self.m, self.c

        def rhs(_t, z):
            return (z[1], (force - c * z[1] - self.spring(z[0])) / m)

        sol = solve_ivp(rhs, (0.0, self.T), (x, v), method="DOP853", rtol=1e-11, atol=1e-16)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        return sol.y[0, -1], sol.y[1, -1]

    def update(self, t, s, r, params):
        d, IBUF, nstates = self.d, self.IBUF, self.nstates
        u, (xh, S, e_prev, integ, y) = self.controller(s, r)
        u_applied = s[IBUF] if d > 0 else u  # command of sample k - d (0 before t_d)
        nxt = np.empty(nstates)
        nxt[IX], nxt[IV] = self.plant_step(s[IX], s[IV], u_applied)
        nxt[IXH], nxt[IS], nxt[IEP], nxt[IINT], nxt[IYP], nxt[ISTART] = xh, S, e_prev, integ, y, 1.0
        if d > 0:
            nxt[IREF:IBUF - 3] = s[IREF + 3:IBUF]
            nxt[IBUF - 3:IBUF] = r
            nxt[IBUF:nstates - 1] = s[IBUF + 1:]
            nxt[nstates - 1] = u
        return nxt

    def output(self, t, s, r, params):
        return np.array([s[IX], self.controller(s, r)[0]])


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

    if model.effects:
        raise ValueError("python_control_closed_loop models the effect-free plant only")
    loop = _Loop(model, law)
    d, T = loop.d, loop.T
    sys = control.nlsys(
        loop.update, loop.output, dt=T, name="nanocal_closed_loop",
        inputs=["X", "V", "A"], outputs=["y", "u"], states=loop.nstates,
    )

    X = np.asarray(refs.position_m, dtype=float)
    Vref = np.asarray(refs.velocity_mps, dtype=float)
    Aref = np.asarray(refs.acceleration_mps2, dtype=float)
    N = X.size
    R = np.vstack([X, Vref, Aref])
    lead = np.minimum(np.arange(N) + d, N - 1)
    x0 = np.zeros(loop.nstates)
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
