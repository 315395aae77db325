"""`nanocal range`: the motion range [m] (stress and actuator limits) and the flexure's figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands._common import command, model_input
from nanocal.model import StageModel


@command()
def run(*, law: str, model_file: Path | None, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False) -> dict:
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW
    from nanocal.report.run import Run

    model, inputs = model_input(model_file)
    run = Run("range", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
              options={"law": law}, no_report=no_report)
    with run:
        results = flexure.range_report(model, law)
        used = THEORETICAL_LAW if law == "theoretical" else model.force_law
        _range_figures(run, model, used, results)
        run.add_table(
            "Ranges",
            ["quantity", "positive [mm]", "negative [mm]"],
            [
                ["stress limit (eq. 3.14)", results["mechanical_range_m"] * 1e3, -results["mechanical_range_m"] * 1e3],
                ["safe range (30 % safety)", results["safe_range_m"] * 1e3, -results["safe_range_m"] * 1e3],
                ["continuous force 133.8 N", results["actuator_range_m"]["continuous"]["positive"] * 1e3,
                 results["actuator_range_m"]["continuous"]["negative"] * 1e3],
                ["peak force 445 N", results["actuator_range_m"]["peak"]["positive"] * 1e3,
                 results["actuator_range_m"]["peak"]["negative"] * 1e3],
            ],
        )
        run.add_table(
            "Encoder frequency limit (eq. 6.1, f = v_max / (4 dx))",
            ["sine amplitude", "frequency limit [Hz]"],
            [[k, v] for k, v in results["encoder_frequency_limit_Hz"].items()],
        )
        run.add_text(
            "Other figures",
            f"natural frequency of the linear model (eq. 3.4): {results['natural_frequency_Hz']:.4g} Hz; "
            f"cross-coupling force increase (eq. 7.5) at X = 1 mm, Y = 2 mm: "
            f"{results['cross_coupling_force_N_at_x1mm_y2mm']:.4g} N (Table 7.1 measured 2.74 N).",
        )
        run.results = results
        run.finish()
    results = dict(results, report=run.report)
    return results


def _range_figures(run, model: StageModel, law, results: dict) -> None:
    from nanocal import flexure
    from nanocal.model import THEORETICAL_LAW
    from nanocal.plotting import new_figure

    fx = model.flexure
    x = np.linspace(-2.2e-3, 2.2e-3, 801)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.plot(x * 1e3, flexure.elastic_force(x, fx, law), label="law used")
    if law != THEORETICAL_LAW:
        ax.plot(x * 1e3, flexure.elastic_force(x, fx, THEORETICAL_LAW), "--", label="theoretical (eq. 3.18)")
    for f, style in ((flexure.CONTINUOUS_FORCE_N, ":"), (flexure.PEAK_FORCE_N, "-.")):
        ax.axhline(f, color="k", ls=style, lw=0.8)
        ax.axhline(-f, color="k", ls=style, lw=0.8)
    ax.set_xlabel("displacement x [mm]")
    ax.set_ylabel("elastic force F_el [N]")
    ax.set_title("Force law (eq. 5.3) and actuator limits (133.8 N, 445 N)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    run.add_figure(fig, "force_law", "Force law", "Elastic force against displacement with the actuator's force limits.")

    xs = np.linspace(0, 2.5e-3, 400)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.plot(xs * 1e3, flexure.max_stress(xs, fx) / 1e6)
    ax.axhline(fx.yield_strength_Pa / 1e6, color="r", ls="--", label="yield strength")
    ax.axvline(results["mechanical_range_m"] * 1e3, color="k", ls=":", label="stress limit")
    ax.axvline(results["safe_range_m"] * 1e3, color="g", ls=":", label="safe range")
    ax.set_xlabel("displacement X_S [mm]")
    ax.set_ylabel("max normal stress [MPa]")
    ax.set_title("Stress in the CBPM beams (eq. 3.14)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    run.add_figure(fig, "stress", "Stress limit", "Maximum normal stress (bending + axial) against displacement.")

    dx = np.logspace(-7, -2.5, 300)
    fig, ax = new_figure(figsize=(7, 4.2))
    ax.loglog(dx * 1e6, flexure.encoder_frequency_limit(dx, model.rig.encoder_max_speed_m_per_s), label="encoder limit")
    ax.axhline(model.rig.sample_rate_Hz / 2, color="r", ls="--", label="Nyquist frequency")
    ax.set_xlabel("sine amplitude dx [µm]")
    ax.set_ylabel("frequency limit [Hz]")
    ax.set_title("Encoder frequency limit (eq. 6.1, Fig. 6.6)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    run.add_figure(fig, "encoder_limit", "Encoder frequency limit",
                   "Highest frequency at which a sine of the given amplitude stays under the encoder's speed limit.")

    xg, yg = np.meshgrid(np.linspace(-1e-3, 1e-3, 81), np.linspace(0, 2e-3, 81))
    fig, ax = new_figure(figsize=(7, 4.2))
    cs = ax.contourf(xg * 1e3, yg * 1e3, flexure.cross_coupling_force(xg, yg, fx), levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax, label="ΔF_x [N]")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("Cross-coupling force increase (eq. 7.5, Fig. 7.3)")
    run.add_figure(fig, "cross_coupling", "Cross-coupling", "Extra x-force caused by a y displacement (eq. 7.5).")

    zeta, alpha, beta, gamma = flexure.duffing_coefficients(model, law)
    fig, axes = new_figure(1, 2, figsize=(10, 4))
    for ax, volts, w in zip(axes, (0.01, 5.7), (np.linspace(150, 450, 1500), np.linspace(150, 1200, 3000))):
        f0 = model.linear.gain_N_per_V * volts
        amp = flexure.duffing_amplitudes(w, f0, zeta, alpha, beta, gamma)
        n_real = np.sum(np.isfinite(amp), axis=1)
        stable = np.where(n_real[:, None] == 3, amp[:, [0, 2]], np.nan)
        single = np.where(n_real == 1, np.nanmax(amp, axis=1), np.nan)
        ax.plot(w, single * 1e3, "k-", lw=1.2, label="single branch")
        ax.plot(w, stable * 1e3, "b-", lw=1.2)
        ax.plot(w, np.where(n_real == 3, amp[:, 1], np.nan) * 1e3, "r--", lw=1.0, label="unstable middle branch")
        for wf in flexure.duffing_fold_points(f0, zeta, alpha, beta, gamma):
            ax.axvline(wf, color="gray", ls=":", lw=0.8)
        ax.set_xlabel("angular frequency [rad/s]")
        ax.set_ylabel("amplitude A [mm]")
        ax.set_title(f"Harmonic balance (eq. 3.22), {volts:g} V ({f0:.4g} N)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    run.add_figure(fig, "duffing", "Duffing frequency response",
                   "All real branches of the harmonic-balance amplitude (direction-averaged law, eq. 3.21); "
                   "between the fold points (dotted) three branches coexist: the hysteresis of Fig. 3.10. "
                   "At 5.7 V the amplitudes reach several mm, where the neglected L^3 x^2/700 term matters.")
