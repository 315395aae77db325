"""The calibration's own figures: the Bode plot of every stage's model against the measured FRF,
and the step errors before and after (Table 5.1's analogue). Plain matplotlib Figures."""

from __future__ import annotations

import numpy as np

from nanocal.plotting import FigureItem, bode_axes, magnitude_db, new_figure

__all__ = ["bode_figure", "step_error_figure", "figures"]


def bode_figure(cal) -> FigureItem:
    """The validation chirp's H1 estimate and the same estimate of each model's simulated response."""
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.sim.plant import simulate_open_loop

    rec = cal.records["chirp"]
    fs = rec.sample_rate_Hz
    frf = h1_estimate(rec.voltage_V, rec.position_m, fs)
    f, H = frf.frequency_Hz, frf.response
    band = (f >= 2.0) & (frf.coherence > 0.9)  # where the chirp excited the stage
    fig, axes = new_figure(2, 1, figsize=(8, 6.5), sharex=True)
    # the measured FRF wide and grey underneath, so that the models drawn on it (the final one on top) stay visible
    axes[0].plot(f[band], magnitude_db(H[band]), "-", color="0.55", lw=3.5, label="measured (H1, validation chirp)")
    axes[1].plot(f[band], np.degrees(np.unwrap(np.angle(H[band]))), "-", color="0.55", lw=3.5)
    # every stage's model but the PID's (its plant is the identified one), the final model last and solid
    shown = [(name, m) for name, m in cal.models.items() if name != "PID tuned"]
    styles = ["c:", "b--", "m-.", "y--", "g-.", "r-"]
    for i, (name, m) in enumerate(shown):
        style = styles[-1] if i == len(shown) - 1 else styles[i % (len(styles) - 1)]
        ysim = simulate_open_loop(m.with_rig(sample_rate_Hz=fs), rec.voltage_V, ideal=True).position_m
        Hm = h1_estimate(rec.voltage_V, ysim, fs).response
        final = i == len(shown) - 1
        lw = 1.3 if final else 0.9
        axes[0].plot(f[band], magnitude_db(Hm[band]), style, lw=lw, label=name + (" (final)" if final else ""))
        axes[1].plot(f[band], np.degrees(np.unwrap(np.angle(Hm[band]))), style, lw=lw)
    bode_axes(axes[0], axes[1], "m/V")
    axes[0].legend(fontsize=8)
    return FigureItem("bode", "Bode: measured FRF and each stage's model",
                      "The validation chirp's H1 estimate and the same estimate of each model's simulated response to "
                      "the same input (solid red: the final, calibrated model).", fig)


def step_error_figure(cal) -> FigureItem:
    from nanocal.workflows.rig import MAX_STEP_ERROR_PERCENT

    before, after = cal.before, cal.after
    after_is = "measured on the virtual rig" if cal.virtual else "predicted by the calibrated model (no rig to run them on)"
    keys = list(before)
    fig, ax = new_figure(1, 1, figsize=(8, 4))
    x = np.arange(len(keys))
    ax.bar(x - 0.2, [before[k] for k in keys], 0.4, label="before (theoretical law)", color="tab:red")
    ax.bar(x + 0.2, [after.get(k, np.nan) for k in keys], 0.4, label="after (calibrated)", color="tab:green")
    ax.axhline(MAX_STEP_ERROR_PERCENT, color="k", lw=0.6, ls=":", label=f"±{MAX_STEP_ERROR_PERCENT:g} % (acceptance)")
    ax.axhline(-MAX_STEP_ERROR_PERCENT, color="k", lw=0.6, ls=":")
    ax.set_xticks(x, [f"{k} mm" for k in keys])
    ax.set_xlabel("step target [mm]")
    ax.set_ylabel("max transient error [% of target]")
    ax.legend(fontsize=8)
    return FigureItem("step_errors", "Step tests before and after calibration (Table 5.1 analogue)",
                      f"Dotted: ±{MAX_STEP_ERROR_PERCENT:g} %. {after_is}.", fig)


def figures(cal) -> list[FigureItem]:
    return [bode_figure(cal), step_error_figure(cal)]
