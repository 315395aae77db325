"""The figures of an identification: the records with the model's response, the residual tests and the Bode
plot with its uncertainty band (nanocal.analysis.identify)."""

from __future__ import annotations

import math

import numpy as np

from nanocal.analysis.identify.discrete import discrete_frequency_response

__all__ = ["bode_band"]


# ---- figures ---------------------------------------------------------------------------------


def _envelope(t: np.ndarray, y: np.ndarray, buckets: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A long trace reduced for plotting: the minimum and maximum of each of ``buckets`` slices
    (what a screen would show of it); short traces are returned as they are."""
    n = y.size
    if n <= 4 * buckets:
        return t, y
    edges = np.linspace(0, n, buckets + 1).astype(int)
    lo = np.minimum.reduceat(y, edges[:-1])
    hi = np.maximum.reduceat(y, edges[:-1])
    tt = np.repeat(t[edges[:-1]], 2)
    yy = np.column_stack([lo, hi]).ravel()
    return tt, yy


def _record_figure(name, title, t, u, y, yhat, fp, generic):
    """Input, measured and simulated output and the simulation error of one record."""
    from nanocal.plotting import FigureItem, length_unit, new_figure

    # the rig's records are in m and V, shown in nm, µm or mm by their scale; a generic record keeps its units
    if generic:
        ys, yunit, es, eunit = 1.0, "record units", 1.0, "record units"
    else:
        (ys, yunit), (es, eunit) = length_unit(y), length_unit(y - yhat)
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    axes[0].plot(*_envelope(t, u), lw=0.6)
    axes[0].set_ylabel("voltage [V]")
    axes[1].plot(*_envelope(t, y * ys), "b-", lw=0.7, label="measured")
    axes[1].plot(*_envelope(t, yhat * ys), "r--", lw=0.7, label="simulated (identified model)")
    axes[1].set_ylabel(f"position [{yunit}]")
    axes[1].legend(fontsize=8)
    axes[2].plot(*_envelope(t, (y - yhat) * es), "k-", lw=0.5)
    axes[2].set_ylabel(f"residual [{eunit}]")
    axes[2].set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    axes[0].set_title(f"{title}: fit {fp:.2f} %")
    return FigureItem(name, title, "Input, measured and simulated output (the model's own simulation) and the "
                                   f"simulation error, in {eunit}.", fig)


def _residual_figure(resid: dict):
    """Autocorrelation of the residuals and their cross-correlation with the input, 99 % bounds."""
    from nanocal.plotting import FigureItem, new_figure

    fig, (a1, a2) = new_figure(2, 1, figsize=(8, 6))
    b = resid["bound"]
    a1.stem(resid["lags"], resid["autocorrelation"], basefmt=" ")
    a1.axhspan(-b, b, color="c", alpha=0.25, label="99 % bounds")
    a1.set_xlabel("lag [samples]")
    a1.set_ylabel("r_ee(τ) / r_ee(0)")
    a1.set_title("Autocorrelation of the residuals")
    a1.legend(fontsize=8)
    a2.stem(resid["cross_lags"], resid["cross_correlation"], basefmt=" ")
    a2.axhspan(-b, b, color="c", alpha=0.25, label="99 % bounds")
    a2.set_xlabel("lag [samples]")
    a2.set_ylabel("normalised r_eu(τ)")
    a2.set_title("Cross-correlation of the residuals with the input")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    return FigureItem("residuals", "Residual analysis",
                      "As MATLAB's resid: residuals white and independent of the input when inside the bounds "
                      f"({'passed' if resid['passed'] else 'failed'}).", fig)


def bode_band(b0: float, a1: float, a0: float, covariance, f_Hz):
    """Magnitude [dB] and phase [deg] of b0/(s^2 + a1 s + a0) at ``f_Hz`` with one standard
    deviation of each, propagated from the 3x3 ``covariance`` of (b0, a1, a0) by the delta method:
    with g = ln H, dg/db0 = 1/b0, dg/da1 = -s/D, dg/da0 = -1/D (D = s^2 + a1 s + a0), and
    20 log10|H| = (20/ln 10) Re g, phase = Im g, so var = Jr C Jr^T with Jr the real (or
    imaginary) part of dg/dtheta. Returns (h, magnitude_dB, magnitude_std_dB, phase_deg, phase_std_deg)."""
    f = np.asarray(f_Hz, dtype=float)
    s = 2j * np.pi * f
    d = s**2 + a1 * s + a0
    h = b0 / d
    grad = np.stack([np.full(s.shape, 1.0 / b0, dtype=complex), -s / d, -1.0 / d], axis=-1)
    cov = np.asarray(covariance, dtype=float)
    jm = (20.0 / math.log(10.0)) * grad.real
    jp = np.degrees(grad.imag)
    std_m = np.sqrt(np.clip(np.einsum("ni,ij,nj->n", jm, cov, jm), 0.0, None))
    std_p = np.sqrt(np.clip(np.einsum("ni,ij,nj->n", jp, cov, jp), 0.0, None))
    return h, 20.0 * np.log10(np.abs(h)), std_m, np.degrees(np.unwrap(np.angle(h))), std_p


def _bode_figure(result):
    """Bode plot: old model vs new (Fig. 6.14) with the new model's ±2σ band, the empirical FRF overlaid."""
    from nanocal.analysis.frequency import h1_estimate
    from nanocal.plotting import FigureItem, bode_axes, magnitude_db, new_figure

    rec, fit, intersample = result.record, result.fit, result.intersample
    mag_unit = "output unit / input unit" if result.generic else "m/V"
    fs = rec.sample_rate_Hz
    f = np.geomspace(max(fs / rec.n_samples, 0.1), fs / 2, 800)
    s = 2j * np.pi * f
    lin = result.input_model.linear
    h_old = lin.gain_N_per_V / (lin.mass_kg * s**2 + lin.damping_Ns_per_m * s + lin.stiffness_N_per_m)
    cov = fit.covariance_coloured if fit.covariance_coloured is not None else fit.covariance
    h_new, m_new, sm, p_new, sp = bode_band(fit.b0, fit.a1, fit.a0, cov, f)
    h_dis = discrete_frequency_response(fit.b0, fit.a1, fit.a0, fs, f, intersample)
    frf = h1_estimate(rec.voltage_V, rec.position_m, fs)
    fig, (am, ap) = new_figure(2, 1, figsize=(8, 7), sharex=True)
    # the measured FRF only where the input has power (not at a PRBS's spectral nulls), the phase where coherent
    shown = frf.excited() & (frf.frequency_Hz > 0)
    good = shown & (frf.coherence > 0.5)
    ef, eh = frf.frequency_Hz, frf.response
    new_label = "new model" + (" (kept stiffness)" if result.keep_stiffness else "")
    band_label = f"{new_label} ±2σ (parameter covariance, delta method)"
    am.plot(ef[shown], magnitude_db(eh)[shown], ".", color="0.6", ms=2, label="empirical FRF (H1, measured)")
    am.plot(f, magnitude_db(h_old), "b-", lw=1.2, label="old model (input model file)")
    am.fill_between(f, m_new - 2 * sm, m_new + 2 * sm, color="r", alpha=0.25, lw=0, label=band_label)
    am.plot(f, m_new, "r-", lw=1.2, label=new_label)
    am.plot(f, magnitude_db(h_dis), "r:", lw=1.0, label=f"new model as sampled ({intersample})")
    am.legend(fontsize=8)
    ap.plot(ef[good], np.degrees(np.unwrap(np.angle(eh)))[good], ".", color="0.6", ms=2)
    ap.plot(f, np.degrees(np.unwrap(np.angle(h_old))), "b-", lw=1.2)
    ap.fill_between(f, p_new - 2 * sp, p_new + 2 * sp, color="r", alpha=0.25, lw=0, label=band_label)
    ap.plot(f, p_new, "r-", lw=1.2)
    ap.plot(f, np.degrees(np.unwrap(np.angle(h_dis))), "r:", lw=1.0)
    bode_axes(am, ap, mag_unit)
    am.set_title("Bode plot: old vs new model (Fig. 6.14)")
    i = int(np.argmax(sm))
    return FigureItem("bode", "Bode plot",
                      f"Magnitude (dB re 1 {mag_unit}) and phase of the old model (eq. 6.2 form, the input model) and "
                      "the identified one, with the measured frequency response (H1 estimate, where the input's "
                      "power is at least 1 % of its median: not at the input's spectral nulls; phase where coherence "
                      "> 0.5). The shaded band is ±2 standard deviations of the identified model, propagated from "
                      "the covariance of b0, a1, a0 (the one of the reported uncertainties) by the delta method: at "
                      f"most ±{2 * sm[i]:.3g} dB (at {f[i]:.4g} Hz) and ±{2 * sp.max():.3g}°. The dotted line is the "
                      "identified model as seen through the sampling (hold and sampling delay).", fig)


def _figures(result) -> list:
    rec, fit = result.record, result.fit
    t = rec.time_s - rec.time_s[0]
    items = [_record_figure("working_fit", "Working data", t, rec.voltage_V, rec.position_m, fit.yhat,
                            fit.fit_percent, result.generic)]
    val = result.validation_record
    if val is not None:
        yv = val.position_m
        tv = np.arange(yv.size) / val.sample_rate_Hz
        items.append(_record_figure("validation_fit", "Validation data", tv, val.voltage_V, yv,
                                    result.validation_yhat, result.validation_fit_percent, result.generic))
    items.append(_residual_figure(result.residual_test))
    items.append(_bode_figure(result))
    return items
