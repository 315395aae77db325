"""A second independent rig simulator (not nanocal's code): a `nanocal calibrate --data` folder of a
flexure stage whose truth nanocal did not choose, written from the thesis's equations alone, with
other records than tests/data/independent_rig (issue 34's recipe): small open-loop records, a long wide
record whose amplitude ramps up, steps to other targets from another controller, no extra mode, no
closed-loop chirp.

Plant (eq. 5.3 per direction, eq. 2.2):
    m x'' + c x' + F_el(x) = F,   F = kf kd (v + n),  n white (amplifier noise, held over a sample)
    F_el(x) = (k_cbpm + k_xyz + errorL_s) x + errorN_s E I x^3 / (L^5/d + L^3 x^2 / 700),  s = sign(x)
    encoder y = x (+ white noise, then quantised to the encoder's step)
with k_cbpm = 48 E I / L^3 (eq. 3.9), I = w T^3 / 12, d = 12 / (T/L)^2 (App. A), k_xyz = 24 * 12 E I_b / l^3
(eq. 3.17). v is the DAC's output (18 bits over +-10 V), held over [t_k, t_k + 1 ms) and recorded as
voltage_V[k]; position_m[k] is read at t_k, before v[k] acts. Own RK4, 16 sub-steps per sample.

Records:
- prbs.csv.gz: 20 s of an m-sequence (order 11, bit 3 ms) of about 5 um (static) amplitude;
- chirp.csv.gz: 30 s, 1 -> 150 Hz linear sweep, the same static amplitude;
- wide.csv.gz: 60 s of slow noise (0.3-5 Hz) whose amplitude ramps linearly from 0 to about 0.9 mm, the
  voltage a static inverse of the truth's spring (so the motion follows the ramp), and a little band
  noise (15-120 Hz);
- steps/step_{+-0.1,+-0.25,+-0.6,+-1}mm.csv.gz: closed-loop steps with a cosine (not quintic) reference
  of 60 ms from 0.2 s, 2 s long, from a loop unlike the first folder's: a PI with a derivative on a
  filtered position, computed from the previous sample (one-sample computation delay), a feedforward
  from a linear spring guess (no force law) and no m, c feedforward; voltage_V is what the DAC applied.

    python make_rig.py OUT_FOLDER        (writes the records above and truth.json)
"""
import gzip
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

TRUTH = {
    "m_kg": 1.824, "c_Ns_per_m": 22.353, "kf_N_per_A": 35.14, "kd_A_per_V": 1.0,
    "errorL_positive_N_per_m": 25432.0, "errorN_positive": 1.6,
    "errorL_negative_N_per_m": 21900.0, "errorN_negative": 1.18,
    "resonance": None,
    "flexure": {"E_Pa": 69e9, "sheet_width_m": 0.040, "sheet_thickness_m": 0.001, "sheet_length_m": 0.050,
                "beam_width_m": 0.001, "beam_thickness_m": 0.001, "beam_length_m": 0.050},
    "amplifier_noise_V_rms": 3e-5, "encoder_noise_m_rms": 1.5e-9, "encoder_step_m": 2e-9,
    "dac_bits": 18, "dac_range_V": 10.0, "fs_Hz": 1000.0, "substeps": 16,
}


def flexure(t=TRUTH):
    f = t["flexure"]
    E, w, T, L = f["E_Pa"], f["sheet_width_m"], f["sheet_thickness_m"], f["sheet_length_m"]
    EI = E * w * T**3 / 12
    k_cbpm = 48 * EI / L**3
    Ib = f["beam_width_m"] * f["beam_thickness_m"] ** 3 / 12
    k_xyz = 24 * 12 * E * Ib / f["beam_length_m"] ** 3
    d = 12 / (T / L) ** 2
    return k_cbpm + k_xyz, EI, L**5 / d, L**3 / 700


K0, EI, DEN0, DEN2 = flexure()
KF = TRUTH["kf_N_per_A"] * TRUTH["kd_A_per_V"]


def spring(x, t=TRUTH):
    s = "positive" if x >= 0 else "negative"
    return (K0 + t[f"errorL_{s}_N_per_m"]) * x + t[f"errorN_{s}"] * EI * x**3 / (DEN0 + DEN2 * x * x)


def dac(v, t=TRUTH):
    step = 2 * t["dac_range_V"] / 2 ** t["dac_bits"]
    return float(min(max(round(v / step) * step, -t["dac_range_V"]), t["dac_range_V"]))


class Plant:
    def __init__(self, rng, t=TRUTH):
        self.x, self.v = 0.0, 0.0
        self.rng, self.t = rng, t
        self.h = 1 / t["fs_Hz"] / t["substeps"]

    def read(self):
        t = self.t
        y = self.x + self.rng.normal(0, t["encoder_noise_m_rms"])
        return float(np.round(y / t["encoder_step_m"]) * t["encoder_step_m"])

    def hold(self, u):
        t = self.t
        F = KF * (u + self.rng.normal(0, t["amplifier_noise_V_rms"]))
        m, c, h = t["m_kg"], t["c_Ns_per_m"], self.h

        def acc(x, v):
            return (F - c * v - spring(x)) / m

        x, v = self.x, self.v
        for _ in range(t["substeps"]):
            a1 = acc(x, v)
            x2, v2 = x + h / 2 * v, v + h / 2 * a1
            a2 = acc(x2, v2)
            x3, v3 = x + h / 2 * v2, v + h / 2 * a2
            a3 = acc(x3, v3)
            x4, v4 = x + h * v3, v + h * a3
            a4 = acc(x4, v4)
            x, v = x + h / 6 * (v + 2 * v2 + 2 * v3 + v4), v + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        self.x, self.v = x, v


def open_loop(u, seed):
    p = Plant(np.random.default_rng(seed))
    y, v = np.zeros(u.size), np.zeros(u.size)
    for k in range(u.size):
        y[k] = p.read()
        v[k] = dac(u[k])
        p.hold(v[k])
    return {"time_s": np.arange(u.size) / TRUTH["fs_Hz"], "voltage_V": v, "position_m": y}


K_SMALL = K0 + 0.5 * (TRUTH["errorL_positive_N_per_m"] + TRUTH["errorL_negative_N_per_m"])
U_5UM = 5e-6 * K_SMALL / KF  # the voltage that holds about 5 um


def prbs():  # m-sequence of order 11 (taps 11, 9), bit 3 ms, 20 s
    reg = [1] * 11
    bits = []
    for _ in range(2 ** 11 - 1):
        bits.append(reg[-1])
        reg = [reg[10] ^ reg[8]] + reg[:-1]
    u = np.repeat(U_5UM * (2 * np.array(bits) - 1.0), 3)
    n = int(20 * TRUTH["fs_Hz"])
    return np.tile(u, n // u.size + 1)[:n]


def chirp():  # 1 -> 150 Hz linear over 30 s
    n = int(30 * TRUTH["fs_Hz"])
    t = np.arange(n) / TRUTH["fs_Hz"]
    rate = (150.0 - 1.0) / 30.0
    return U_5UM * np.sin(2 * math.pi * (1.0 * t + 0.5 * rate * t * t))


def wide(seed, duration_s=60.0, peak_m=0.9e-3):
    rng = np.random.default_rng(seed)
    fs = TRUTH["fs_Hz"]
    n = int(duration_s * fs)
    f = np.fft.rfftfreq(n, 1 / fs)
    slow = np.fft.irfft(np.fft.rfft(rng.normal(size=n)) * ((f > 0.3) & (f < 5.0)), n)
    band = np.fft.irfft(np.fft.rfft(rng.normal(size=n)) * ((f > 15) & (f < 120)), n)
    ramp = np.arange(n) / (n - 1)
    ramp *= np.minimum(1.0, (n - np.arange(n)) / 300.0)  # back to rest at the end
    x_wanted = peak_m * ramp * slow / np.max(np.abs(ramp * slow))
    u = np.array([spring(x) for x in x_wanted]) / KF
    return u + 0.02 * np.std(u) * band / np.std(band)


def step(target_m, seed, rise_s=0.06, start_s=0.2, duration_s=2.0):
    fs = TRUTH["fs_Hz"]
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    s = np.clip((t - start_s) / rise_s, 0, 1)
    ref = target_m * 0.5 * (1 - np.cos(math.pi * s))
    k_guess = 1.2e5  # the loop's own linear guess of the spring [N/m] (no force law)
    kp, ki, kdv, tau = 600.0, 6.0e4, 3.0, 0.001  # V/m, V/(m s), V s/m, derivative filter [s]
    p = Plant(np.random.default_rng(seed))
    y, v = np.zeros(n), np.zeros(n)
    integ, yf, yf_prev, u_next = 0.0, 0.0, 0.0, 0.0
    a = (1 / fs) / (tau + 1 / fs)
    for k in range(n):
        y[k] = p.read()
        v[k] = dac(u_next)  # computed from the previous sample (one-sample delay)
        p.hold(v[k])
        e = ref[min(k + 1, n - 1)] - y[k]
        integ += e / fs
        yf = yf + a * (y[k] - yf)
        u_next = k_guess * ref[min(k + 1, n - 1)] / KF + kp * e + ki * integ - kdv * (yf - yf_prev) * fs
        yf_prev = yf
    return {"time_s": t, "reference_m": ref, "position_m": y, "voltage_V": v}


TARGETS_MM = (0.1, -0.1, 0.25, -0.25, 0.6, -0.6, 1.0, -1.0)


def write(path, cols):
    names = list(cols)
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack([cols[c] for c in names]), delimiter=",", header=",".join(names),
               comments="", fmt="%.10g")
    with open(path, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, filename="") as f:
        f.write(buf.getvalue().encode())


if __name__ == "__main__":
    out = Path(sys.argv[1])
    (out / "steps").mkdir(parents=True, exist_ok=True)
    write(out / "prbs.csv.gz", open_loop(prbs(), 31))
    write(out / "chirp.csv.gz", open_loop(chirp(), 32))
    write(out / "wide.csv.gz", open_loop(wide(33), 34))
    for j, tmm in enumerate(TARGETS_MM):
        write(out / "steps" / f"step_{tmm:+g}mm.csv.gz", step(tmm * 1e-3, 40 + j))
    (out / "truth.json").write_text(json.dumps(dict(TRUTH, k0_N_per_m=K0), indent=1) + "\n")
