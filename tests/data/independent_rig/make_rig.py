"""An independent rig simulator (not nanocal's code): a `nanocal calibrate --data` folder of a flexure
stage whose truth nanocal did not choose, written from the thesis's equations alone.

Plant (eq. 5.3 per direction, eq. 2.2, the CONTRACT's modal-sum resonance):
    m x'' + c x' + F_el(x) = F,   F = kf kd (v + n),  n white (amplifier noise, held over a sample)
    F_el(x) = (k_cbpm + k_xyz + errorL_s) x + errorN_s E I x^3 / (L^5/d + L^3 x^2 / 700),  s = sign(x)
    q'' + 2 zeta w q' + w^2 q = weight F / m,   encoder y = x + q (+ white noise, then 5 nm steps)
with k_cbpm = 48 E I / L^3 (eq. 3.9), I = w T^3 / 12, d = 12 / (T/L)^2 (App. A), k_xyz = 24 * 12 E I_b / l^3
(eq. 3.17). v is the DAC's output (16 bits over +-10 V), held over [t_k, t_k + 1 ms) and recorded as
voltage_V[k]; position_m[k] is read at t_k, before v[k] acts. Own RK4, 20 sub-steps per sample.

Closed-loop steps: an s-curve (quintic) reference of 0.1 s from 0.1 s on, held to 1.5 s; the loop is its
own (a PID on the encoder with a feedforward from the theoretical law, errorN 2.88, and guessed m, c),
not the thesis's controller; voltage_V is what the DAC applied.

    python make_rig.py OUT_FOLDER        (writes prbs.csv, chirp.csv, wide.csv, steps/step_*mm.csv, truth.json)
"""
import json
import math
import sys
from pathlib import Path

import numpy as np

TRUTH = {
    "m_kg": 2.1, "c_Ns_per_m": 60.0, "kf_N_per_A": 35.14, "kd_A_per_V": 1.0,
    "errorL_positive_N_per_m": 30000.0, "errorN_positive": 1.9,
    "errorL_negative_N_per_m": 19000.0, "errorN_negative": 1.35,
    "resonance": {"frequency_hz": 150.0, "damping_ratio": 0.025, "weight": 0.025},
    "flexure": {"E_Pa": 69e9, "sheet_width_m": 0.040, "sheet_thickness_m": 0.001, "sheet_length_m": 0.050,
                "beam_width_m": 0.001, "beam_thickness_m": 0.001, "beam_length_m": 0.050},
    "amplifier_noise_V_rms": 4.5e-5, "encoder_noise_m_rms": 3e-9, "encoder_step_m": 5e-9,
    "dac_bits": 16, "dac_range_V": 10.0, "fs_Hz": 1000.0, "substeps": 20,
}


def flexure(t=TRUTH):
    f = t["flexure"]
    E, w, T, L = f["E_Pa"], f["sheet_width_m"], f["sheet_thickness_m"], f["sheet_length_m"]
    I = w * T**3 / 12
    EI = E * I
    k_cbpm = 48 * EI / L**3
    Ib = f["beam_width_m"] * f["beam_thickness_m"] ** 3 / 12
    k_xyz = 24 * 12 * E * Ib / f["beam_length_m"] ** 3
    d = 12 / (T / L) ** 2
    return k_cbpm + k_xyz, EI, L**5 / d, L**3 / 700


K0, EI, DEN0, DEN2 = flexure()


def spring(x, t=TRUTH):
    s = "positive" if x >= 0 else "negative"
    return (K0 + t[f"errorL_{s}_N_per_m"]) * x + t[f"errorN_{s}"] * EI * x**3 / (DEN0 + DEN2 * x * x)


def deriv(s, F, t=TRUTH):
    x, v, q, qd = s
    m, c = t["m_kg"], t["c_Ns_per_m"]
    r = t["resonance"]
    w = 2 * math.pi * r["frequency_hz"]
    return np.array([v, (F - c * v - spring(x)) / m, qd, r["weight"] * F / m - 2 * r["damping_ratio"] * w * qd - w * w * q])


def dac(v, t=TRUTH):
    step = 2 * t["dac_range_V"] / 2 ** t["dac_bits"]
    return float(np.clip(np.round(v / step) * step, -t["dac_range_V"], t["dac_range_V"]))


class Plant:
    def __init__(self, rng, t=TRUTH):
        self.s = np.zeros(4)
        self.rng, self.t = rng, t
        self.h = 1 / t["fs_Hz"] / t["substeps"]

    def read(self):
        t = self.t
        y = self.s[0] + self.s[2] + self.rng.normal(0, t["encoder_noise_m_rms"])
        return float(np.round(y / t["encoder_step_m"]) * t["encoder_step_m"])

    def hold(self, v):
        t = self.t
        F = t["kf_N_per_A"] * t["kd_A_per_V"] * (v + self.rng.normal(0, t["amplifier_noise_V_rms"]))
        h, s = self.h, self.s
        for _ in range(t["substeps"]):
            k1 = deriv(s, F)
            k2 = deriv(s + h / 2 * k1, F)
            k3 = deriv(s + h / 2 * k2, F)
            k4 = deriv(s + h * k3, F)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.s = s


def open_loop(u, seed):
    rng = np.random.default_rng(seed)
    p = Plant(rng)
    y, v = np.zeros(u.size), np.zeros(u.size)
    for k in range(u.size):
        y[k] = p.read()
        v[k] = dac(u[k])
        p.hold(v[k])
    return {"time_s": np.arange(u.size) / TRUTH["fs_Hz"], "voltage_V": v, "position_m": y}


def prbs(seed):  # a maximum-length sequence of order 10 (taps 10, 7), bit 2 ms, +-0.1 V, two periods
    reg = [1] * 10
    bits = []
    for _ in range(2 ** 10 - 1):
        bits.append(reg[-1])
        reg = [reg[9] ^ reg[6]] + reg[:-1]
    u = np.repeat(0.1 * (2 * np.array(bits) - 1.0), 2)
    return np.tile(u, 2)


def chirp():  # 1 -> 200 Hz at 50 Hz/s, 0.05 V
    t = np.arange(int(199 / 50 * TRUTH["fs_Hz"])) / TRUTH["fs_Hz"]
    return 0.05 * np.sin(2 * math.pi * (1.0 * t + 0.5 * 50 * t * t))


def wide(seed, duration_s=12.0):  # slow noise (< 4 Hz) to about +-1.1 mm, and a little band noise
    rng = np.random.default_rng(seed)
    n = int(duration_s * TRUTH["fs_Hz"])
    spec = np.fft.rfft(rng.normal(size=n))
    f = np.fft.rfftfreq(n, 1 / TRUTH["fs_Hz"])
    slow = np.fft.irfft(spec * ((f > 0.2) & (f < 4.0)), n)
    band = np.fft.irfft(np.fft.rfft(rng.normal(size=n)) * ((f > 20) & (f < 150)), n)
    env = np.minimum(1.0, np.arange(n) / 500.0) * np.minimum(1.0, (n - np.arange(n)) / 500.0)
    return env * (4.0 * slow / np.max(np.abs(slow)) + 0.05 * band / np.std(band))


def step(target_m, seed, rise_s=0.1, start_s=0.1, duration_s=1.5):
    fs = TRUTH["fs_Hz"]
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    s = np.clip((t - start_s) / rise_s, 0, 1)
    ref = target_m * (10 * s**3 - 15 * s**4 + 6 * s**5)
    dref = np.gradient(ref, 1 / fs)
    ddref = np.gradient(dref, 1 / fs)
    kf = TRUTH["kf_N_per_A"] * TRUTH["kd_A_per_V"]
    m_guess, c_guess = 2.47, 75.0  # the loop's own guesses (not the truth)

    def ff(r):  # the theoretical law (errorL 0, errorN 2.88, eq. 3.18)
        return (K0 * r + 2.88 * EI * r**3 / (DEN0 + DEN2 * r * r)) / kf

    kp, ki, kdv = 400.0, 4.0e4, 0.3  # V/m, V/(m s), V s/m
    rng = np.random.default_rng(seed)
    p = Plant(rng)
    y, v = np.zeros(n), np.zeros(n)
    integ, y_prev = 0.0, 0.0
    for k in range(n):
        y[k] = p.read()
        e = ref[k] - y[k]
        integ += e / fs
        u = ff(ref[k]) + (m_guess * ddref[k] + c_guess * dref[k]) / kf + kp * e + ki * integ - kdv * (y[k] - y_prev) * fs
        y_prev = y[k]
        v[k] = dac(u)
        p.hold(v[k])
    return {"time_s": t, "reference_m": ref, "position_m": y, "voltage_V": v}


TARGETS_MM = (0.1, -0.1, 0.5, -0.5, 0.8, -0.8, 1.0, -1.0)


def write(path, cols):
    names = list(cols)
    arr = np.column_stack([cols[c] for c in names])
    np.savetxt(path, arr, delimiter=",", header=",".join(names), comments="", fmt="%.10g")


if __name__ == "__main__":
    out = Path(sys.argv[1])
    (out / "steps").mkdir(parents=True, exist_ok=True)
    write(out / "prbs.csv", open_loop(prbs(1), 11))
    write(out / "chirp.csv", open_loop(chirp(), 12))
    write(out / "wide.csv", open_loop(wide(13), 14))
    for j, tmm in enumerate(TARGETS_MM):
        write(out / "steps" / f"step_{tmm:+g}mm.csv", step(tmm * 1e-3, 20 + j))
    (out / "truth.json").write_text(json.dumps(dict(TRUTH, k0_N_per_m=K0), indent=1) + "\n")
