"""A user's own drive, simulated without nanocal: a carriage on a rail (no spring) with stick-slip
Coulomb friction, stepped exactly (piecewise-exponential velocity, each stop and break-away found
as an event) at 10 kHz, run by a PD loop that applies each command one sample after the encoder
reading it is computed from (a one-sample computation delay). Encoder 1 um, time in ms, ';' as the
separator, one comment line above the header.

    m x'' = kf u - c x' - F_fric,   F_fric = Fc sign(x') while moving; stuck while |kf u| <= Fc

Usage: python make_drive.py '{"seed": 11, "T_total": 20}' identify.csv
(the plant and loop default to those in truth.json; any of them may be given in the JSON).
"""
import json
import sys

import numpy as np

PLANT = {"m": 5.0, "c": 30.0, "kf": 6.0, "Fc": 2.0}
LOOP = {"kp": 3300.0, "kd": 68.0, "dither": 0.25, "u_max": 10.0}
FS, SUB, LSB = 1000.0, 10, 1e-6


def step(x, v, force, m, c, Fc, h):
    """Advance (x, v) by h under a constant input force, exactly (events at v = 0)."""
    tau = m / c
    while h > 0.0:
        if v == 0.0:
            if abs(force) <= Fc:  # stuck: static friction holds the carriage
                return x, 0.0
            s = np.sign(force)
        else:
            s = np.sign(v)
        vinf = (force - s * Fc) / c
        if v != 0.0 and np.sign(vinf) != s:  # decelerating towards a stop: when is v = 0?
            t_stop = tau * np.log((v - vinf) / (-vinf))
            if t_stop < h:
                x += vinf * t_stop + (v - vinf) * tau * (1.0 - np.exp(-t_stop / tau))
                v, h = 0.0, h - t_stop
                continue
        if v == 0.0 and np.sign(vinf) != s:  # cannot break away
            return x, 0.0
        e = np.exp(-h / tau)
        x += vinf * h + (v - vinf) * tau * (1.0 - e)
        v = vinf + (v - vinf) * e
        return x, v
    return x, v


def reference(n, rng):
    """Trapezoidal-velocity moves between random targets in [-30, 30] mm, with dwells."""
    r = np.zeros(n)
    k, pos = int(0.4 * FS), 0.0
    while k < n:
        tgt = rng.uniform(-0.03, 0.03)
        vmax, acc = rng.uniform(0.04, 0.12), rng.uniform(0.5, 1.5)
        d = tgt - pos
        ta = vmax / acc
        if abs(d) < vmax * ta:  # triangular profile
            ta = np.sqrt(abs(d) / acc)
            vmax = acc * ta
        tc = max(abs(d) / vmax - ta, 0.0)
        T = 2 * ta + tc
        t = np.arange(int(np.ceil(T * FS))) / FS
        s = np.where(t < ta, 0.5 * acc * t ** 2,
                     np.where(t < ta + tc, 0.5 * acc * ta ** 2 + vmax * (t - ta),
                              abs(d) - 0.5 * acc * np.clip(T - t, 0, None) ** 2))
        seg = pos + np.sign(d) * np.minimum(s, abs(d))
        m = min(seg.size, n - k)
        r[k:k + m] = seg[:m]
        r[k + m:] = tgt
        pos = tgt
        k += seg.size + int(rng.uniform(0.2, 0.8) * FS)
    return r


def run(T_total, seed, **over):
    p = {**PLANT, **LOOP, **over}
    rng = np.random.default_rng(seed)
    n = int(round(T_total * FS))
    T = 1.0 / FS
    r = reference(n, rng)
    # dither: white noise through a first-order low-pass at 50 Hz, scaled to `dither` V rms
    a = np.exp(-2 * np.pi * 50 * T)
    w = rng.normal(0, 1, n)
    d = np.zeros(n)
    for i in range(1, n):
        d[i] = a * d[i - 1] + (1 - a) * w[i]
    d *= p["dither"] / np.std(d)
    x = v = 0.0
    y_prev, u_next = 0.0, 0.0
    Y, U = np.zeros(n), np.zeros(n)
    for i in range(n):
        y = np.round(x / LSB) * LSB  # the encoder at the sample instant
        Y[i] = y
        u = u_next  # the command computed at the previous sample is applied now
        U[i] = u
        u_next = float(np.clip(p["kp"] * (r[i] - y) - p["kd"] * (y - y_prev) / T + d[i], -p["u_max"], p["u_max"]))
        y_prev = y
        for _ in range(SUB):
            x, v = step(x, v, p["kf"] * u, p["m"], p["c"], p["Fc"], T / SUB)
    return np.arange(n) * 1e3 / FS, r, Y, U


def write(path, t_ms, r, y, u, seed):
    with open(path, "w") as f:
        f.write(f"# drive 2 of our lab, PD loop, encoder 1 um, seed {seed}\n")
        f.write("time_ms;reference_m;position_m;voltage_V\n")
        for row in zip(t_ms, r, y, u):
            f.write("%.0f;%.9g;%.9g;%.9g\n" % row)


if __name__ == "__main__":
    args = json.loads(sys.argv[1])
    write(sys.argv[2], *run(**args), args["seed"])
