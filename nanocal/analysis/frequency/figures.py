"""The figures of the frequency tests: the time traces and the FRF with its coherence (nanocal.analysis.frequency)."""

from __future__ import annotations

import numpy as np

from nanocal.analysis.frequency.estimates import Estimate, MIN_COHERENCE, MIN_PROMINENCE_DB

__all__ = ["chirp_time_figure", "frf_figure", "prbs_time_figure"]


# ---- figures ------------------------------------------------------------------------------------------


def _freq_axis(ax, fa: float, k: float) -> None:
    """Secondary x axis: the instantaneous chirp frequency f = fa + k t (Fig. 6.2)."""
    sec = ax.secondary_xaxis("top", functions=(lambda t: fa + k * t, lambda f: (f - fa) / k))
    sec.set_xlabel("equivalent frequency (instantaneous chirp frequency) [Hz]")


def chirp_time_figure(t, rows, fa: float, k: float, title: str):
    """A chirp record against time; rows: [(ylabel, [(y, style, label), ...]), ...]; the top axis
    is the instantaneous frequency fa + k t [Hz]."""
    from nanocal.plotting import FigureItem, new_figure

    fig, axes = new_figure(len(rows), 1, figsize=(9, 2.6 * len(rows) + 0.8), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, (ylabel, curves) in zip(axes, rows):
        for y, style, label in curves:
            ax.plot(t, y, style, lw=0.4, label=label)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if len(curves) > 1:
            ax.legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("time [s]")
    _freq_axis(axes[0], fa, k)
    axes[0].set_title(title)
    return FigureItem("time_response", "Time response (Fig. 6.2)",
                      "The record against time; the top axis is the instantaneous frequency of the chirp, so the "
                      "envelope reads as a rough frequency response (still a time response).", fig)


def _unwrapped_deg(h: np.ndarray) -> np.ndarray:
    ph = np.full(h.shape, np.nan)
    ok = np.isfinite(h) & (np.abs(h) > 0)
    ph[ok] = np.degrees(np.unwrap(np.angle(h[ok])))
    return ph


def _frf_axes_limits(a1, a2, f: np.ndarray, good: np.ndarray, band, db: np.ndarray, phase: np.ndarray) -> None:
    """Frequency limits around the analysed band (f > 0: a logarithmic axis), magnitude and phase
    limits around the usable estimate."""
    if band and f.size:
        a1.set_xlim(max(float(band[0]) / 1.5, float(f[0])), min(f[-1], band[1] * 1.15 + 5))
        vals = db[good & np.isfinite(db)]
        if vals.size:
            a1.set_ylim(vals.min() - 10, vals.max() + 10)
        pv = phase[good & np.isfinite(phase)]
        if pv.size:
            a2.set_ylim(pv.min() - 30, pv.max() + 30)


def frf_figure(name: str, title: str, est: Estimate, unit: str, resonances: list,
               overlays: list[tuple[np.ndarray, str, str]]):
    """Bode plot (dB re 1 ``unit``, log frequency: the one convention of every report) and coherence
    of an estimate; grey outside the analysed band, the resonances dotted, overlays [(response,
    style, label)] on the estimate's phase branch."""
    from nanocal.plotting import FigureItem, bode_axes, legend, magnitude_db, new_figure

    frf = est.frf
    pos = frf.frequency_Hz > 0  # a logarithmic frequency axis: the DC bin is not shown
    f = frf.frequency_Hz[pos]
    db = magnitude_db(frf.magnitude)[pos]
    phase = frf.phase_deg[pos]
    good = est.usable[pos]
    fig, (a1, a2, a3) = new_figure(3, 1, figsize=(9, 8.5), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.2]})
    a1.plot(f, np.where(good, np.nan, db), color="0.75", lw=0.6, label="outside the analysed band")
    a1.plot(f, np.where(good, db, np.nan), "b-", lw=0.9, label="estimate (H1)")
    a2.plot(f, np.where(good, np.nan, phase), color="0.75", lw=0.6)
    a2.plot(f, np.where(good, phase, np.nan), "b-", lw=0.9)
    ref = phase[good][0] if good.any() else 0.0
    for h, style, label in overlays:
        h = np.asarray(h, complex)[pos]
        ph = _unwrapped_deg(h)
        if good.any() and np.isfinite(ph[int(np.argmax(good))]):  # the estimate's phase branch at the band start
            i0 = int(np.argmax(good))
            ph = ph + 360.0 * np.round((ref - ph[i0]) / 360.0)
        a1.plot(f, magnitude_db(h), style, lw=1.0, label=label)
        a2.plot(f, ph, style, lw=1.0)
    a3.plot(f, frf.coherence[pos], "k-", lw=0.7)
    a3.axhline(MIN_COHERENCE, color="r", ls=":", lw=0.8, label=f"coherence {MIN_COHERENCE:g} (search threshold)")
    for r in resonances:
        for a in (a1, a2, a3):
            a.axvline(r.frequency_Hz, color="m", ls=":", lw=0.8, label="resonance found")
        a1.annotate(f"{r.frequency_Hz:.1f} Hz", (r.frequency_Hz, 20 * np.log10(r.peak_gain)),
                    textcoords="offset points", xytext=(4, 4), fontsize=8, color="m")
    bode_axes(a1, a2, unit)
    a2.set_xlabel("")
    a3.set_ylabel("coherence")
    a3.set_ylim(0, 1.05)
    a3.set_xlabel("frequency [Hz]")
    a3.grid(True, which="both", alpha=0.3)
    _frf_axes_limits(a1, a2, f, good, est.band_Hz, db, phase)
    legend(a1, fontsize=8)
    legend(a3, fontsize=7, loc="lower right")
    a1.set_title(title)
    return FigureItem(name, title,
                      f"{est.estimator}; resolution {est.resolution_Hz:.3g} Hz. Magnitude in dB re 1 {unit} on a "
                      "logarithmic frequency axis. Resonances (dotted) are searched only "
                      f"in the analysed band (blue), where the coherence is >= {MIN_COHERENCE:g} (red line) and with a "
                      f"prominence >= {MIN_PROMINENCE_DB:g} dB.", fig)


def prbs_time_figure(t, u, x, n_period: int, fs: float):
    """A PRBS record (x None: the excitation only) and a close-up of 0.25 s after the first period."""
    from nanocal.plotting import FigureItem, new_figure

    rows = 2 if x is not None else 1
    fig, axes = new_figure(rows, 2, figsize=(11, 2.8 * rows + 0.6), squeeze=False,
                           gridspec_kw={"width_ratios": [3, 1]})
    zoom = slice(max(0, min(n_period, t.size - 1)), min(t.size, max(0, n_period) + int(0.25 * fs)))
    curves = [("voltage [V]", u, "r-")] + ([("position [µm]", x * 1e6, "b-")] if x is not None else [])
    for i, (label, y, style) in enumerate(curves):
        axes[i, 0].plot(t, y, style, lw=0.4)
        axes[i, 1].plot(t[zoom], y[zoom], style, lw=0.8, drawstyle="steps-post" if i == 0 else "default")
        axes[i, 0].set_ylabel(label)
        for a in axes[i]:
            a.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s] (0.25 s after the first period)")
    axes[0, 0].set_title("PRBS input and output (Fig. 6.11)")
    return FigureItem("time_response", "PRBS record", "Command voltage and encoder position; right: a close-up.", fig)
