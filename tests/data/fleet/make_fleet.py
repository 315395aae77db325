"""A fleet of flexure stages for `nanocal batch` (not nanocal's code): one sub-folder a stage, each with an
open-loop PRBS for identification (`identify.csv`) and a second open-loop record (`measured.csv`) for the
diagnosis, and `truth.json` beside them.

Plant of each stage (its own RK4, 20 sub-steps per sample, 1 kHz):
    m x'' + c x' + k x + Fc tanh(x'/v0) - k_e (x_e - x) - c_e (x_e' - x') = kf kd (v + n)
    m_e x_e'' = k_e (x - x_e) + c_e (x' - x_e')            (a loose end mass; m_e = 0: none)
with n white amplifier noise held over a sample; the encoder reads x (+ white noise, then 5 nm steps);
v is the 16-bit DAC's output over +-10 V, held over [t_k, t_k + 1 ms). A production spread of m, c, k
(normal, 2 %, 8 %, 5 %) around m 2.0 kg, c 40 N s/m, k 2.0e5 N/m, the thesis's kf 35.14 N/A and kd 1 A/V.
Defects: `loose_end_mass` (m_e 0.08 kg at 95 Hz, damping ratio 0.03), `friction` (Fc 0.8 N, v0 1e-5 m/s),
`crashed_logger` (measured.csv cut in the middle of a line after 1.3 s).

    python make_fleet.py OUT_FOLDER N_STAGES [SEED [I=DEFECT ...]]   (default: the last three stages defective)
"""
import json
import math
import sys
from pathlib import Path

import numpy as np

BASE = {"m_kg": 2.0, "c_Ns_per_m": 40.0, "k_N_per_m": 2.0e5, "kf_N_per_A": 35.14, "kd_A_per_V": 1.0,
        "amplifier_noise_V_rms": 4.5e-5, "encoder_noise_m_rms": 3e-9, "encoder_step_m": 5e-9,
        "dac_bits": 16, "dac_range_V": 10.0, "fs_Hz": 1000.0, "substeps": 20}
SPREAD = {"m_kg": 0.02, "c_Ns_per_m": 0.08, "k_N_per_m": 0.05}
DEFECTS = {"loose_end_mass": {"end_mass_kg": 0.08, "end_frequency_hz": 95.0, "end_damping_ratio": 0.03},
           "friction": {"coulomb_force_N": 0.8, "smoothing_velocity_m_per_s": 1e-5}}


def deriv(s, F, t):
    x, v, xe, ve = s
    fe = 0.0
    dve = 0.0
    if t.get("end_mass_kg", 0.0) > 0:
        me = t["end_mass_kg"]
        we = 2 * math.pi * t["end_frequency_hz"]
        ke, ce = me * we * we, 2 * t["end_damping_ratio"] * me * we
        fe = ke * (xe - x) + ce * (ve - v)
        dve = -fe / me
    fr = t.get("coulomb_force_N", 0.0) * math.tanh(v / t.get("smoothing_velocity_m_per_s", 1.0))
    a = (F - t["c_Ns_per_m"] * v - t["k_N_per_m"] * x - fr + fe) / t["m_kg"]
    return np.array([v, a, ve, dve])


def dac(v, t):
    step = 2 * t["dac_range_V"] / 2 ** t["dac_bits"]
    return float(np.clip(np.round(v / step) * step, -t["dac_range_V"], t["dac_range_V"]))


def open_loop(u, t, seed):
    rng = np.random.default_rng(seed)
    s = np.zeros(4)
    h = 1 / t["fs_Hz"] / t["substeps"]
    y, vv = np.zeros(u.size), np.zeros(u.size)
    for k in range(u.size):
        yk = s[0] + rng.normal(0, t["encoder_noise_m_rms"])
        y[k] = np.round(yk / t["encoder_step_m"]) * t["encoder_step_m"]
        vv[k] = dac(u[k], t)
        F = t["kf_N_per_A"] * t["kd_A_per_V"] * (vv[k] + rng.normal(0, t["amplifier_noise_V_rms"]))
        for _ in range(t["substeps"]):
            k1 = deriv(s, F, t)
            k2 = deriv(s + h / 2 * k1, F, t)
            k3 = deriv(s + h / 2 * k2, F, t)
            k4 = deriv(s + h * k3, F, t)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return {"time_s": np.arange(u.size) / t["fs_Hz"], "voltage_V": vv, "position_m": y}


def prbs(order_taps=(9, 5), bit=2, level=0.6, periods=2, seed_state=1):
    n, tap = order_taps
    reg = [(seed_state >> i) & 1 or 1 for i in range(n)]
    bits = []
    for _ in range(2 ** n - 1):
        bits.append(reg[-1])
        reg = [reg[n - 1] ^ reg[tap - 1]] + reg[:-1]
    return np.tile(np.repeat(level * (2 * np.array(bits) - 1.0), bit), periods)


def multisine(seed, duration_s=3.0, fs=1000.0, level=0.5):  # random-phase, 1-200 Hz, crest-limited
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * fs)) / fs
    f = np.arange(1.0, 200.0, 1.0 / duration_s * 3)
    u = np.sum(np.sin(2 * math.pi * f[:, None] * t[None, :] + rng.uniform(0, 2 * math.pi, f.size)[:, None]), axis=0)
    return level * u / np.max(np.abs(u))


def write(path, cols, cut_after_s=None):
    names = list(cols)
    arr = np.column_stack([cols[c] for c in names])
    lines = [",".join(names)] + [",".join(f"{x:.10g}" for x in row) for row in arr]
    text = "\n".join(lines) + "\n"
    if cut_after_s is not None:  # a logger that crashed in the middle of writing a line
        keep = int(cut_after_s * BASE["fs_Hz"]) + 1
        text = "\n".join(lines[:keep]) + "\n" + lines[keep][: len(lines[keep]) // 2]
    Path(path).write_text(text)


def stage_truth(rng, defect):
    t = dict(BASE)
    for k, s in SPREAD.items():
        t[k] = float(BASE[k] * (1 + s * rng.standard_normal()))
    if defect in DEFECTS:
        t.update(DEFECTS[defect])
    t["defect"] = defect
    return t


def make(out: Path, n: int, seed: int = 7, defects: dict | None = None) -> None:
    """``defects``: stage number (1-based) -> defect name; default: the last three stages get one each."""
    rng = np.random.default_rng(seed)
    defects = defects if defects is not None else {n - 2: "loose_end_mass", n - 1: "friction", n: "crashed_logger"}
    for i in range(1, n + 1):
        t = stage_truth(rng, defects.get(i))
        d = out / f"stage_{i:02d}"
        d.mkdir(parents=True, exist_ok=True)
        write(d / "identify.csv", open_loop(prbs(), t, 100 + i))
        write(d / "measured.csv", open_loop(multisine(200 + i), t, 300 + i),
              cut_after_s=1.3 if t["defect"] == "crashed_logger" else None)
        (d / "truth.json").write_text(json.dumps(t, indent=1) + "\n")


if __name__ == "__main__":
    chosen = {int(a.split("=")[0]): a.split("=")[1] for a in sys.argv[4:]} or None
    make(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 7, chosen)
