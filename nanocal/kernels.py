"""All compiled (numba) code of nanocal in one module.

numba's on-disk cache is invalidated only when the file of a cached function changes; kernels
that inline helpers from another file would run stale code after that file changed. Keeping every
kernel here makes any edit recompile all of them.

Layout of the parameter vectors: `p` (the plant, built by nanocal.simulate.compile_plant) and `c`
(the controller, built by nanocal.control.controller_vector).
"""

import math

import numpy as np
from numba import njit

# --- parameter vector layout (numba-friendly) ----------------------------------------------
P_M, P_C, P_KD, P_KF = 0, 1, 2, 3
P_KPOS, P_KNEG, P_NPOS, P_NNEG = 4, 5, 6, 7
P_EI, P_LDEN, P_LX2 = 8, 9, 10
P_FRIC, P_TAU, P_ILIM = 11, 13, 14  # 12 unused
P_XCS, P_XCY, P_XCK, P_XCT2 = 15, 16, 17, 18  # cross-coupling (eq. 7.5): scale, y [m], E I_xyz / l^3, T_xyz^2
N_P = 19




# controller parameter vector layout
C_M, C_C, C_K, C_GAIN = 0, 1, 2, 3  # model m, c, k and kf*kd
C_FFMODE, C_NEWTON, C_NSTIFF = 4, 5, 6  # feedforward 0/1/2, newton gain, 0 const / 1 position
C_KP, C_KI, C_KD = 7, 8, 9  # PID gains already in V/m, V/(m s), V s/m
C_VEL, C_L1, C_L2 = 10, 11, 12  # 0 derivative, 1 observer
C_VMAX, C_DACSTEP, C_ENC = 13, 14, 15
C_K0, C_ELP, C_ENP, C_ELN, C_ENN = 16, 17, 18, 19, 20  # law: k_cbpm + k_xyz, errorL/N per side
C_EI, C_LDEN, C_LX2 = 21, 22, 23
C_DELAY, C_LOOKAHEAD = 24, 25
N_C = 26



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
    if p[P_XCS] != 0.0:
        y2, t2 = p[P_XCY] * p[P_XCY], p[P_XCT2]
        # eq. 7.5: the x-force a fixed y displacement adds
        f += p[P_XCS] * p[P_XCK] * 1058400.0 * x * y2 * t2 / ((3 * x * x + 3 * y2 + 175 * t2) * (3 * x * x + 175 * t2))
    return f


@njit(cache=True, inline="always")
def _force(s, u, p):
    """Actuator force [N] for state s and amplifier input u [V] (eq. 2.2, with lag and limit)."""
    i = s[2] if p[P_TAU] > 0.0 else p[P_KD] * u
    lim = p[P_ILIM]
    if i > lim:
        i = lim
    elif i < -lim:
        i = -lim
    return p[P_KF] * i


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
        out[1] = (f - p[P_C] * v - _spring(x, p) - fric) / p[P_M]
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


@njit(cache=True, inline="always")
def _friction_state(s, u, p):
    """Coulomb friction over the next substep (Karnopp): (force [N], stuck).

    Moving: F_c sign(v), held over the substep. At rest: stuck while the other forces stay
    within F_c, else it breaks away opposing their resultant.
    """
    fc = p[P_FRIC]
    if fc == 0.0:
        return 0.0, False
    v = s[1]
    if v != 0.0:
        return (fc if v > 0.0 else -fc), False
    net = _force(s, u, p) - _spring(s[0], p)
    if abs(net) <= fc:
        return net, True
    return (fc if net > 0.0 else -fc), False


@njit(cache=True)
def _rk4_part(s, ua, ub, T, nsub, p, modes, work):
    """Integrate s over a part of duration T whose input ramps linearly from ua to ub.

    work: (5, n) scratch rows k1, k2, k3, k4, tmp.
    """
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    n = s.shape[0]
    h = T / nsub
    for j in range(nsub):
        t0 = j * h
        u0 = ua + (ub - ua) * (t0 / T)
        um = ua + (ub - ua) * ((t0 + 0.5 * h) / T)
        u1 = ua + (ub - ua) * ((t0 + h) / T)
        fr, stuck = _friction_state(s, u0, p)
        v_before = s[1]
        _deriv(s, u0, p, modes, k1, fr, stuck)
        for i in range(n):
            tmp[i] = s[i] + 0.5 * h * k1[i]
        _deriv(tmp, um, p, modes, k2, fr, stuck)
        for i in range(n):
            tmp[i] = s[i] + 0.5 * h * k2[i]
        _deriv(tmp, um, p, modes, k3, fr, stuck)
        for i in range(n):
            tmp[i] = s[i] + h * k3[i]
        _deriv(tmp, u1, p, modes, k4, fr, stuck)
        for i in range(n):
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        # the velocity changed sign within the substep: the stage passed through rest; it stays
        # there (static friction) when the other forces cannot overcome the friction
        if p[P_FRIC] != 0.0 and not stuck and v_before * s[1] < 0.0:
            if abs(_force(s, u1, p) - _spring(s[0], p)) <= p[P_FRIC]:
                s[1] = 0.0


@njit(cache=True, inline="always")
def _acc_lag(x, v, i, u, p, fric, stuck):
    """(dv/dt, di/dt) of the stage without extra modes (scalars, for the fast path)."""
    if p[P_TAU] > 0.0:
        cur = i
        di = (p[P_KD] * u - i) / p[P_TAU]
    else:
        cur = p[P_KD] * u
        di = 0.0
    lim = p[P_ILIM]
    if cur > lim:
        cur = lim
    elif cur < -lim:
        cur = -lim
    if stuck:
        return 0.0, di
    return (p[P_KF] * cur - p[P_C] * v - _spring(x, p) - fric) / p[P_M], di


@njit(cache=True)
def _rk4_part_scalar(s, ua, ub, T, nsub, p):
    """_rk4_part for the state (x, v, i) without modes, with local scalars (several times faster)."""
    x, v, i = s[0], s[1], s[2]
    h = T / nsub
    for j in range(nsub):
        t0 = j * h
        u0 = ua + (ub - ua) * (t0 / T)
        um = ua + (ub - ua) * ((t0 + 0.5 * h) / T)
        u1 = ua + (ub - ua) * ((t0 + h) / T)
        s[0], s[1], s[2] = x, v, i
        fr, stuck = _friction_state(s, u0, p)
        vx1 = 0.0 if stuck else v
        a1, d1 = _acc_lag(x, v, i, u0, p, fr, stuck)
        x2, v2, i2 = x + 0.5 * h * vx1, v + 0.5 * h * a1, i + 0.5 * h * d1
        vx2 = 0.0 if stuck else v2
        a2, d2 = _acc_lag(x2, v2, i2, um, p, fr, stuck)
        x3, v3, i3 = x + 0.5 * h * vx2, v + 0.5 * h * a2, i + 0.5 * h * d2
        vx3 = 0.0 if stuck else v3
        a3, d3 = _acc_lag(x3, v3, i3, um, p, fr, stuck)
        x4, v4, i4 = x + h * vx3, v + h * a3, i + h * d3
        vx4 = 0.0 if stuck else v4
        a4, d4 = _acc_lag(x4, v4, i4, u1, p, fr, stuck)
        v_before = v
        x += h / 6.0 * (vx1 + 2.0 * vx2 + 2.0 * vx3 + vx4)
        v += h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        i += h / 6.0 * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        if p[P_FRIC] != 0.0 and not stuck and v_before * v < 0.0:
            s[0], s[1], s[2] = x, v, i
            if abs(_force(s, u1, p) - _spring(x, p)) <= p[P_FRIC]:
                v = 0.0
    s[0], s[1], s[2] = x, v, i


# fast path: the flags of the stage integrator below. No nnan/ninf: the kernels' finiteness
# checks must keep working. reassoc/contract let LLVM shorten the RK4 stages' dependency chain
# (the integrator is latency-bound); the results differ from strict IEEE order by rounding only.
_FAST = {"nsz", "arcp", "contract", "reassoc"}


@njit(cache=True, inline="always")
def _acc_fast(x, v, g, cm, kp, kn, np_, nn, lden, lx2):
    """dv/dt of the bare stage for a constant force: everything pre-divided by the mass.

    g = F/m, cm = c/m, kp/kn = k/m by side, np_/nn = errorN EI/m by side (eq. 5.3).
    """
    if x >= 0.0:
        k, ne = kp, np_
    else:
        k, ne = kn, nn
    a = g - k * x
    if ne != 0.0:
        a -= _cubic(x, ne, lden, lx2)
    return a - cm * v


@njit(cache=True, fastmath=_FAST)
def _rk4_hold_fast(s, u, T, nsub, p):
    """_rk4_part_scalar for the common plant: no modes, no friction, no lag, no cross-coupling,
    input held constant over the part. Same RK4 (same substeps), with the stages rewritten to
    shorten the dependency chain: x3 = x2 + h^2/4 a1, x4 = x + h v + h^2/2 a2,
    x' = x + h v + h^2/6 (a1 + a2 + a3), which is the classic RK4 update for x' = v.
    """
    lim = p[P_ILIM]
    cur = p[P_KD] * u
    if cur > lim:
        cur = lim
    elif cur < -lim:
        cur = -lim
    im = 1.0 / p[P_M]
    g = p[P_KF] * cur * im
    cm = p[P_C] * im
    kp, kn = p[P_KPOS] * im, p[P_KNEG] * im
    np_, nn = p[P_NPOS] * p[P_EI] * im, p[P_NNEG] * p[P_EI] * im
    lden, lx2 = p[P_LDEN], p[P_LX2]
    x, v = s[0], s[1]
    h = T / nsub
    hh = 0.5 * h
    h6 = h / 6.0
    hh2 = hh * hh
    hhh = h * hh
    hsq6 = h * h / 6.0
    for _ in range(nsub):
        a1 = _acc_fast(x, v, g, cm, kp, kn, np_, nn, lden, lx2)
        x2 = x + hh * v
        v2 = v + hh * a1
        a2 = _acc_fast(x2, v2, g, cm, kp, kn, np_, nn, lden, lx2)
        x3 = x2 + hh2 * a1
        v3 = v + hh * a2
        a3 = _acc_fast(x3, v3, g, cm, kp, kn, np_, nn, lden, lx2)
        xh = x + h * v
        x4 = xh + hhh * a2
        v4 = v + h * a3
        a4 = _acc_fast(x4, v4, g, cm, kp, kn, np_, nn, lden, lx2)
        x = xh + hsq6 * (a1 + a2 + a3)
        v += h6 * (a1 + 2.0 * (a2 + a3) + a4)
    s[0], s[1] = x, v


@njit(cache=True, inline="always")
def _fast_plant(p, modes):
    """True when _rk4_hold_fast applies to this plant (for held inputs)."""
    return modes.shape[0] == 0 and p[P_FRIC] == 0.0 and p[P_TAU] == 0.0 and p[P_XCS] == 0.0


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


@njit(cache=True, inline="always")
def _advance_rk4(s, u, k, frac, foh, Ts, nsub, p, modes, work):
    # (no row views of `work` here: each view costs atomic reference counting, per sample)
    ua1, ub1, ua2, ub2 = _part_inputs(u, k, frac, foh)
    scalar = modes.shape[0] == 0
    fast = _fast_plant(p, modes)
    if frac > 0.0:
        n1 = max(1, int(math.ceil(nsub * frac)))
        if fast and ua1 == ub1:
            _rk4_hold_fast(s, ua1, frac * Ts, n1, p)
        elif scalar:
            _rk4_part_scalar(s, ua1, ub1, frac * Ts, n1, p)
        else:
            _rk4_part(s, ua1, ub1, frac * Ts, n1, p, modes, work)
    n2 = max(1, int(math.ceil(nsub * (1.0 - frac))))
    if fast and ua2 == ub2:
        _rk4_hold_fast(s, ua2, (1.0 - frac) * Ts, n2, p)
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


@njit(cache=True, inline="always")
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


@njit(cache=True)
def _open_loop_kernel(u, s0, Ts, frac, foh, nsub, p, modes, exact, mats, mm):
    N = u.shape[0]
    n = s0.shape[0]
    out = np.empty((N, n))
    force = np.empty(N)
    s = s0.copy()
    work = np.empty((5, n))
    for k in range(N):
        for i in range(n):
            out[k, i] = s[i]
        ua1, ub1, ua2, ub2 = _part_inputs(u, k, frac, foh)
        force[k] = _force(s, ua1 if frac > 0.0 else ua2, p)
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
def _closed_loop_kernel(X, V, A, noise, c, Ts, p, modes, exact, mats, nsub, nd, frac, mm):
    N = X.shape[0]
    nm = max(modes.shape[0], mm.shape[1])  # mm: modes advanced apart from the stage
    n = 3 + 2 * nm
    s = np.zeros(n)
    work = np.empty((5, n))
    d = int(c[C_DELAY])
    look = int(c[C_LOOKAHEAD])
    y_out = np.empty(N)
    xtrue = np.empty(N)
    vtrue = np.empty(N)
    vhat_out = np.empty(N)
    u_out = np.empty(N)
    force = np.empty(N)
    u_amp = np.zeros(N)  # amplifier input for each interval (command after delay + noise)
    u_cmd = np.zeros(N)
    obs = np.zeros(3)  # observer state: x^_k, S_k, e_{k-1}
    y_prev = 0.0
    integ = 0.0
    unstable = -1
    vmax = c[C_VMAX]  # the DAC's range [V]
    res = c[C_ENC]
    dstep = c[C_DACSTEP]
    gain = c[C_GAIN]
    fast = frac == 0.0 and _fast_plant(p, modes)
    for k in range(N):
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
            vh = _observer_step(obs, y, A[k], c[C_L1], c[C_L2], Ts)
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
            _rk4_hold_fast(s, ua, Ts, nsub, p)
        else:
            _advance_rk4(s, u_amp, jj, frac, False, Ts, nsub, p, modes, work)
    return y_out, xtrue, vtrue, vhat_out, u_out, force, unstable


