"""All compiled (numba) code of nanocal in one module.

numba's on-disk cache is invalidated only when the file of a cached function changes; kernels
that inline helpers from another file would run stale code after that file changed. Keeping every
kernel here makes any edit recompile all of them.

Layout of the parameter vectors: `p` (the plant, built by nanocal.sim.plant.compile_plant) and `c`
(the controller, built by nanocal.sim.controller.controller_vector).
"""

import math

import numpy as np
from numba import njit

__all__ = ["N_P", "C_OBSF", "N_C", "P_NFT", "P_FT", "FT_WIDTH", "MAX_FT", "expm_small"]

# --- parameter vector layout (numba-friendly) ----------------------------------------------
P_M, P_C, P_KD, P_KF = 0, 1, 2, 3
P_KPOS, P_KNEG, P_NPOS, P_NNEG = 4, 5, 6, 7
P_EI, P_LDEN, P_LX2 = 8, 9, 10
P_FRIC, P_K3, P_TAU, P_ILIM = 11, 12, 13, 14  # P_K3: Duffing coefficient [N/m^3] (k3 x^3)
P_XCS, P_XCY, P_XCK, P_XCT2 = 15, 16, 17, 18  # cross-coupling (eq. 7.5): scale, y [m], E I_xyz / l^3, T_xyz^2
P_NFT = 19  # force terms (nanocal.effects.force_term): their count, then per term its exponents of x, |x|, v, |v| and coefficient
P_FT = 20
FT_WIDTH = 5
MAX_FT = 8
N_P_STATIC = P_FT + FT_WIDTH * MAX_FT  # the slots of revision 3 (the variational kernel knows these)
# revision 4: the force constant's variation with position (kf (1 + a1 x + a2 x^2)), Stribeck friction's static
# excess Fs - Fc [N] and its velocity [m/s], a Bouc-Wen hysteresis (alpha [N/m], beta [1/m], gamma, delta) and a
# coupled second body (m_e [kg], k_e [N/m], c_e [N s/m]); P_IZ and P_IXE: the state index of z and of x_e
# (0: no such state), set by compile_plant after the modes
P_KFA1, P_KFA2 = N_P_STATIC, N_P_STATIC + 1
P_FSX, P_VS = N_P_STATIC + 2, N_P_STATIC + 3
P_BWA, P_BWB, P_BWG, P_BWD, P_IZ = N_P_STATIC + 4, N_P_STATIC + 5, N_P_STATIC + 6, N_P_STATIC + 7, N_P_STATIC + 8
P_CMM, P_CMK, P_CMC, P_IXE = N_P_STATIC + 9, N_P_STATIC + 10, N_P_STATIC + 11, N_P_STATIC + 12
N_P = N_P_STATIC + 13




# controller parameter vector layout
C_M, C_C, C_K, C_GAIN = 0, 1, 2, 3  # model m, c, k and kf*kd
C_FFMODE, C_NEWTON, C_NSTIFF = 4, 5, 6  # feedforward 0/1/2, newton gain, 0 const / 1 position
C_KP, C_KI, C_KD = 7, 8, 9  # PID gains already in V/m, V/(m s), V s/m
C_VEL, C_L1, C_L2 = 10, 11, 12  # 0 derivative, 1 observer
C_VMAX, C_DACSTEP, C_ENC = 13, 14, 15
C_K0, C_ELP, C_ENP, C_ELN, C_ENN = 16, 17, 18, 19, 20  # law: k_cbpm + k_xyz, errorL/N per side
C_EI, C_LDEN, C_LX2 = 21, 22, 23
C_DELAY, C_LOOKAHEAD = 24, 25
C_OBSF = 26  # the observer's input: 0 commanded (reference acceleration), 1 applied (DAC code x kf kd / m)
N_C = 27



# --- continuous-time derivative ------------------------------------------------------------


@njit(cache=True, inline="always")
def _cubic(x, coeff, lden, lx2):
    """The cubic term of eq. 5.3, coeff x^3 / (L^5/d + L^3 x^2 / 700), coeff = errorN E I (or scaled)."""
    return coeff * x * x * x / (lden + lx2 * x * x)


@njit(cache=True, inline="always")
def _spring(x, p):
    if x >= 0.0:
        k, n = p[P_KPOS], p[P_NPOS]
    else:
        k, n = p[P_KNEG], p[P_NNEG]
    f = k * x
    if n != 0.0:
        f += _cubic(x, n * p[P_EI], p[P_LDEN], p[P_LX2])  # eq. 5.3
    if p[P_K3] != 0.0:
        f += p[P_K3] * x * x * x  # a Duffing spring (systems other than the CBPM flexure)
    if p[P_XCS] != 0.0:
        y2, t2 = p[P_XCY] * p[P_XCY], p[P_XCT2]
        # eq. 7.5: the x-force a fixed y displacement adds
        f += p[P_XCS] * p[P_XCK] * 1058400.0 * x * y2 * t2 / ((3 * x * x + 3 * y2 + 175 * t2) * (3 * x * x + 175 * t2))
    return f


@njit(cache=True, inline="always")
def _ipow(x, n):
    r = 1.0
    for _ in range(int(n)):
        r *= x
    return r


@njit(cache=True, inline="always")
def _terms(x, v, p):
    """The force terms' sum [N]: coefficient * x^a |x|^b v^c |v|^d over the model's terms."""
    f = 0.0
    for j in range(int(p[P_NFT])):
        o = P_FT + FT_WIDTH * j
        f += p[o + 4] * _ipow(x, p[o]) * _ipow(abs(x), p[o + 1]) * _ipow(v, p[o + 2]) * _ipow(abs(v), p[o + 3])
    return f


@njit(cache=True, inline="always")
def _clip_current(i, p):
    """The coil current within the amplifier's limit [A]."""
    lim = p[P_ILIM]
    if i > lim:
        return lim
    if i < -lim:
        return -lim
    return i


@njit(cache=True, inline="always")
def _kf_at(x, p):
    """The force constant at position x [N/A]: kf (1 + a1 x + a2 x^2) (force_constant_variation)."""
    return p[P_KF] * (1.0 + x * (p[P_KFA1] + p[P_KFA2] * x))


@njit(cache=True, inline="always")
def _force(s, u, p):
    """Actuator force [N] for state s and amplifier input u [V] (eq. 2.2, with lag and limit)."""
    return _kf_at(s[0], p) * _clip_current(s[2] if p[P_TAU] > 0.0 else p[P_KD] * u, p)


@njit(cache=True, inline="always")
def _stribeck(v, fr, p):
    """Stribeck friction's excess over the Coulomb level [N]: (Fs - Fc) exp(-(v/vs)^2) along the sliding
    direction (the velocity's sign; at v = 0 that of the friction held, fr)."""
    e = p[P_FSX]
    if e == 0.0:
        return 0.0
    sg = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else (1.0 if fr > 0.0 else (-1.0 if fr < 0.0 else 0.0)))
    r = v / p[P_VS]
    return e * math.exp(-r * r) * sg


@njit(cache=True, inline="always")
def _extra_force(s, p):
    """The force the states with memory put on the stage [N], on the spring's side: the coupled body's
    spring and damper k_e (x - x_e) + c_e (v - v_e), the hysteretic force z. The body's state is its
    displacement from the stage, r = x_e - x, and its rate (zero: at rest on the stage, wherever it is)."""
    f = 0.0
    ie = int(p[P_IXE])
    if ie > 0:  # (r = x_e - x: the body's spring pulls the stage by k_e r + c_e r')
        f -= p[P_CMK] * s[ie] + p[P_CMC] * s[ie + 1]
    iz = int(p[P_IZ])
    if iz > 0:
        f += s[iz]
    return f


@njit(cache=True, inline="always")
def _extra_deriv(s, vx, ax, p, out):
    """d/dt of the states with memory, the stage moving at vx with acceleration ax: the coupled body,
    m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e'), as r = x_e - x: r'' = -(k_e r + c_e r') / m_e - x'', and the
    Bouc-Wen force (n = 1), z' = alpha x' - beta (gamma |x'| z + delta x' |z|)."""
    ie = int(p[P_IXE])
    if ie > 0:
        out[ie] = s[ie + 1]
        out[ie + 1] = -(p[P_CMK] * s[ie] + p[P_CMC] * s[ie + 1]) / p[P_CMM] - ax
    iz = int(p[P_IZ])
    if iz > 0:
        z = s[iz]
        out[iz] = p[P_BWA] * vx - p[P_BWB] * (p[P_BWG] * abs(vx) * z + p[P_BWD] * vx * abs(z))


@njit(cache=True, inline="always")
def _has_memory(p):
    return p[P_IZ] > 0.0 or p[P_IXE] > 0.0


@njit(cache=True, inline="always")
def _deriv(s, u, p, modes, out, fric, stuck):
    """ds/dt for amplifier input u; `fric` is the friction force held over the substep,
    `stuck` freezes the stage (static friction holds it)."""
    x = s[0]
    v = s[1]
    f = _force(s, u, p)
    if stuck:
        out[0] = 0.0
        out[1] = 0.0
    else:
        out[0] = v
        out[1] = (f - p[P_C] * v - _spring(x, p) - _terms(x, v, p) - fric - _stribeck(v, fric, p)
                  - _extra_force(s, p)) / p[P_M]
    if _has_memory(p):
        _extra_deriv(s, out[0], out[1], p, out)
    if p[P_TAU] > 0.0:
        out[2] = (p[P_KD] * u - s[2]) / p[P_TAU]
    else:
        out[2] = 0.0
    for j in range(modes.shape[0]):
        w = modes[j, 0]
        q = s[3 + 2 * j]
        qd = s[4 + 2 * j]
        out[3 + 2 * j] = qd
        out[4 + 2 * j] = modes[j, 2] * f / p[P_M] - 2.0 * modes[j, 1] * w * qd - w * w * q


@njit(cache=True)
def _friction_at_rest(s, u, p):
    """Friction for a stage whose velocity has just passed through zero (Karnopp): stuck while the other
    forces stay within F_c, else F_c opposing their resultant."""
    net = _force(s, u, p) - _spring(s[0], p) - _terms(s[0], 0.0, p) - _extra_force(s, p)
    if abs(net) <= p[P_FRIC] + p[P_FSX]:  # (Stribeck: the static level Fs holds it)
        return net, True
    return (p[P_FRIC] if net > 0.0 else -p[P_FRIC]), False


@njit(cache=True)
def _friction_state(s, u, p):
    """Coulomb friction over the next substep (Karnopp): (force [N], stuck).

    Moving: F_c sign(v), held over the substep. At rest: stuck while the other forces stay
    within F_c, else it breaks away opposing their resultant.
    """
    fc = p[P_FRIC]
    if fc == 0.0 and p[P_FSX] == 0.0:
        return 0.0, False
    v = s[1]
    if v != 0.0:
        return (fc if v > 0.0 else -fc), False
    return _friction_at_rest(s, u, p)


@njit(cache=True, inline="always")
def _lag_current(i0, u0, u1, h, t, p):
    """The coil current at time t of a step of length h over which the input ramps from u0 to u1,
    exactly: tau i' + i = kd u(t) gives i(t) = kd (u(t) - beta tau) + (i0 - kd (u0 - beta tau)) e^(-t/tau),
    beta = (u1 - u0) / h (the lag is linear, so the stage's RK4 needs no substeps for its time constant)."""
    tau = p[P_TAU]
    if tau <= 0.0:
        return 0.0
    beta = (u1 - u0) / h
    kd = p[P_KD]
    return kd * (u0 + beta * (t - tau)) + (i0 - kd * (u0 - beta * tau)) * math.exp(-t / tau)


_CROSSING_ITERATIONS = 4  # RK4 steps that locate a zero of the velocity within a substep


@njit(cache=True, inline="always")
def _rk4_step(s, u0, um, u1, h, p, modes, work, fr, stuck):
    """One classic RK4 step of length h in place, friction `fr` held, inputs u0, um, u1 at its start,
    middle and end. work: (6, n) scratch rows k1, k2, k3, k4, tmp (row 5 is the caller's)."""
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    n = s.shape[0]
    # the coil current (state 2) exactly, as in _rk4_step_scalar
    c_mid, c_end = _lag_current(s[2], u0, u1, h, 0.5 * h, p), _lag_current(s[2], u0, u1, h, h, p)
    _deriv(s, u0, p, modes, k1, fr, stuck)
    for i in range(n):
        tmp[i] = s[i] + 0.5 * h * k1[i]
    tmp[2] = c_mid
    _deriv(tmp, um, p, modes, k2, fr, stuck)
    for i in range(n):
        tmp[i] = s[i] + 0.5 * h * k2[i]
    tmp[2] = c_mid
    _deriv(tmp, um, p, modes, k3, fr, stuck)
    for i in range(n):
        tmp[i] = s[i] + h * k3[i]
    tmp[2] = c_end
    _deriv(tmp, u1, p, modes, k4, fr, stuck)
    for i in range(n):
        s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    s[2] = c_end


@njit(cache=True, inline="always")
def _ramp(ua, ub, T, t):
    return ua + (ub - ua) * (t / T)


@njit(cache=True)
def _held_net_force(x, i0, u0, u1, h, t, p, fe):
    """The force other than friction on a stage held at x, at time t of a step of length h whose input
    ramps from u0 to u1 (the coil current from i0, exactly); fe: the force of the states with memory, held."""
    cur = _lag_current(i0, u0, u1, h, t, p) if p[P_TAU] > 0.0 else p[P_KD] * (u0 + (u1 - u0) * (t / h))
    return _kf_at(x, p) * _clip_current(cur, p) - _spring(x, p) - _terms(x, 0.0, p) - fe


@njit(cache=True)
def _breakaway(x, i0, u0, u1, h, p, fe):
    """When a stage held by static friction breaks away within a step of length h: (t, the other forces
    at t), t = h when it stays held. Located by regula falsi on |force| - F_s (the current is exact; F_s
    the Coulomb level, or Stribeck's static level)."""
    fc = p[P_FRIC] + p[P_FSX]
    g_hi = abs(_held_net_force(x, i0, u0, u1, h, h, p, fe)) - fc
    if g_hi <= 0.0:
        return h, 0.0
    lo, g_lo, hi = 0.0, abs(_held_net_force(x, i0, u0, u1, h, 0.0, p, fe)) - fc, h
    for _ in range(_CROSSING_ITERATIONS):
        t = lo + (hi - lo) * (-g_lo) / (g_hi - g_lo)
        g = abs(_held_net_force(x, i0, u0, u1, h, t, p, fe)) - fc
        if g > 0.0:
            hi, g_hi = t, g
        else:
            lo, g_lo = t, g
    return hi, _held_net_force(x, i0, u0, u1, h, hi, p, fe)


@njit(cache=True)
def _rk4_step_rare(s, u0, um, u1, h, p, modes, work, fr, stuck):
    """_rk4_step as a call, for the rare steps (a velocity crossing, a held stage): inlining the step at
    every call site multiplies the compile time (minutes on a cold cache) for no speed."""
    _rk4_step(s, u0, um, u1, h, p, modes, work, fr, stuck)


@njit(cache=True)
def _held_step(s, u0, u1, h, p, modes, work):
    """A step of length h (input ramping u0 -> u1) that starts with the stage held by static friction:
    held until the other forces exceed F_c, then sliding against them for the rest of the step."""
    tb, net = _breakaway(s[0], s[2], u0, u1, h, p, _extra_force(s, p))
    s[1] = 0.0
    ub = u0 + (u1 - u0) * (tb / h)
    _rk4_step_rare(s, u0, 0.5 * (u0 + ub), ub, tb, p, modes, work, 0.0, True)
    if tb < h:
        _rk4_step_rare(s, ub, 0.5 * (ub + u1), u1, h - tb, p, modes, work, p[P_FRIC] if net > 0.0 else -p[P_FRIC],
                       False)


@njit(cache=True)
def _rk4_part(s, ua, ub, T, nsub, p, modes, work):
    """Integrate s over a part of duration T whose input ramps linearly from ua to ub.

    work: (6, n) scratch rows. Coulomb friction switches where the velocity crosses zero: a substep
    in which it changes sign is redone up to the crossing (regula falsi), and the rest of it is
    integrated with the friction of the new direction, or held (Karnopp); a held stage breaks away
    where the other forces exceed the friction, located within the substep too.
    """
    save = work[5]
    n = s.shape[0]
    h = T / nsub
    for j in range(nsub):
        t0 = j * h
        u0, u1 = _ramp(ua, ub, T, t0), _ramp(ua, ub, T, t0 + h)
        fr, stuck = _friction_state(s, u0, p)
        if stuck:
            _held_step(s, u0, u1, h, p, modes, work)
            continue
        v_before = s[1]
        for i in range(n):
            save[i] = s[i]
        _rk4_step(s, u0, _ramp(ua, ub, T, t0 + 0.5 * h), u1, h, p, modes, work, fr, False)
        if (p[P_FRIC] != 0.0 or p[P_FSX] != 0.0) and v_before * s[1] < 0.0:
            lo, vlo, hi, vhi = 0.0, v_before, h, s[1]
            h1 = h * v_before / (v_before - s[1])
            for it in range(_CROSSING_ITERATIONS):
                for i in range(n):
                    s[i] = save[i]
                _rk4_step_rare(s, u0, _ramp(ua, ub, T, t0 + 0.5 * h1), _ramp(ua, ub, T, t0 + h1), h1, p, modes, work,
                               fr, False)
                if it == _CROSSING_ITERATIONS - 1 or abs(s[1]) <= 1e-12 * abs(v_before):
                    break
                if s[1] * vlo > 0.0:
                    lo, vlo = h1, s[1]
                else:
                    hi, vhi = h1, s[1]
                h1 = lo + (hi - lo) * vlo / (vlo - vhi)
            ta = t0 + h1
            h2 = h - h1
            fr2, stuck2 = _friction_at_rest(s, _ramp(ua, ub, T, ta), p)
            if stuck2:
                _held_step(s, _ramp(ua, ub, T, ta), u1, h2, p, modes, work)
            else:
                _rk4_step_rare(s, _ramp(ua, ub, T, ta), _ramp(ua, ub, T, ta + 0.5 * h2), u1, h2, p, modes, work, fr2,
                               False)


@njit(cache=True, inline="always")
def _acc_lag(x, v, i, u, p, fric, stuck):
    """dv/dt of the stage without extra modes (scalars, for the fast path); i is the coil current
    (used when there is a lag)."""
    cur = _clip_current(i if p[P_TAU] > 0.0 else p[P_KD] * u, p)
    if stuck:
        return 0.0
    return (_kf_at(x, p) * cur - p[P_C] * v - _spring(x, p) - _terms(x, v, p) - fric - _stribeck(v, fric, p)) / p[P_M]


@njit(cache=True, inline="always")
def _rk4_step_scalar(x, v, i, u0, um, u1, h, p, fr, stuck):
    """_rk4_step for the state (x, v, i) without modes, with local scalars; the current exactly."""
    im, i1 = _lag_current(i, u0, u1, h, 0.5 * h, p), _lag_current(i, u0, u1, h, h, p)
    vx1 = 0.0 if stuck else v
    a1 = _acc_lag(x, v, i, u0, p, fr, stuck)
    x2, v2 = x + 0.5 * h * vx1, v + 0.5 * h * a1
    vx2 = 0.0 if stuck else v2
    a2 = _acc_lag(x2, v2, im, um, p, fr, stuck)
    x3, v3 = x + 0.5 * h * vx2, v + 0.5 * h * a2
    vx3 = 0.0 if stuck else v3
    a3 = _acc_lag(x3, v3, im, um, p, fr, stuck)
    x4, v4 = x + h * vx3, v + h * a3
    vx4 = 0.0 if stuck else v4
    a4 = _acc_lag(x4, v4, i1, u1, p, fr, stuck)
    return (x + h / 6.0 * (vx1 + 2.0 * vx2 + 2.0 * vx3 + vx4), v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4), i1)


@njit(cache=True)
def _rk4_step_scalar_rare(x, v, i, u0, um, u1, h, p, fr, stuck):
    """_rk4_step_scalar as a call, for the rare steps (see _rk4_step_rare)."""
    return _rk4_step_scalar(x, v, i, u0, um, u1, h, p, fr, stuck)


@njit(cache=True)
def _held_step_scalar(x, i, u0, u1, h, p):
    """_held_step for the state (x, v, i) without modes: (x, v, i) after the step."""
    tb, net = _breakaway(x, i, u0, u1, h, p, 0.0)
    ib = _lag_current(i, u0, u1, h, tb, p)
    if tb >= h:
        return x, 0.0, ib
    ub = u0 + (u1 - u0) * (tb / h)
    return _rk4_step_scalar_rare(x, 0.0, ib, ub, 0.5 * (ub + u1), u1, h - tb, p,
                                 p[P_FRIC] if net > 0.0 else -p[P_FRIC], False)


@njit(cache=True)
def _rk4_part_scalar(s, ua, ub, T, nsub, p):
    """_rk4_part for the state (x, v, i) without modes, with local scalars (several times faster)."""
    x, v, i = s[0], s[1], s[2]
    h = T / nsub
    for j in range(nsub):
        t0 = j * h
        u0, u1 = _ramp(ua, ub, T, t0), _ramp(ua, ub, T, t0 + h)
        s[0], s[1], s[2] = x, v, i
        fr, stuck = _friction_state(s, u0, p)
        if stuck:
            x, v, i = _held_step_scalar(x, i, u0, u1, h, p)
            continue
        xn, vn, i_n = _rk4_step_scalar(x, v, i, u0, _ramp(ua, ub, T, t0 + 0.5 * h), u1, h, p, fr, False)
        if (p[P_FRIC] != 0.0 or p[P_FSX] != 0.0) and v * vn < 0.0:
            # the velocity crosses zero within the substep: up to the crossing (regula falsi) with this
            # friction, then from rest: held, or sliding the other way
            lo, vlo, hi, vhi = 0.0, v, h, vn
            h1 = h * v / (v - vn)
            for it in range(_CROSSING_ITERATIONS):
                xn, vn, i_n = _rk4_step_scalar_rare(x, v, i, u0, _ramp(ua, ub, T, t0 + 0.5 * h1),
                                                    _ramp(ua, ub, T, t0 + h1), h1, p, fr, False)
                if it == _CROSSING_ITERATIONS - 1 or abs(vn) <= 1e-12 * abs(v):
                    break
                if vn * vlo > 0.0:
                    lo, vlo = h1, vn
                else:
                    hi, vhi = h1, vn
                h1 = lo + (hi - lo) * vlo / (vlo - vhi)
            ta, h2 = t0 + h1, h - h1
            s[0], s[1], s[2] = xn, vn, i_n
            fr2, stuck2 = _friction_at_rest(s, _ramp(ua, ub, T, ta), p)
            if stuck2:
                xn, vn, i_n = _held_step_scalar(xn, i_n, _ramp(ua, ub, T, ta), u1, h2, p)
            else:
                xn, vn, i_n = _rk4_step_scalar_rare(xn, vn, i_n, _ramp(ua, ub, T, ta), _ramp(ua, ub, T, ta + 0.5 * h2),
                                                    u1, h2, p, fr2, False)
        x, v, i = xn, vn, i_n
    s[0], s[1], s[2] = x, v, i


# fast path: the flags of the stage integrator below. No nnan/ninf: the kernels' finiteness
# checks must keep working. reassoc/contract let LLVM shorten the RK4 stages' dependency chain
# (the integrator is latency-bound); the results differ from strict IEEE order by rounding only.
_FAST = {"nsz", "arcp", "contract", "reassoc"}


@njit(cache=True, inline="always")
def _acc_fast(x, v, g, cm, kp, kn, np_, nn, lden, lx2, k3, p, im):
    """dv/dt of the bare stage for a constant force: everything pre-divided by the mass.

    g = F/m, cm = c/m, kp/kn = k/m by side, np_/nn = errorN EI/m by side (eq. 5.3), k3 = Duffing k3/m;
    the force terms (p, im = 1/m) where the model has any.
    """
    if x >= 0.0:
        k, ne = kp, np_
    else:
        k, ne = kn, nn
    a = g - k * x
    if ne != 0.0:
        a -= _cubic(x, ne, lden, lx2)
    if k3 != 0.0:
        a -= k3 * x * x * x
    if p[P_NFT] != 0.0:
        a -= _terms(x, v, p) * im
    return a - cm * v


@njit(cache=True, inline="always", fastmath=_FAST)
def _fast_substep(x, v, g0, gm, g1, h, cm, kp, kn, np_, nn, lden, lx2, k3, p, im):
    """One RK4 substep of the bare stage, force/m g0, gm, g1 at its start, middle and end. The stages
    are rewritten to shorten the dependency chain: x3 = x2 + h^2/4 a1, x4 = x + h v + h^2/2 a2,
    x' = x + h v + h^2/6 (a1 + a2 + a3), which is the classic RK4 update for x' = v."""
    hh = 0.5 * h
    a1 = _acc_fast(x, v, g0, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    x2 = x + hh * v
    v2 = v + hh * a1
    a2 = _acc_fast(x2, v2, gm, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    x3 = x2 + hh * hh * a1
    v3 = v + hh * a2
    a3 = _acc_fast(x3, v3, gm, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    xh = x + h * v
    x4 = xh + h * hh * a2
    v4 = v + h * a3
    a4 = _acc_fast(x4, v4, g1, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    return xh + h * h / 6.0 * (a1 + a2 + a3), v + h / 6.0 * (a1 + 2.0 * (a2 + a3) + a4)


@njit(cache=True, inline="always")
def _force_per_mass(u, p):
    return p[P_KF] * _clip_current(p[P_KD] * u, p) / p[P_M]


@njit(cache=True, fastmath=_FAST)
def _rk4_fast(s, ua, ub, T, nsub, p):
    """_rk4_part_scalar for the common plant: no modes, no friction, no lag, no cross-coupling (force terms
    allowed). Same
    RK4 (same substeps) on local scalars, everything pre-divided by the mass; a held input (ua == ub)
    evaluates the force once."""
    im = 1.0 / p[P_M]
    cm = p[P_C] * im
    kp, kn = p[P_KPOS] * im, p[P_KNEG] * im
    np_, nn = p[P_NPOS] * p[P_EI] * im, p[P_NNEG] * p[P_EI] * im
    lden, lx2 = p[P_LDEN], p[P_LX2]
    k3 = p[P_K3] * im
    x, v = s[0], s[1]
    h = T / nsub
    if ua == ub:
        g = _force_per_mass(ua, p)
        for _ in range(nsub):
            x, v = _fast_substep(x, v, g, g, g, h, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    else:
        g1 = _force_per_mass(ua, p)
        for j in range(nsub):
            g0 = g1
            gm = _force_per_mass(_ramp(ua, ub, T, (j + 0.5) * h), p)
            g1 = _force_per_mass(_ramp(ua, ub, T, (j + 1.0) * h), p)
            x, v = _fast_substep(x, v, g0, gm, g1, h, cm, kp, kn, np_, nn, lden, lx2, k3, p, im)
    s[0], s[1] = x, v


@njit(cache=True, inline="always")
def _fast_plant(p, modes):
    """True when _rk4_fast applies to this plant."""
    return (modes.shape[0] == 0 and p[P_FRIC] == 0.0 and p[P_TAU] == 0.0 and p[P_XCS] == 0.0 and p[P_FSX] == 0.0
            and p[P_KFA1] == 0.0 and p[P_KFA2] == 0.0 and not _has_memory(p))


@njit(cache=True, inline="always")
def _u(u, j):
    """Input sample j of the (already integer-delayed) sequence; rest (0 V) before the start."""
    if j < 0:
        return 0.0
    if j >= u.shape[0]:
        return u[u.shape[0] - 1]
    return u[j]


@njit(cache=True)
def _part_inputs(u, k, frac, foh):
    """Inputs over interval k = [t_k, t_k+1] delayed by a fraction `frac` of a sample.

    Returns (ua1, ub1, ua2, ub2): part 1 spans frac*Ts (input of the previous sample, its
    tail), part 2 spans (1 - frac)*Ts (input of sample k). ZOH: constant parts; FOH: ramps.
    """
    if not foh:
        a = _u(u, k - 1)
        b = _u(u, k)
        return a, a, b, b
    um1, u0, up1 = _u(u, k - 1), _u(u, k), _u(u, k + 1)
    mid1 = um1 + (u0 - um1) * (1.0 - frac)
    mid2 = u0 + (up1 - u0) * (1.0 - frac)
    return mid1, u0, u0, mid2


@njit(cache=True)
def _advance_rk4(s, u, k, frac, foh, Ts, nsub, p, modes, work):
    # (no row views of `work` here: each view costs atomic reference counting, per sample)
    ua1, ub1, ua2, ub2 = _part_inputs(u, k, frac, foh)
    scalar = modes.shape[0] == 0 and not _has_memory(p)  # (the scalar path holds x, v and i alone)
    fast = _fast_plant(p, modes)
    if p[P_IZ] > 0.0:
        # a hysteresis's z relaxes at beta (|gamma| + |delta|) |v|: the sub-steps follow that rate at the speed this
        # sample may reach (its speed and its acceleration over the sample) instead of the record's largest speed;
        # at most plant.MAX_SUBSTEPS_PER_SAMPLE
        _deriv(s, ua2, p, modes, work[0], 0.0, False)
        speed = abs(s[1]) + Ts * abs(work[0, 1])
        rate = p[P_BWB] * (abs(p[P_BWG]) + abs(p[P_BWD])) * speed
        need = int(math.ceil(Ts * rate / 0.03))
        if need > nsub:
            nsub = min(need, 4096)
    if frac > 0.0:
        n1 = max(1, int(math.ceil(nsub * frac)))
        if fast:
            _rk4_fast(s, ua1, ub1, frac * Ts, n1, p)
        elif scalar:
            _rk4_part_scalar(s, ua1, ub1, frac * Ts, n1, p)
        else:
            _rk4_part(s, ua1, ub1, frac * Ts, n1, p, modes, work)
    n2 = max(1, int(math.ceil(nsub * (1.0 - frac))))
    if fast:
        _rk4_fast(s, ua2, ub2, (1.0 - frac) * Ts, n2, p)
    elif scalar:
        _rk4_part_scalar(s, ua2, ub2, (1.0 - frac) * Ts, n2, p)
    else:
        _rk4_part(s, ua2, ub2, (1.0 - frac) * Ts, n2, p, modes, work)


@njit(cache=True)
def _advance_exact(s, u, k, frac, foh, mats, work):
    """Exact propagation of a linear plant: s <- Phi s + G1 ua + G2 (ub - ua), per part.

    work: scratch, row 0 is used. (Indexed in place: a row view per sample would cost atomic
    reference counting.)
    """
    ua1, ub1, ua2, ub2 = _part_inputs(u, k, frac, foh)
    n = s.shape[0]
    start = 0 if frac > 0.0 else 1
    for part in range(start, 2):
        ua = ua1 if part == 0 else ua2
        ub = ub1 if part == 0 else ub2
        for i in range(n):
            acc = mats[part, i, n] * ua + mats[part, i, n + 1] * (ub - ua)
            for j in range(n):
                acc += mats[part, i, j] * s[j]
            work[0, i] = acc
        for i in range(n):
            s[i] = work[0, i]


@njit(cache=True)
def _advance_modes(s, wa1, wb1, wa2, wb2, frac, mm):
    """Exact update of the extra modes over one interval.

    The modes of the modal sum are linear and driven only by the actuator force, not by the
    stage's state. Without a lag that force is algebraic in the input and w is the force [N];
    with a lag (and a current limit out of reach) the force is kf*i with i linear in the input,
    w is the input [V] and the current i enters too. mm[part, mode] holds the rows
    [Phi_qq, Phi_qq', Phi_qi, G1, G2] of q and q' and (row 2) of i, for w ramping over the part.
    Call it before the stage is advanced: it starts from the current s[2] at the interval's start.
    """
    start = 0 if frac > 0.0 else 1
    i0 = s[2]
    for part in range(start, 2):
        wa = wa1 if part == 0 else wa2
        dw = (wb1 if part == 0 else wb2) - wa
        for j in range(mm.shape[1]):
            q = s[3 + 2 * j]
            qd = s[4 + 2 * j]
            r = mm[part, j]
            s[3 + 2 * j] = r[0, 0] * q + r[0, 1] * qd + r[0, 2] * i0 + r[0, 3] * wa + r[0, 4] * dw
            s[4 + 2 * j] = r[1, 0] * q + r[1, 1] * qd + r[1, 2] * i0 + r[1, 3] * wa + r[1, 4] * dw
        i0 = mm[part, 0, 2, 2] * i0 + mm[part, 0, 2, 3] * wa + mm[part, 0, 2, 4] * dw


@njit(cache=True, nogil=True)  # nogil: the diagnosis evaluates Jacobian columns in threads
def _open_loop_kernel(u, s0, k0, Ts, frac, foh, nsub, p, modes, exact, mats, mm):
    """States at samples k0..N-1 of input u (N samples) from state s0 at sample k0, and the force there.

    k0 > 0 lets a piece of a long run read the input sample before its first interval (a fractional
    delay's part 1, u[k0 - 1]) as the whole run does."""
    N = u.shape[0]
    n = s0.shape[0]
    out = np.empty((N - k0, n))
    force = np.empty(N - k0)
    s = s0.copy()
    work = np.empty((6, n))
    for k in range(k0, N):
        for i in range(n):
            out[k - k0, i] = s[i]
        ua1, ub1, ua2, ub2 = _part_inputs(u, k, frac, foh)
        force[k - k0] = _force(s, ua1 if frac > 0.0 else ua2, p)
        if exact:
            _advance_exact(s, u, k, frac, foh, mats, work)
        else:
            if mm.shape[1] > 0:  # before the stage (reads the current at the interval's start)
                if p[P_TAU] > 0.0:
                    _advance_modes(s, ua1, ub1, ua2, ub2, frac, mm)
                else:
                    _advance_modes(s, _force(s, ua1, p), _force(s, ub1, p), _force(s, ua2, p), _force(s, ub2, p), frac, mm)
            _advance_rk4(s, u, k, frac, foh, Ts, nsub, p, modes, work)
    return out, force


@njit(cache=True, inline="always")
def _law_force(x, c):
    if x >= 0.0:
        el, en = c[C_ELP], c[C_ENP]
    else:
        el, en = c[C_ELN], c[C_ENN]
    return (c[C_K0] + el) * x + _cubic(x, en * c[C_EI], c[C_LDEN], c[C_LX2])  # eq. 5.3


@njit(cache=True, inline="always")
def _law_stiffness(x, ref, c):
    """Eq. 3.19 with errorL and errorN; the side is chosen by the reference's sign (Appendix C)."""
    if ref >= 0.0:
        el, en = c[C_ELP], c[C_ENP]
    else:
        el, en = c[C_ELN], c[C_ENN]
    D = c[C_LDEN] + c[C_LX2] * x * x
    return c[C_K0] + el + c[C_EI] * (3.0 * en * x * x / D - 2.0 * en * c[C_LX2] * x**4 / (D * D))


@njit(cache=True)
def _observer_step(obs, y, a, L1, L2, Ts):
    """One step of the discrete observer of Fig. 4.12; returns the velocity estimate [m/s].

    obs = [x^_k, S_k, e_{k-1}] is updated in place to time k+1. With W = S + L2 z^-1 E,
    S = L1 z^-1 E / (z - 1) (+ the feedforward acceleration a, T^2/2 a per sample, undelayed)
    and X^ = (z + 1)/(z - 1) W, x^/x has the denominator z^3 + (L2-2) z^2 + (L1+1) z + L1 - L2
    of eq. 4.5 (and the numerator L2 z^2 + L1 z + L1 - L2). The velocity estimate is the
    trapezoid's slope 2 w_{k+1}/T, which already uses the newest error e_k.
    """
    xh, S, e_prev = obs[0], obs[1], obs[2]
    e = y - xh
    w = S + L2 * e_prev
    S_next = S + L1 * e_prev + 0.5 * Ts * Ts * a
    w_next = S_next + L2 * e
    obs[0] = xh + w_next + w
    obs[1] = S_next
    obs[2] = e
    return 2.0 * w_next / Ts


@njit(cache=True)
def _observe(y, a, L1, L2, Ts):
    n = y.shape[0]
    xh = np.empty(n)
    vh = np.empty(n)
    obs = np.zeros(3)
    for k in range(n):
        xh[k] = obs[0]
        vh[k] = _observer_step(obs, y[k], a[k], L1, L2, Ts)
    return xh, vh


@njit(cache=True)
def _closed_loop_kernel(X, V, A, noise, c, Ts, p, modes, exact, mats, nsub, nd, frac, mm, k_start, k_stop,
                        s, obs, carry, y_out, xtrue, vtrue, vhat_out, u_out, force, u_amp, u_cmd):
    """Samples k_start..k_stop-1 of the closed loop (Fig. 4.5), writing into the run's output arrays.

    The loop's state lives in the arguments (plant s, observer obs, carry = [y_prev, integral]) and the
    command histories u_amp/u_cmd, so a long run is called in pieces (a signal is answered between them)
    with the one call's result. Returns the first sample at which the stage left ±10 mm (-1: none); the
    outputs from there on are NaN."""
    N = X.shape[0]
    nm = max(modes.shape[0], mm.shape[1])  # mm: modes advanced apart from the stage
    n = s.shape[0]  # (x, v, i, the modes, the states with memory)
    work = np.empty((6, n))
    d = int(c[C_DELAY])
    look = int(c[C_LOOKAHEAD])
    y_prev = carry[0]
    integ = carry[1]
    unstable = -1
    vmax = c[C_VMAX]  # the DAC's range [V]
    res = c[C_ENC]
    dstep = c[C_DACSTEP]
    gain = c[C_GAIN]
    fast = frac == 0.0 and _fast_plant(p, modes)
    for k in range(k_start, k_stop):
        # measured point and encoder
        ym = s[0]
        vm = s[1]
        for j in range(nm):
            ym += s[3 + 2 * j]
            vm += s[4 + 2 * j]
        xtrue[k] = ym
        vtrue[k] = vm
        if not (abs(ym) < 0.01) or not math.isfinite(ym):
            unstable = k
            for kk in range(k, N):
                y_out[kk] = np.nan
                xtrue[kk] = np.nan
                vtrue[kk] = np.nan
                vhat_out[kk] = np.nan
                u_out[kk] = np.nan
                force[kk] = np.nan
            break
        y = math.floor(ym / res + 0.5) * res if res > 0.0 else ym
        y_out[k] = y
        # references the command will meet
        kr = k + look
        if kr > N - 1:
            kr = N - 1
        Xr, Vr, Ar = X[kr], V[kr], A[kr]
        # velocity estimate
        if c[C_VEL] == 0.0:
            vh = (y - y_prev) / Ts if k > 0 else 0.0
        else:
            a_obs = A[k]  # commanded: the feedforward's acceleration (Fig. 4.11's F^/m)
            if c[C_OBSF] == 1.0:  # applied: the force of the DAC code at the amplifier this interval
                j = k - d if d > 0 else k - 1  # without a computation delay, the newest code known
                a_obs = (u_cmd[j] * gain if j >= 0 else 0.0) / c[C_M]
            vh = _observer_step(obs, y, a_obs, c[C_L1], c[C_L2], Ts)
        vhat_out[k] = vh
        y_prev = y
        ex = X[k] - y
        ev = V[k] - vh
        # feedforward (eq. 3.2 / 5.3)
        ff = 0.0
        if c[C_FFMODE] == 1.0:
            ff = c[C_M] * Ar + c[C_C] * Vr + c[C_K] * Xr
        elif c[C_FFMODE] == 2.0:
            ff = c[C_M] * Ar + c[C_C] * Vr + _law_force(Xr, c)
        # Newton block (Fig. 4.7, eq. 5.1)
        fn = 0.0
        if c[C_NEWTON] != 0.0:
            kn = c[C_K] if c[C_NSTIFF] == 0.0 else _law_stiffness(y, X[k], c)
            fn = c[C_NEWTON] * (kn * ex + c[C_C] * ev)
        # PID (Fig. 4.8) with conditional integration
        u_lin = (ff + fn) / gain + c[C_KP] * ex + c[C_KD] * ev
        u_try = u_lin + c[C_KI] * (integ + ex * Ts)
        if abs(u_try) < vmax or (u_try > 0) != (ex > 0):
            integ += ex * Ts
        u = u_lin + c[C_KI] * integ
        if u > vmax:
            u = vmax
        elif u < -vmax:
            u = -vmax
        if dstep > 0.0:
            u = math.floor(u / dstep + 0.5) * dstep
        u_cmd[k] = u
        u_out[k] = u
        # amplifier input during interval k: command of sample k - d, plus noise
        if k - d >= 0:
            u_amp[k] = u_cmd[k - d] + noise[k]
        else:
            u_amp[k] = noise[k]
        # plant over [t_k, t_k+1]; a plant delay reads the amplifier input nd samples back
        jj = k - nd
        ua = 0.0
        if frac > 0.0:
            ua = u_amp[jj - 1] if jj - 1 >= 0 else 0.0
        elif jj >= 0:
            ua = u_amp[jj]
        force[k] = _force(s, ua, p)
        if not exact and mm.shape[1] > 0:
            ub = ua
            if frac > 0.0:
                ub = u_amp[jj] if jj >= 0 else 0.0
            if p[P_TAU] > 0.0:
                _advance_modes(s, ua, ua, ub, ub, frac, mm)
            else:
                _advance_modes(s, force[k], force[k], _force(s, ub, p), _force(s, ub, p), frac, mm)
        if exact:
            _advance_exact(s, u_amp, jj, frac, False, mats, work)
        elif fast:  # = _advance_rk4 for an undelayed common plant, without its dispatch
            _rk4_fast(s, ua, ua, Ts, nsub, p)
        else:
            _advance_rk4(s, u_amp, jj, frac, False, Ts, nsub, p, modes, work)
    carry[0] = y_prev
    carry[1] = integ
    return unstable




# ============================================================================================
# Identification (nanocal.analysis.identify): the output-error fit's passes over the data
# ============================================================================================
# The model is 1/(s^2 + a1 s + a0) sampled as x[k+1] = Phi x[k] + H0 u[k] + H1 u[k+1],
# y[k] = x[k][0] (nanocal.sim.discretise), with the sensitivities to its parameters propagated
# alongside. Plain loops rather than BLAS: on a busy machine a multithreaded BLAS call on a long
# vector can cost milliseconds, which would dominate a fit that needs only a few passes.


@njit(cache=True)
def _simulate_kernel(u, Phi, H0, H1, dPhi, dH0, dH1):
    """X[:, 0] = response from rest; X[:, 1 + j] = its derivative w.r.t. parameter j of dPhi."""
    n = u.shape[0]
    p = dPhi.shape[0]
    X = np.empty((n, 1 + p))
    x0 = 0.0
    x1 = 0.0
    s = np.zeros((p, 2))
    for k in range(n):
        X[k, 0] = x0
        for j in range(p):
            X[k, 1 + j] = s[j, 0]
        uk = u[k]
        un = u[k + 1] if k + 1 < n else u[n - 1]
        for j in range(p):
            s0 = (Phi[0, 0] * s[j, 0] + Phi[0, 1] * s[j, 1] + dPhi[j, 0, 0] * x0 + dPhi[j, 0, 1] * x1
                  + dH0[j, 0] * uk + dH1[j, 0] * un)
            s1 = (Phi[1, 0] * s[j, 0] + Phi[1, 1] * s[j, 1] + dPhi[j, 1, 0] * x0 + dPhi[j, 1, 1] * x1
                  + dH0[j, 1] * uk + dH1[j, 1] * un)
            s[j, 0] = s0
            s[j, 1] = s1
        n0 = Phi[0, 0] * x0 + Phi[0, 1] * x1 + H0[0] * uk + H1[0] * un
        n1 = Phi[1, 0] * x0 + Phi[1, 1] * x1 + H0[1] * uk + H1[1] * un
        x0 = n0
        x1 = n1
    return X


@njit(cache=True)
def _gram_kernel(X, y):
    """X^T X, X^T y, column sums of X, sum of y."""
    n, q = X.shape
    XtX = np.zeros((q, q))
    Xty = np.zeros(q)
    sx = np.zeros(q)
    sy = 0.0
    for t in range(n):
        yt = y[t]
        sy += yt
        for i in range(q):
            xi = X[t, i]
            sx[i] += xi
            Xty[i] += xi * yt
            for j in range(i, q):
                XtX[i, j] += xi * X[t, j]
    for i in range(q):
        for j in range(i):
            XtX[i, j] = XtX[j, i]
    return XtX, Xty, sx, sy


@njit(cache=True)
def _residual_kernel(X, y, w0, c):
    """r = y - w0 X[:, 0] - c, with r^T r, X^T r and the sum of r."""
    n, q = X.shape
    r = np.empty(n)
    Xtr = np.zeros(q)
    rr = 0.0
    sr = 0.0
    for t in range(n):
        rt = y[t] - w0 * X[t, 0] - c
        r[t] = rt
        rr += rt * rt
        sr += rt
        for i in range(q):
            Xtr[i] += X[t, i] * rt
    return r, rr, Xtr, sr


# ============================================================================================
# Matrix exponential of small matrices (every discretisation: nanocal.sim.discretise.expm)
# ============================================================================================


@njit(cache=True)
def _matmul_small(A, B):
    n, m = A.shape
    p = B.shape[1]
    C = np.zeros((n, p))
    for i in range(n):
        for k in range(m):
            a = A[i, k]
            if a != 0.0:
                for j in range(p):
                    C[i, j] += a * B[k, j]
    return C


@njit(cache=True)
def expm_small(A):
    """exp(A) of a small dense matrix: scaling and squaring of the Taylor series (||A/2^s||_1 <= 1).

    Compiled, with no BLAS call: a 12x12 block costs ~0.1 ms where a threaded BLAS behind
    scipy.linalg.expm can cost ~10 ms on a loaded machine (identification calls it per iteration).
    """
    n = A.shape[0]
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(A[i, j])
        norm = max(norm, col)
    sq = 0
    while norm > 1.0 and sq < 1000:
        norm *= 0.5
        sq += 1
    As = A * (0.5**sq)
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 40):
        term = _matmul_small(term, As) / k
        E += term
        if np.max(np.abs(term)) <= 1e-18 * np.max(np.abs(E)):
            break
    for _ in range(sq):
        E = _matmul_small(E, E)
    return E


# ============================================================================================
# The response of a position-free stage's trajectory to a change of its starting velocity or of its
# parameters, along the trajectory (its variational equation), for the diagnosis of a drive: the tiles'
# initial-state projection needs the first at every evaluation, its Jacobian the others, and a simulation
# each from a perturbed start or parameter multiplied its cost
# ============================================================================================

#: the parameter slots this linearisation knows (those of revision 3): a plant that sets a later one (kf(x),
#: Stribeck, a hysteresis, a coupled body) is not in the variational equation and is simulated instead
KICK_KNOWN_SLOTS = N_P_STATIC


@njit(cache=True, inline="always")
def _terms_dv(v, p):
    """d/dv of the force terms of a position-free stage (their x exponents are zero) [N s/m]."""
    d = 0.0
    for j in range(int(p[P_NFT])):
        o = P_FT + FT_WIDTH * j
        c, dd = p[o + 2], p[o + 3]
        if c + dd == 0.0:
            continue
        # v^c |v|^d = sign(v)^c |v|^(c+d), so its derivative is (c+d) sign(v)^(c+1) |v|^(c+d-1)
        sgn = 1.0 if v >= 0.0 else -1.0
        d += p[o + 4] * (c + dd) * _ipow(abs(v), c + dd - 1.0) * (1.0 if int(c) % 2 == 1 else sgn)
    return d


@njit(cache=True, inline="always")
def _decay(dv, lam, t):
    """(dv after time t at the rate lam, the position it adds meanwhile: dv (1 - exp(-lam t)) / lam)."""
    e = math.exp(-lam * t)
    x = lam * t
    gain = t * (1.0 - 0.5 * x + x * x / 6.0) if abs(x) < 1e-4 else (1.0 - e) / lam
    return dv * e, dv * gain


#: the parameter slots whose changes _param_kicks follows: the mass, the damping, the Coulomb friction, the
#: current limit and the force terms' coefficients (not their exponents)
PARAM_KICK_SLOTS = np.array([P_M, P_C, P_FRIC, P_ILIM] + [P_FT + FT_WIDTH * j + 4 for j in range(MAX_FT)])


@njit(cache=True, inline="always")
def _slip_accel(v, f, sgn, p):
    """A position-free stage's acceleration [m/s^2] at velocity v under actuator force f, the Coulomb friction
    at the sign sgn (the side the stage slides on)."""
    return (f - p[P_C] * v - _terms(0.0, v, p) - p[P_FRIC] * sgn) / p[P_M]


@njit(cache=True, inline="always")
def _dslip_accel(v, f, sgn, p, d):
    """The change of _slip_accel for the change d of the parameter vector (in PARAM_KICK_SLOTS); a force at the
    amplifier's current limit moves with the limit."""
    dt = 0.0
    for j in range(int(p[P_NFT])):
        o = P_FT + FT_WIDTH * j
        if d[o + 4] != 0.0:
            dt += d[o + 4] * _ipow(v, p[o + 2]) * _ipow(abs(v), p[o + 3])
    df = 0.0
    if d[P_ILIM] != 0.0 and abs(f) >= abs(p[P_KF]) * p[P_ILIM] * (1.0 - 1e-12):
        df = p[P_KF] * d[P_ILIM] * (1.0 if f * p[P_KF] > 0.0 else -1.0)
    return (df - (d[P_C] * v + dt + d[P_FRIC] * sgn) - _slip_accel(v, f, sgn, p) * d[P_M]) / p[P_M]


@njit(cache=True, inline="always")
def _sgn(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@njit(cache=True, inline="always")
def _forced(dv, dx, lam, t, hs, he):
    """(dv, dx) after time t of dv' = -lam dv + h, h moving linearly from hs to he, exactly: the forced
    velocity hs (A0 - A1) + he A1 and position hs (B0 - B1) + he B1, A0 = (1 - e^(-lam t))/lam,
    A1 = (t - A0)/(lam t), B0 = (t - A0)/lam, B1 = (t^2/2 - B0)/(lam t) (their series for a small lam t)."""
    dv1, step = _decay(dv, lam, t)
    x = lam * t
    if abs(x) < 1e-2:
        a0 = t * (1.0 - x / 2.0 + x * x / 6.0)
        a1 = t * (0.5 - x / 6.0 + x * x / 24.0)
        b0 = t * t * (0.5 - x / 6.0 + x * x / 24.0)
        b1 = t * t * (1.0 / 6.0 - x / 24.0 + x * x / 120.0)
    else:
        a0 = (1.0 - math.exp(-x)) / lam
        a1 = (t - a0) / x
        b0 = (t - a0) / lam
        b1 = (0.5 * t * t - b0) / x
    return dv1 + hs * (a0 - a1) + he * a1, dx + step + hs * (b0 - b1) + he * b1


@njit(cache=True, nogil=True)
def _param_kicks(v, force, Ts, p, dp, held, state):
    """dx_k/dtheta_i: the position's response at the samples k = 0..N-1 of a position-free stage's trajectory
    (velocity v and actuator force at the samples) to each change dp[i] of its parameter vector (the mass,
    damping, Coulomb friction, current limit and force terms' coefficients: PARAM_KICK_SLOTS), from the trajectory's
    variational equation dv' = -(c + T'(v))/m dv + h_i(t), h_i the acceleration's change along the trajectory,
    from rest at the first sample. Where the velocity crosses zero the Coulomb friction flips, and the change
    of the crossing's time changes dv by the ratio of the accelerations after and before it (the saltation of
    a switched system); where the stage sticks, the change is absorbed (Karnopp); after a breakaway it starts
    from zero (the breakaway's later or
    earlier time changes nothing to first order, the acceleration being zero there). ``held``: the actuator force
    is held over each sample interval (a zero-order hold with no coil lag), else it moves linearly. ``state``
    (n, 2): each change's (dv, dx) at the first sample, updated in place to the last one's (a long trajectory
    goes in pieces that share their end samples); a zero change from (1, 0) is the response to a unit change
    of the starting velocity (the stage's velocity change decays at the rate -(c + T'(v))/m, a stick within one
    sample interval taken for a slip)."""
    N = v.shape[0]
    n = dp.shape[0]
    out = np.zeros((N, n))
    m, c, fc = p[P_M], p[P_C], p[P_FRIC]
    for i in range(n):
        d = dp[i]
        dv, dx = state[i, 0], state[i, 1]
        out[0, i] = dx
        lam0 = (c + _terms_dv(v[0], p)) / m
        for k in range(N - 1):
            v0, v1 = v[k], v[k + 1]
            f0 = force[k]
            f1 = f0 if held else force[k + 1]
            lam1 = (c + _terms_dv(v1, p)) / m
            s0, s1 = _sgn(v0), _sgn(v1)
            if fc != 0.0 and (v1 == 0.0 or v0 * v1 < 0.0 or v0 == 0.0):
                if v0 == 0.0:  # at rest at the sample: held, or breaking away within the interval
                    if v1 == 0.0:
                        dv = 0.0
                    else:
                        he = _dslip_accel(v1, f1, s1, p, d)
                        dv, dx = 0.5 * Ts * he, dx + Ts * Ts * he / 8.0
                else:
                    if v1 == 0.0:  # it sticks, where its deceleration has taken v0
                        a0 = _slip_accel(v0, f0, s0, p)
                        tc = min(Ts, abs(v0 / a0)) if a0 * v0 < 0.0 else Ts
                    else:
                        tc = Ts * v0 / (v0 - v1)
                    fcr = f0 + (f1 - f0) * (tc / Ts)
                    dv, dx = _forced(dv, dx, lam0, tc, _dslip_accel(v0, f0, s0, p, d), _dslip_accel(0.0, fcr, s0, p, d))
                    if v1 == 0.0:
                        dv = 0.0
                    else:
                        a_before = _slip_accel(0.0, fcr, s0, p)
                        a_after = _slip_accel(0.0, fcr, s1, p)
                        if abs(a_before) <= 1e-12 * (abs(a_after) + fc / m):
                            dv = 0.0
                        else:
                            dv, dx = _forced(dv * a_after / a_before, dx, lam1, Ts - tc,
                                             _dslip_accel(0.0, fcr, s1, p, d), _dslip_accel(v1, f1, s1, p, d))
            else:
                dv, dx = _forced(dv, dx, 0.5 * (lam0 + lam1), Ts, _dslip_accel(v0, f0, s0, p, d),
                                 _dslip_accel(v1, f1, s1, p, d))
            out[k + 1, i] = dx
            lam0 = lam1
        state[i, 0], state[i, 1] = dv, dx
    return out


@njit(cache=True, inline="always")
def _bw_exact(z, dx, lam):
    """z after a move dx of dz/dx = 1 - lam z (lam constant): 1/lam + (z - 1/lam) exp(-lam dx)."""
    if not abs(lam * dx) >= 1e-9 or lam == 0.0:  # (a move too short for the exponential's digits)
        return z + dx * (1.0 - lam * z)
    e = -lam * dx
    if e > 700.0:
        return math.inf if z - 1.0 / lam > 0.0 else -math.inf
    return 1.0 / lam + (z - 1.0 / lam) * math.exp(e)


@njit(cache=True)
def bouc_wen_path(x, g, h):
    """zeta along a path x: the Bouc-Wen force per alpha (n = 1), d zeta = dx - (g |dx| zeta + h dx |zeta|),
    g = beta gamma, h = beta delta [1/m], from zero at x[0]. Rate independent, so a function of the path alone;
    each sample's increment exactly (dz/dx = 1 - (g sign(dx) + h sign(z)) z is linear while z keeps its sign;
    where z passes zero, on from there with the other sign)."""
    n = x.shape[0]
    out = np.zeros(n)
    z = 0.0
    for k in range(1, n):
        dx = x[k] - x[k - 1]
        if dx == 0.0:
            out[k] = z
            continue
        sd = 1.0 if dx > 0.0 else -1.0
        for _ in range(2):
            sz = 1.0 if z > 0.0 else (-1.0 if z < 0.0 else sd)  # (at z = 0 it moves the way x does)
            lam = g * sd + h * sz
            zn = _bw_exact(z, dx, lam)
            if zn * sz >= 0.0:
                z = zn
                break
            # z reaches zero after the move d: 1/lam + (z - 1/lam) exp(-lam d) = 0
            arg = 1.0 - lam * z
            d = -z if abs(lam) < 1e-300 or arg <= 0.0 else math.log(arg) / lam
            dx -= d
            z = 0.0
        if not abs(z) < 1e300:  # (gamma + delta < 0: a force that grows without bound along this path)
            out[k:] = np.inf
            return out
        out[k] = z
    return out


# ============================================================================================
# A kernel built rather than loaded from the cache (the first run after an install): the user
# interface may say so (nanocal.progress.on_kernel_compile); numba fires the event on a cache miss only
# ============================================================================================


def _install_compile_listener() -> None:
    from numba.core import event

    class _Listener(event.Listener):
        def on_start(self, ev):
            data = ev.data if isinstance(ev.data, dict) else {}
            fn = getattr(data.get("dispatcher"), "py_func", None)
            if fn is not None and getattr(fn, "__module__", "") == __name__:
                from nanocal.progress import kernel_compile_started

                kernel_compile_started(fn.__name__)

        def on_end(self, ev):
            pass

    event.register("numba:compile", _Listener())


_install_compile_listener()
