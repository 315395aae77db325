"""Efficiency of `nanocal identify`: the spread of the estimates against the Cramér-Rao bound.

One PRBS experiment on the thesis's identified plant (eq. 6.4) is repeated with 100 realisations
of additive white Gaussian output noise (no quantisation, so that the output-error model is the
true noise model and the bound is exact). The Cramér-Rao bound is the inverse Fisher information
sigma^2 (J^T J)^-1 with J = d yhat / d(b0, a1, a0) at the truth and the known noise sigma.
Printed: empirical standard deviation / sqrt(CRB) per coefficient (goal <= 1.2; the empirical
std of 100 samples is itself uncertain by about 7 %), the mean reported standard deviation
against the bound, the bias in units of the bound, and the time of one fit and one full
`identify` (with its report) on 300 000 samples.

Run:  python benchmarks/identify_crb.py [n_realisations]
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nanocal import records as data
from nanocal.analysis import identify as idf
from nanocal.commands import identify as identify_command
from nanocal.model import default_model
from nanocal.signals import prbs
from nanocal.sim.plant import simulate_open_loop

FS = 1000.0
SIGMA = 10e-9  # white output noise [m]
LIN = dict(mass_kg=2.4746, damping_Ns_per_m=75.35, stiffness_N_per_m=138457.0)


def main() -> int:
    n_real = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    model = default_model().replace(spring="linear").with_linear(**LIN)
    gain = model.linear.gain_N_per_V
    truth = np.array([gain / LIN["mass_kg"], LIN["damping_Ns_per_m"] / LIN["mass_kg"],
                      LIN["stiffness_N_per_m"] / LIN["mass_kg"]])
    u = prbs(10, 0.002, 0.02, FS, periods=5, seed=1).signal
    y0 = simulate_open_loop(model, u, ideal=True).position_m

    # Fisher information at the truth
    X = idf._unit_columns(np.ascontiguousarray(u, dtype=float), truth[1], truth[2], FS, "zoh", True)
    g, dg = X[:, 0], X[:, 1:]
    J = np.stack([g, truth[0] * dg[:, 0], truth[0] * dg[:, 1]], axis=1)
    crb = SIGMA**2 * np.linalg.inv(J.T @ J)
    crb_std = np.sqrt(np.diag(crb))

    rng = np.random.default_rng(2024)
    est, rep = [], []
    t0 = time.perf_counter()
    for _ in range(n_real):
        f = idf.fit_second_order(u, y0 + SIGMA * rng.standard_normal(u.size), FS)
        est.append([f.b0, f.a1, f.a0])
        rep.append([f.std[k] for k in ("b0", "a1", "a0")])
    t_fits = time.perf_counter() - t0
    est, rep = np.array(est), np.array(rep)
    emp = est.std(axis=0, ddof=1)
    print(f"{n_real} realisations of a {u.size}-sample PRBS record, white output noise {SIGMA * 1e9:g} nm "
          f"({t_fits / n_real * 1e3:.0f} ms per fit)")
    print(f"{'':4s} {'truth':>12s} {'sqrt(CRB)':>11s} {'emp. std':>11s} {'emp/CRB':>8s} {'reported/CRB':>13s} "
          f"{'bias/CRB':>9s}")
    for i, name in enumerate(("b0", "a1", "a0")):
        print(f"{name:4s} {truth[i]:12.6g} {crb_std[i]:11.4g} {emp[i]:11.4g} {emp[i] / crb_std[i]:8.3f} "
              f"{rep[:, i].mean() / crb_std[i]:13.3f} {(est[:, i].mean() - truth[i]) / crb_std[i]:9.3f}")

    # one identify on 300 000 samples (5 min at 1 kHz) with the rig's noise
    ul = prbs(12, 0.002, 0.02, FS, periods=37, seed=3).signal[:300_000]
    sim = simulate_open_loop(model, ul, seed=4)
    idf.fit_second_order(ul[:2000], sim.position_m[:2000], FS)  # warm-up (numba cache load)
    t0 = time.perf_counter()
    f = idf.fit_second_order(sim.voltage_V, sim.position_m, FS)
    t_fit = time.perf_counter() - t0
    print(f"fit_second_order on {ul.size} samples: {t_fit:.3f} s ({f.n_iterations} evaluations, "
          f"fit {f.fit_percent:.2f} %)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.csv"
        data.write_record(path, {"time_s": sim.time_s, "voltage_V": sim.voltage_V, "position_m": sim.position_m})
        t0 = time.perf_counter()
        identify_command.run(working=path, validation=None, keep_stiffness=False, out=None, intersample="zoh",
                             generic=False, mat_columns=None, model_file=None, report_dir=Path(tmp) / "rep",
                             argv=["benchmark"])
        t_cmd = time.perf_counter() - t0
    print(f"the identify command on {ul.size} samples (read CSV, fit, residual test, figures, report): {t_cmd:.2f} s")
    ok = bool(np.all(emp / crb_std <= 1.2))
    print("goal emp/CRB <= 1.2:", "met" if ok else "NOT met")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
