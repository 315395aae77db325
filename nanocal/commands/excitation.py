"""`chirp-test` and `prbs-test`: dynamic tests of chapter 6 (swept sine, section 6.0-6.2; PRBS, 6.3).

Each command excites the stage (simulated rig, or a measured record given with ``measured``),
estimates the frequency response (H1 with coherence) and lists the resonances found where the
estimate is trustworthy; or, with ``export_only``, writes the excitation for the real rig as the
Simulink "structure with time" of Appendix B (``X.time``, ``X.signals.values``) plus a CSV.

Loops
- chirp, open loop: the command voltage u = amplitude [V] * chirp; FRF position/voltage [m/V].
- chirp, closed loop (as Fig. 6.2): the reference x_ref = amplitude [m] * chirp run through the
  controller of Fig. 4.5 (nanocal.control); FRF position/reference [m/m] (the closed loop), and
  the plant position/voltage [m/V] by the indirect (joint input-output) estimate
  G = H_{r->y} / H_{r->u}, which the feedback does not bias (H1 of u -> y in closed loop tends to
  -1/C where noise dominates). The resonances reported are the plant's; the peaks of the closed
  loop (shifted by the controller) are listed too.
- PRBS: open loop only (section 6.3 collected it "in a completely open-loop and control-free manner").

Estimators
- chirp: Welch H1 (Hann, 50 % overlap) with segments of about an eighth of the record, 2 to 8 s
  (at most a quarter), sized so that the segments tile the record exactly (scipy's Welch drops
  a trailing partial segment: the end of the sweep would lose its input energy and give
  spurious peaks). Long segments matter more than a narrow swept band per segment: a segment
  much longer than the stage's memory (1/(zeta w) = 0.16 s for the main mode) keeps the
  response of the sweep inside the segment that excited it, so the coherence at the resonance
  stays high (0.97 at 10 Hz/s with 2.5 s segments, 0.65 with 1 s ones); the resolution 1/L is
  0.125 Hz at the thesis's 1 Hz/s. One bin at each end of the swept band is not searched.
- PRBS: periodic H1 on the spectral lines k/T_p of the maximum-length sequence, averaged over
  the periods after the first (the first holds the start-up transient); the record must hold
  whole periods. Coherence is then the scatter over the periods (needs >= 3 periods in all).
  Otherwise Welch with one-period segments.

Resonance search (find_resonances) is restricted to bins where (i) the input has energy (its
PSD within 20 dB of its maximum: above that the output is noise over a tiny input), (ii) the
band of (i) above and (iii) the coherence is >= 0.8; peaks need 3 dB prominence. Why these:
the random error of |H1| is sqrt(1 - g^2) / (|g| sqrt(2 n_d)) (Bendat & Piersol), i.e. about
0.6 dB at g^2 = 0.8 with n_d = 7 averages, so a 3 dB bump is ~5 sigma; a lightly damped mode
(zeta < 0.1) stands out by far more (the 107 Hz mode of weight 0.05 by ~8 dB, the main mode by
~25 dB). Candidates whose neighbourhood (+-2 bins) touches a masked bin, or that are not a
local maximum of the unmasked |H|, are dropped: find_resonances fills masked bins with the
lowest level, which turns the rising edge of a good band into a false "peak".

Encoder speed (eq. 6.1). A sine x = dx sin(2 pi f t) has the PEAK speed 2 pi f dx; eq. 6.1's
4 dx f is the MEAN speed over a quarter period (dx in T/4), 2/pi of the peak. The encoder
loses counts when the instantaneous speed exceeds 0.135 m/s, so the warning uses the peak speed;
the eq. 6.1 figure is reported beside it. Its frequency limit 0.135/(4 dx) (Fig. 6.6) is
pi/2 = 1.57 times too optimistic.
"""

from __future__ import annotations

import datetime as _dt
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nanocal.errors import Failure, InputError

# ---- tuning (reasons in the module docstring) -----------------------------------------------------
MIN_PROMINENCE_DB = 3.0
MIN_COHERENCE = 0.8
INPUT_ENERGY_DB = -10.0  # bins whose input PSD is more than 10 dB under its maximum are not searched
OUTPUT_SNR_DB = 20.0  # periodic estimate: output line power over the encoder's quantisation floor
ALIAS_WARN_FRACTION = 0.3  # the thesis stopped at 300 Hz = 0.3 fs "to avoid excessive aliasing"
CHIRP_SEGMENT_FRACTION = 1 / 8  # Welch segment of a chirp: an eighth of the record ...
CHIRP_SEGMENT_MIN_S = 2.0  # ... at least 2 s (>> the 0.16 s memory of the main mode) ...
CHIRP_SEGMENT_MAX_S = 8.0  # ... at most 8 s (0.125 Hz resolution) and a quarter of the record
LOW_COHERENCE_WARN_FRACTION = 0.1
LINEAR_RANGE_M = 0.2e-3  # chapter 6 assumes displacements << 0.2 mm (linear flexure)

DEFAULT_CLOSED_AMPLITUDE_M = 3e-6  # Fig. 6.3
DEFAULT_OPEN_AMPLITUDE_V = 0.02  # keeps the 42 Hz peak within ~0.1 mm, the linear range


# ---- small helpers --------------------------------------------------------------------------------


def _finite_positive(value: float, option: str, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{option} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{option} must be > 0 {unit}, got {v:g}")
    return v


def _half_range(x: np.ndarray) -> float:
    """Amplitude of an excitation read from a record: (max - min) / 2 (offset-free)."""
    return float((np.max(x) - np.min(x)) / 2.0)


def _default_out(kind: str, seed: int) -> Path:
    """data/<kind>-<UTC time>-<seed>.csv under the cwd; a second run in the same second gets -2, -3, ...

    (An --out the user names is refused if it exists; a default name is never an existing file.)
    """
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = Path("data") / f"{kind}-{stamp}-{seed}"
    path, n = base.with_suffix(".csv"), 1
    while path.exists():
        n += 1
        path = base.parent / f"{base.name}-{n}.csv"
    return path


def _export_paths(path: Path) -> tuple[Path, Path]:
    """(mat, csv) for --export-only PATH (PATH ends in .mat or .csv; the other has the same stem)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".mat":
        return path, path.with_suffix(".csv")
    if ext == ".csv":
        return path.with_suffix(".mat"), path
    raise InputError(f"--export-only {path}: use a .mat file name (a .csv with the same stem is written beside it)")


def _check_export(mat: Path, csv: Path) -> None:
    for p in (mat, csv):
        if p.exists():
            raise InputError(f"--export-only {p}: already exists; nanocal never overwrites files — choose another name")


def write_excitation(mat: Path, csv: Path, time_s: np.ndarray, values: np.ndarray, column: str) -> None:
    """The excitation as Appendix B's ``X`` (``X.time``, ``X.signals.values``) and as a CSV."""
    import scipy.io

    from nanocal import signals
    from nanocal import records as data
    from nanocal.fileio import atomic_write_bytes

    _check_export(mat, csv)
    for p in (mat, csv):
        p.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"X": signals.export_matlab_struct(time_s, values)}, do_compression=True)
    atomic_write_bytes(mat, buf.getvalue())
    data.write_record(csv, {"time_s": np.asarray(time_s, float), column: np.asarray(values, float)})


def _outputs(out: Path | None, export_only: Path | None) -> list[tuple[str, Path | None]]:
    """The files written beside the report, for Run's check that none lies inside it."""
    outs: list[tuple[str, Path | None]] = [("--out", out)]
    if export_only is not None:
        outs += [("--export-only", p) for p in _export_paths(Path(export_only))]
    return outs


def _write_sim_record(out: Path, rec) -> None:
    from nanocal import records as data

    out.parent.mkdir(parents=True, exist_ok=True)
    data.write_record(out, rec)


# ---- frequency-response estimation ------------------------------------------------------------------


@dataclass
class Estimate:
    """An FRF with the mask of bins where resonances may be searched."""

    frf: Any  # nanocal.analysis.frequency.FRF
    usable: np.ndarray  # bool, per bin: inside the band, input energy present
    estimator: str
    resolution_Hz: float


def chirp_segment_s(n_samples: int, fs_Hz: float) -> float:
    """Welch segment [s] for a chirp of n samples: ~T/8 within 2..8 s (<= T/4), tiling the record."""
    T = n_samples / fs_Hz
    target = min(max(T * CHIRP_SEGMENT_FRACTION, CHIRP_SEGMENT_MIN_S), CHIRP_SEGMENT_MAX_S, T / 4)
    target = max(target, min(256, n_samples) / fs_Hz)
    k = max(1, round(2 * n_samples / (target * fs_Hz) - 1))  # segments with 50 % overlap
    nper = int(2 * n_samples // (k + 1))
    nper -= nper % 2
    return max(nper, min(256, n_samples)) / fs_Hz


def _welch_psd(u: np.ndarray, fs: float, segment_s: float) -> np.ndarray:
    from scipy import signal

    u = np.asarray(u, float) - np.mean(u)
    nper = min(round(segment_s * fs), u.size)
    f, p = signal.welch(u, fs, nperseg=nper)
    return p[f > 0]


def _energy_mask(psd: np.ndarray) -> np.ndarray:
    top = np.max(psd) if psd.size else 0.0
    return psd >= top * 10 ** (INPUT_ENERGY_DB / 10) if top > 0 else np.zeros(psd.size, bool)


def chirp_estimate(u, y, fs, *, f_lo, f_hi, segment_s) -> Estimate:
    """H1 (Welch) of u -> y for a chirp swept over [f_lo, f_hi]."""
    from nanocal.analysis.frequency import h1_estimate

    frf = h1_estimate(u, y, fs, segment_s=segment_s)
    margin = 1.0 / segment_s
    f = frf.frequency_Hz
    usable = (f >= f_lo + margin) & (f <= f_hi - margin) & _energy_mask(_welch_psd(u, fs, segment_s))
    nper = min(round(segment_s * fs), len(u))
    return Estimate(frf, usable, f"H1, Welch (Hann, 50 % overlap), segments of {nper / fs:g} s", fs / nper)


def indirect_estimate(r, y, u, fs, *, f_lo, f_hi, segment_s) -> tuple[Estimate, Estimate]:
    """Closed loop: (T = y/r, G = (y/r)/(u/r)), both Welch H1 with reference r as the input."""
    from nanocal.analysis.frequency import FRF

    t = chirp_estimate(r, y, fs, f_lo=f_lo, f_hi=f_hi, segment_s=segment_s)
    s = chirp_estimate(r, u, fs, f_lo=f_lo, f_hi=f_hi, segment_s=segment_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = t.frf.response / s.frf.response
    g = np.where(np.isfinite(g), g, 0.0)
    plant = FRF(t.frf.frequency_Hz, g, np.minimum(t.frf.coherence, s.frf.coherence))
    est = Estimate(plant, t.usable & s.usable & np.isfinite(g) & (g != 0),
                   t.estimator + "; plant indirectly as H1(r->position) / H1(r->voltage)", t.resolution_Hz)
    return t, est


def periodic_estimate(u, y, fs, n_period: int, resolution_m: float | None = None) -> Estimate | None:
    """H1 on the lines of a periodic input, averaged over the periods after the first.

    resolution_m: the encoder's step; lines whose output power is less than 20 dB over its
    quantisation floor (N q^2/12 per line and period) are not searched. For a periodic input
    the quantisation error repeats with the period, so it is coherent over the periods and the
    coherence cannot reveal it (it gave a false 'mode' near Nyquist at 0.05 V).
    None when the record holds fewer than two whole periods.
    """
    from nanocal.analysis.frequency import FRF

    u = np.asarray(u, float)
    y = np.asarray(y, float)
    P = u.size // n_period
    if P < 2 or n_period < 4:
        return None
    U = np.fft.rfft(u[n_period: P * n_period].reshape(P - 1, n_period), axis=1)
    Y = np.fft.rfft(y[n_period: P * n_period].reshape(P - 1, n_period), axis=1)
    k = np.arange(1, (n_period - 1) // 2 + 1)  # no DC, no Nyquist bin
    U, Y = U[:, k], Y[:, k]
    suu = np.sum(np.abs(U) ** 2, axis=0)
    syy = np.sum(np.abs(Y) ** 2, axis=0)
    suy = np.sum(np.conj(U) * Y, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = suy / suu
        coh = np.abs(suy) ** 2 / (suu * syy)
    ok = np.isfinite(h)
    h = np.where(ok, h, 0.0)
    coh = np.nan_to_num(np.clip(coh, 0.0, 1.0))
    frf = FRF(k * fs / n_period, h, coh)
    usable = ok & _energy_mask(suu)
    if resolution_m:
        floor = n_period * resolution_m**2 / 12.0
        usable &= syy / (P - 1) >= floor * 10 ** (OUTPUT_SNR_DB / 10)
    return Estimate(frf, usable, f"H1 on the PRBS lines, periodic, averaged over {P - 1} period(s) after the first",
                    fs / n_period)


def detect_resonances(est: Estimate, *, min_prominence_db: float = MIN_PROMINENCE_DB,
                      min_coherence: float = MIN_COHERENCE) -> list:
    """Resonances of est.frf inside est.usable, with the checks of the module docstring."""
    from nanocal.analysis.frequency import FRF, find_resonances

    frf = est.frf
    f = frf.frequency_Hz
    ok = est.usable & (frf.coherence >= min_coherence) & (frf.magnitude > 0)
    if ok.sum() < 5:
        return []
    masked = FRF(f, frf.response, np.where(ok, frf.coherence, 0.0))
    cands = find_resonances(masked, min_prominence_db=min_prominence_db, min_coherence=min_coherence)
    mag = frf.magnitude
    out = []
    for r in cands:
        i = int(np.argmin(np.abs(f - r.peak_frequency_Hz)))
        lo, hi = i - 2, i + 2
        if lo < 0 or hi >= f.size or not ok[lo: hi + 1].all():
            continue
        if mag[i] < np.max(mag[lo: hi + 1]):
            continue
        if not (np.isfinite(r.frequency_Hz) and np.isfinite(r.damping_ratio)):
            continue
        if out and abs(r.peak_frequency_Hz - out[-1].peak_frequency_Hz) <= 2 * (f[1] - f[0]):
            if r.peak_gain > out[-1].peak_gain:
                out[-1] = r
            continue
        out.append(r)
    return sorted(out, key=lambda r: r.frequency_Hz)


def _coherence_warning(run, est: Estimate, what: str, hint: str) -> None:
    n = int(est.usable.sum())
    if not n:
        return
    low = est.usable & (est.frf.coherence < MIN_COHERENCE)
    if low.sum() > LOW_COHERENCE_WARN_FRACTION * n:
        f = est.frf.frequency_Hz[low]
        run.add_warning(
            f"the coherence of the {what} is below {MIN_COHERENCE:g} on {100 * low.sum() / n:.0f} % of the analysed band "
            f"({f.min():.4g}-{f.max():.4g} Hz); no resonance is searched there — {hint}"
        )


def _harmonic_warnings(run, resonances: list) -> None:
    """Flag peaks at 2x, 3x (or 1/2, 1/3) of a stronger one: possibly a harmonic, not a mode.

    A nonlinear spring (the asymmetric errorL of the two directions gives even harmonics, the
    cubic term odd ones) turns a large motion at the main mode into lines at its multiples; the
    periodic PRBS makes them coherent, so coherence cannot tell them apart from a mode.
    """
    for r in resonances:
        for s in resonances:
            if s is r or s.peak_gain <= r.peak_gain:
                continue
            for n, name in ((2, "2"), (3, "3"), (0.5, "1/2"), (1 / 3, "1/3")):
                if abs(r.frequency_Hz / s.frequency_Hz - n) <= 0.02 * n:
                    run.add_warning(
                        f"the peak at {r.frequency_Hz:.4g} Hz is at {name} x the stronger {s.frequency_Hz:.4g} Hz one: it may "
                        "be a harmonic from the nonlinear spring rather than a resonance; repeat with a smaller --amplitude "
                        "(a resonance stays, a harmonic fades)"
                    )
                    break


def _band_of(est: Estimate) -> list[float] | None:
    f = est.frf.frequency_Hz[est.usable]
    return [float(f.min()), float(f.max())] if f.size else None


# ---- the model's prediction --------------------------------------------------------------------------


def _sampled_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, f_Hz: np.ndarray, fs: float,
                      delay_s: float = 0.0) -> np.ndarray:
    """FRF from held input samples to output samples of dx = A x + B u(t - delay), y = C x.

    Exact for the DAC's zero-order hold, also for a fractional delay (the held input then
    switches inside the sample interval: x[n+1] = Phi x[n] + G_a u[n-d-1] + G_b u[n-d]).
    """
    from scipy.linalg import expm

    n = A.shape[0]
    T = 1.0 / fs
    nd = math.floor(delay_s / T + 1e-12)
    frac = delay_s / T - nd
    frac = 0.0 if frac < 1e-12 else frac

    def hold(h):  # (e^{A h}, int_0^h e^{A s} ds B)
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A * h
        M[:n, n] = B * h
        E = expm(M)
        return E[:n, :n], E[:n, n]

    Phi, _ = hold(T)
    Pb, Gb = hold((1.0 - frac) * T)  # the part of the interval after the switch
    _, Ga0 = hold(frac * T)
    Ga = Pb @ Ga0  # the part before the switch, propagated to the end of the interval
    z = np.exp(2j * np.pi * np.asarray(f_Hz, float) / fs)
    gam = Gb[None, :] + Ga[None, :] / z[:, None]
    mats = z[:, None, None] * np.eye(n)[None] - Phi[None]
    x = np.linalg.solve(mats, gam.astype(complex)[..., None])[..., 0]
    return (x @ C) * z ** (-nd)


def model_linear_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray:
    """kf kd / (m s^2 + c s + k) (eq. 3.3), sampled through the DAC's hold as the record is."""
    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([0.0, lin.gain_N_per_V / m])
    return _sampled_response(A, B, np.array([1.0, 0.0]), f_Hz, fs)


def model_effects_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray | None:
    """The model's small-signal plant with its linear effects (modes, lag, delay), or None without them."""
    from nanocal.sim.plant import compile_plant, linear_state_space

    if not any(e.name in ("resonance", "time_delay", "actuator_lag") for e in model.effects):
        return None
    plant = compile_plant(model)
    A, B = linear_state_space(plant)
    C = np.zeros(plant.n_state)
    C[0] = 1.0
    C[3::2] = 1.0  # the encoder sees x plus the modal displacements
    return _sampled_response(A, B, C, f_Hz, fs, plant.delay_s)


# ---- encoder speed (eq. 6.1) and Nyquist --------------------------------------------------------------


def encoder_speeds(freq_Hz: np.ndarray, displacement_m: np.ndarray) -> dict:
    """Peak speed 2 pi f dx and eq. 6.1's mean speed 4 dx f of sines of amplitude dx(f); the maxima."""
    freq_Hz = np.atleast_1d(np.asarray(freq_Hz, float))
    dx = np.broadcast_to(np.asarray(displacement_m, float), freq_Hz.shape)
    peak = 2 * np.pi * freq_Hz * dx
    mean = 4 * dx * freq_Hz
    i = int(np.argmax(peak))
    return {"max_peak_speed_mps": float(peak[i]), "max_mean_speed_mps_eq_6_1": float(np.max(mean)),
            "at_frequency_Hz": float(freq_Hz[i]), "displacement_m": float(dx[i]), "_peak": peak}


def _encoder_warning(what: str, speeds: dict, vmax: float, freq_Hz: np.ndarray) -> str | None:
    peak = speeds["_peak"]
    if speeds["max_peak_speed_mps"] <= vmax:
        return None
    first = float(np.asarray(freq_Hz)[np.argmax(peak > vmax)])
    return (
        f"the {what} reaches a peak speed 2π·f·Δx = {speeds['max_peak_speed_mps']:.3g} m/s at "
        f"{speeds['at_frequency_Hz']:.4g} Hz (Δx = {speeds['displacement_m'] * 1e6:.4g} µm), above the encoder's "
        f"{vmax:g} m/s from {first:.4g} Hz on: the encoder would lose counts there (eq. 6.1's mean speed "
        f"4·Δx·f is {speeds['max_mean_speed_mps_eq_6_1']:.3g} m/s, but the peak speed of a sine is π/2 times it "
        "and decides); lower --amplitude or --f1"
    )


def _public(speeds: dict) -> dict:
    return {k: v for k, v in speeds.items() if not k.startswith("_")}


def _check_nyquist(fs: float, freqs: dict[str, float], warnings: list[str]) -> None:
    nyq = fs / 2.0
    for option, f in freqs.items():
        if f > nyq:
            raise InputError(f"{option} = {f:g} Hz is above the Nyquist frequency {nyq:g} Hz (sampling at {fs:g} Hz)")
    option, f = max(freqs.items(), key=lambda kv: kv[1])
    if f > ALIAS_WARN_FRACTION * fs:
        warnings.append(
            f"{option} = {f:g} Hz is above 0.3 fs = {ALIAS_WARN_FRACTION * fs:g} Hz: with {fs:g} Hz sampling a sine has "
            f"fewer than {1 / ALIAS_WARN_FRACTION:.3g} samples per period there and the held (ZOH) command is "
            "rich in aliases; the thesis stopped at 300 Hz at 1 kHz for this reason"
        )


# ---- records -----------------------------------------------------------------------------------------


def _read_measured(measured: Path, generic: bool, mat_columns: str | None):
    from nanocal.commands.pipeline import read_records

    (rec,) = read_records([measured], "auto", generic=generic, mat_columns=mat_columns)
    return rec


def _record_speed(rec) -> float:
    if rec.has_column("velocity_mps"):
        return float(np.max(np.abs(rec.column("velocity_mps"))))
    x = rec.position_m
    return float(np.max(np.abs(np.diff(x))) * rec.sample_rate_Hz) if x.size > 1 else 0.0


def _common_record_checks(run, rec, vmax: float, generic: bool) -> dict:
    out = {"record_max_speed_mps": None, "record_max_abs_position_m": float(np.max(np.abs(rec.position_m)))}
    if generic:
        return out
    v = _record_speed(rec)
    out["record_max_speed_mps"] = v
    if v > vmax:
        src = "true velocity" if rec.has_column("velocity_mps") else "encoder position's sample-to-sample speed"
        run.add_warning(
            f"the stage moved at up to {v:.3g} m/s in the record ({src}), faster than the encoder's {vmax:g} m/s: "
            "a real encoder loses counts there (eq. 6.1)"
        )
    xmax = out["record_max_abs_position_m"]
    if xmax > LINEAR_RANGE_M:
        run.add_warning(
            f"the position reaches {xmax * 1e3:.3g} mm, beyond the ~0.2 mm where the flexure hardens (chapter 6 "
            "assumes small displacements): the response and its resonance frequencies then depend on the amplitude "
            "(Duffing, section 3.2.6); lower --amplitude for the linear behaviour"
        )
    return out


# ---- figures -----------------------------------------------------------------------------------------


def _freq_axis(ax, fa: float, k: float) -> None:
    """Secondary x axis: the instantaneous chirp frequency f = fa + k t (Fig. 6.2)."""
    sec = ax.secondary_xaxis("top", functions=(lambda t: fa + k * t, lambda f: (f - fa) / k))
    sec.set_xlabel("equivalent frequency (instantaneous chirp frequency) [Hz]")


def _time_figure_chirp(run, t, rows, fa: float, k: float, title: str) -> None:
    from nanocal.plotting import new_figure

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
    run.add_figure(fig, "time_response", "Time response (Fig. 6.2)",
                   "The record against time; the top axis is the instantaneous frequency of the chirp, so the "
                   "envelope reads as a rough frequency response (still a time response).")


def _unwrapped_deg(h: np.ndarray) -> np.ndarray:
    ph = np.full(h.shape, np.nan)
    ok = np.isfinite(h) & (np.abs(h) > 0)
    ph[ok] = np.degrees(np.unwrap(np.angle(h[ok])))
    return ph


def _frf_figure(run, name: str, title: str, est: Estimate, unit: str, resonances: list,
                overlays: list[tuple[np.ndarray, str, str]]) -> None:
    from nanocal.plotting import new_figure

    frf = est.frf
    f = frf.frequency_Hz
    db = 20 * np.log10(np.where(frf.magnitude > 0, frf.magnitude, np.nan))
    phase = frf.phase_deg
    good = est.usable
    fig, (a1, a2, a3) = new_figure(3, 1, figsize=(9, 8.5), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1.2]})
    a1.plot(f, np.where(good, np.nan, db), color="0.75", lw=0.6, label="outside the analysed band")
    a1.plot(f, np.where(good, db, np.nan), "b-", lw=0.9, label="estimate (H1)")
    a2.plot(f, np.where(good, np.nan, phase), color="0.75", lw=0.6)
    a2.plot(f, np.where(good, phase, np.nan), "b-", lw=0.9)
    ref = phase[good][0] if good.any() else 0.0
    for h, style, label in overlays:
        h = np.asarray(h, complex)
        ph = _unwrapped_deg(h)
        if good.any() and np.isfinite(ph[int(np.argmax(good))]):  # the estimate's phase branch at the band start
            i0 = int(np.argmax(good))
            ph = ph + 360.0 * np.round((ref - ph[i0]) / 360.0)
        a1.plot(f, 20 * np.log10(np.where(np.abs(h) > 0, np.abs(h), np.nan)), style, lw=1.0, label=label)
        a2.plot(f, ph, style, lw=1.0)
    a3.plot(f, frf.coherence, "k-", lw=0.7)
    a3.axhline(MIN_COHERENCE, color="r", ls=":", lw=0.8)
    for r in resonances:
        for a in (a1, a2, a3):
            a.axvline(r.frequency_Hz, color="m", ls=":", lw=0.8)
        a1.annotate(f"{r.frequency_Hz:.1f} Hz", (r.frequency_Hz, 20 * np.log10(r.peak_gain)),
                    textcoords="offset points", xytext=(4, 4), fontsize=8, color="m")
    a1.set_ylabel(f"magnitude [dB re 1 {unit}]")
    a2.set_ylabel("phase [deg]")
    a3.set_ylabel("coherence")
    a3.set_ylim(0, 1.05)
    a3.set_xlabel("frequency [Hz]")
    for a in (a1, a2, a3):
        a.grid(True, alpha=0.3)
    band = _band_of(est)
    if band:
        a1.set_xlim(0, min(f[-1], band[1] * 1.15 + 5))
        vals = db[good & np.isfinite(db)]
        if vals.size:
            a1.set_ylim(vals.min() - 10, vals.max() + 10)
        pv = phase[good & np.isfinite(phase)]
        if pv.size:
            a2.set_ylim(pv.min() - 30, pv.max() + 30)
    a1.legend(fontsize=8)
    a1.set_title(title)
    run.add_figure(fig, name, title,
                   f"{est.estimator}; resolution {est.resolution_Hz:.3g} Hz. Resonances (dotted) are searched only "
                   f"in the analysed band (blue), where the coherence is >= {MIN_COHERENCE:g} (red line) and with a "
                   f"prominence >= {MIN_PROMINENCE_DB:g} dB.")


def _resonance_rows(resonances: list) -> list[dict]:
    return [{"frequency_Hz": float(r.frequency_Hz), "peak_gain": float(r.peak_gain),
             "damping_ratio": float(r.damping_ratio), "peak_frequency_Hz": float(r.peak_frequency_Hz)}
            for r in resonances]


def _resonance_table(run, title: str, resonances: list, unit: str) -> None:
    run.add_table(
        title, ["frequency [Hz]", f"peak gain [{unit}]", "peak gain [dB]", "damping ratio", "|H| peaks at [Hz]"],
        [[r.frequency_Hz, r.peak_gain, 20 * math.log10(r.peak_gain), r.damping_ratio, r.peak_frequency_Hz]
         for r in resonances],
        note="frequency and damping from a local fit of one mode plus a smooth background (find_resonances)",
    )


def _write_frf(run, name: str, est: Estimate, unit_col: str) -> Path:
    from nanocal import records as data

    frf = est.frf
    data.write_record(run.path_for(name), {
        "frequency_Hz": frf.frequency_Hz, unit_col: frf.magnitude, "phase_deg": frf.phase_deg,
        "coherence": frf.coherence,
    })
    run.add_output(run.path_for(name), "frequency response estimate")
    return run.final_path_for(name)


# ---- chirp-test --------------------------------------------------------------------------------------


def _chirp_options(f0: float, f1: float, rate: float, direction: str) -> tuple[float, float, float]:
    for option, v in (("--f0", f0), ("--f1", f1)):
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"{option} must be a frequency >= 0 Hz, got {v!r}")
    if f0 == f1:
        raise InputError(f"--f1 must differ from --f0, both are {f0:g} Hz")
    rate = _finite_positive(rate, "--rate", "Hz/s")
    if direction not in ("up", "down"):
        raise InputError(f"--direction must be up or down, got {direction!r}")
    fa, fb = (f0, f1) if direction == "up" else (f1, f0)
    return fa, math.copysign(rate, fb - fa), rate


def chirp_test_command(
    *, measured: Path | None, closed_loop: bool, f0: float, f1: float, rate: float, direction: str,
    amplitude: float | None, out: Path | None, export_only: Path | None, generic: bool, mat_columns: str | None,
    model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str],
) -> dict:
    """Swept-sine test (chapter 6): simulate, analyse a measured record, or export the excitation.

    amplitude: metres of reference for a closed-loop chirp (default 3e-6 m, Fig. 6.3), volts at the
    amplifier input open loop (default 0.02 V); None takes the default. With `measured` the
    record's columns decide the loop and the amplitude is read from the record.
    """
    from nanocal import signals
    from nanocal import records as data
    from nanocal.commands.pipeline import _check_out_path, _model_input
    from nanocal.report.run import Run

    if measured is not None and export_only is not None:
        raise InputError("--measured and --export-only exclude each other (analyse a record or write an excitation)")
    if measured is not None and out is not None:
        raise InputError("--out names the simulated record; with --measured nothing is simulated")
    if export_only is not None and out is not None:
        raise InputError("--out names the simulated record; with --export-only use the --export-only file name")
    fa, k, rate = _chirp_options(f0, f1, rate, direction)
    f_lo, f_hi = min(f0, f1), max(f0, f1)
    model, inputs = _model_input(model_file)
    vmax = model.rig.encoder_max_speed_m_per_s
    warnings: list[str] = []

    rec = None
    if measured is not None:
        rec = _read_measured(Path(measured), generic, mat_columns)
        inputs = [Path(measured), *inputs]
        loop = rec.kind
        if closed_loop and loop != "closed":
            raise InputError(f"{measured}: --closed-loop given but this is an open-loop record (no reference_m column)")
        fs = rec.sample_rate_Hz
        amp = _half_range(rec.reference_m if loop == "closed" else rec.voltage_V)
    else:
        loop = "closed" if closed_loop else "open"
        fs = model.rig.sample_rate_Hz
        if amplitude is None:
            amp = DEFAULT_CLOSED_AMPLITUDE_M if loop == "closed" else DEFAULT_OPEN_AMPLITUDE_V
        else:
            amp = _finite_positive(amplitude, "--amplitude", "m (closed loop)" if closed_loop else "V (open loop)")
        if loop == "closed" and amp > 0.01:
            raise InputError(f"--amplitude {amp:g} m is beyond 10 mm: a closed-loop chirp's amplitude is the reference in "
                             "metres (3e-6 = 3 µm, Fig. 6.3)")
        if loop == "open" and amp > model.rig.dac_range_V:
            raise InputError(f"--amplitude {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V")
    _check_nyquist(fs, {"--f0": float(f0), "--f1": float(f1)}, warnings)

    if export_only is not None:
        mat, csv = _export_paths(Path(export_only))
        _check_export(mat, csv)
    elif measured is None:
        out = Path(out) if out is not None else _default_out("chirp", seed)
        _check_out_path(out)

    amp_unit = "m" if loop == "closed" else "V"
    options = dict(loop=loop, f0_Hz=f0, f1_Hz=f1, rate_Hz_per_s=rate, direction=direction,
                   amplitude=amp, amplitude_unit=amp_unit, measured=None if measured is None else str(measured),
                   export_only=None if export_only is None else str(export_only), generic=generic)
    run = Run("chirp-test", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
              inputs=inputs, options=options, outputs=_outputs(out, export_only))
    with run:
        for w in warnings:
            run.add_warning(w)
        base = {"loop": loop, "f0_Hz": float(f0), "f1_Hz": float(f1), "rate_Hz_per_s": rate, "direction": direction,
                f"amplitude_{amp_unit}": amp, "seed": seed}

        if export_only is not None:
            ch = signals.chirp(f0, f1, rate, amp, fs, direction=direction)
            column = "reference_m" if loop == "closed" else "voltage_V"
            write_excitation(mat, csv, ch.time_s, ch.signal, column)
            run.add_output(mat, "excitation as the Simulink structure with time X (Appendix B)")
            run.add_output(csv, "excitation as CSV")
            enc = _chirp_export_encoder(run, model, loop, amp, fs, f_lo, f_hi, vmax)
            _time_figure_chirp(run, ch.time_s, [(f"{column}", [(ch.signal, "r-", column)])], fa, k,
                               f"Exported {loop}-loop chirp {fa:g} -> {fa + k * ch.time_s[-1]:g} Hz at {rate:g} Hz/s")
            results = dict(base, data_file=str(csv), mat_file=str(mat), resonances_hz=[], frf_file=None,
                           export_only=True, resonances=[], n_samples=int(ch.signal.size), sample_rate_Hz=fs,
                           duration_s=float(ch.time_s[-1]), encoder=enc)
            run.results = results
            folder = run.finish()
            return dict(results, report=str(folder), warnings=list(run.warnings))

        if rec is None:
            ch = signals.chirp(f0, f1, rate, amp, fs, direction=direction)
            if loop == "closed":
                from nanocal.sim.controller import (
                    references_from_position,
                    simulate_closed_loop,
                )

                res = simulate_closed_loop(model, references_from_position(ch.signal, fs), seed=seed)
                if res.unstable_at >= 0:
                    raise Failure(f"chirp-test: the closed loop diverged at t = {res.time_s[res.unstable_at]:.3f} s "
                                  f"({fa + k * res.time_s[res.unstable_at]:.4g} Hz); check the controller or lower --amplitude")
                rec = data.record_from_arrays(res.to_columns(), kind="closed", source=str(out))
                if np.max(np.abs(res.voltage_V)) >= 0.999 * model.rig.dac_range_V:
                    run.add_warning(f"the controller's command reached the DAC's ±{model.rig.dac_range_V:g} V: the loop "
                                    "saturated and the response is not linear there; lower --amplitude")
            else:
                from nanocal.sim.plant import simulate_open_loop

                sim = simulate_open_loop(model, ch.signal, seed=seed)
                rec = data.record_from_arrays(sim.to_columns(), kind="open", source=str(out))
            _write_sim_record(out, rec)
            run.add_output(out, f"simulated {loop}-loop chirp record")
            data_file = out
        else:
            data_file = Path(measured)
            expected = abs(f1 - f0) / rate
            if abs(rec.duration_s - expected) > max(1.0, 0.05 * expected):
                run.add_warning(
                    f"{measured} lasts {rec.duration_s:.4g} s but a {f0:g} -> {f1:g} Hz sweep at {rate:g} Hz/s lasts "
                    f"{expected:.4g} s: the equivalent-frequency axis and the analysed band assume the sweep starts at "
                    "t = 0 (give the --f0/--f1/--rate/--direction of the test)"
                )

        results = _analyse_chirp(run, rec, model, loop=loop, fa=fa, k=k, rate=rate, f_lo=f_lo, f_hi=f_hi, amp=amp,
                                 vmax=vmax, generic=generic, simulated=measured is None)
        results = dict(base, data_file=str(data_file), **results)
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder), warnings=list(run.warnings))


def _chirp_export_encoder(run, model, loop, amp, fs, f_lo, f_hi, vmax) -> dict:
    f = np.linspace(f_lo, f_hi, 2001)
    if loop == "closed":
        sp = encoder_speeds(f, amp)
        w = _encoder_warning("reference", sp, vmax, f)
    else:
        dx = np.abs(model_effects_response(model, f, fs) if model.effects else model_linear_response(model, f, fs)) * amp
        sp = encoder_speeds(f, dx)
        w = _encoder_warning("position the model predicts", sp, vmax, f)
    if w:
        run.add_warning(w)
    return {"limit_mps": vmax, ("reference" if loop == "closed" else "position_predicted_by_model"): _public(sp)}


def _analyse_chirp(run, rec, model, *, loop, fa, k, rate, f_lo, f_hi, amp, vmax, generic, simulated) -> dict:
    fs = rec.sample_rate_Hz
    t = rec.time_s - rec.time_s[0]
    x = rec.position_m
    u = rec.voltage_V
    L = chirp_segment_s(rec.n_samples, fs)
    checks = _common_record_checks(run, rec, vmax, generic)
    unit_exc = "m/m" if loop == "closed" else "m/V"
    overlays_plant = []
    extras: dict[str, Any] = {}
    if loop == "closed":
        r = rec.reference_m
        cl, plant = indirect_estimate(r, x, u, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
        main = cl
        cl_res = detect_resonances(cl)
        plant_res = detect_resonances(plant)
        resonances = plant_res
        f_grid = cl.frf.frequency_Hz
        overlays_cl = []
        if not generic:
            ideal = _model_closed_loop(model, r, fs)
            if ideal is not None:
                ie = chirp_estimate(r, ideal.position_m, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
                overlays_cl.append((np.where(cl.usable, ie.frf.response, np.nan), "g--",
                                    "model's loop, simulated ideal (same estimate)"))
        _time_figure_chirp(run, t, [
            ("position [µm]", [(r * 1e6, "r-", "reference"), (x * 1e6, "b-", "position (encoder)")]),
            ("error [µm]", [((r - x) * 1e6, "k-", "reference - position")]),
            ("voltage_V [V]", [(u, "g-", "command")]),
        ], fa, k, f"Closed-loop chirp, amplitude {amp * 1e6:.4g} µm, {rate:g} Hz/s (Fig. 6.2)")
        _frf_figure(run, "frf", "Closed-loop frequency response position / reference", cl, "m/m", cl_res, overlays_cl)
        frf_file = _write_frf(run, "frf.csv", cl, "magnitude_m_per_m")
        plant_file = _write_frf(run, "plant_frf.csv", plant, "magnitude_m_per_V")
        extras.update(plant_frf_file=str(plant_file), closed_loop_resonances=_resonance_rows(cl_res),
                      closed_loop_resonances_hz=[float(q.frequency_Hz) for q in cl_res])
        _resonance_table(run, "Closed-loop peaks (position / reference)", cl_res, "m/m")
        est_for_plant = plant
    else:
        main = chirp_estimate(u, x, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
        resonances = detect_resonances(main)
        f_grid = main.frf.frequency_Hz
        _time_figure_chirp(run, t, [
            ("voltage_V [V]", [(u, "r-", "command")]),
            ("position [µm]", [(x * 1e6, "b-", "position (encoder)")]),
        ], fa, k, f"Open-loop chirp, amplitude {amp:g} V, {rate:g} Hz/s (Fig. 6.10)")
        frf_file = _write_frf(run, "frf.csv", main, "magnitude_m_per_V")
        est_for_plant = main
    if not generic:
        overlays_plant.append((model_linear_response(model, f_grid, fs), "r--", "model eq. 3.3 kf kd/(m s²+c s+k)"))
        eff = model_effects_response(model, f_grid, fs)
        if eff is not None:
            overlays_plant.append((eff, "g-.", "model with its effects (small signal)"))
    if loop == "closed":
        _frf_figure(run, "plant_frf", "Plant frequency response position / voltage (indirect)", est_for_plant, "m/V",
                    resonances, overlays_plant)
    else:
        _frf_figure(run, "frf", "Open-loop frequency response position / voltage", est_for_plant, "m/V", resonances,
                    overlays_plant)
    _resonance_table(run, "Resonances of the plant (position / voltage)", resonances, "m/V")
    _coherence_warning(run, est_for_plant, "estimate", "a slower --rate (longer record) or a larger --amplitude helps")
    _harmonic_warnings(run, resonances)

    # encoder speed (eq. 6.1): the sine's peak speed 2 pi f dx along the sweep
    enc: dict[str, Any] = {"limit_mps": vmax, "record_max_speed_mps": checks["record_max_speed_mps"]}
    if not generic:
        band = (main.frf.frequency_Hz >= f_lo) & (main.frf.frequency_Hz <= f_hi) & main.usable
        if loop == "closed":
            fr = np.linspace(f_lo, f_hi, 2001)
            sp = encoder_speeds(fr, amp)
            enc["reference"] = _public(sp)
            w = _encoder_warning("reference", sp, vmax, fr)
            if w:
                run.add_warning(w)
        if band.any():
            fb = main.frf.frequency_Hz[band]
            sp = encoder_speeds(fb, main.frf.magnitude[band] * amp)
            enc["position"] = _public(sp)
            w = _encoder_warning("position (|H| × amplitude from the estimate)", sp, vmax, fb)
            if w:
                run.add_warning(w)
        run.add_text(
            "Encoder speed (eq. 6.1)",
            "A sine of amplitude Δx at f peaks at the speed 2π·f·Δx; eq. 6.1's 4·Δx·f is its mean speed over a "
            f"quarter period (2/π of the peak). The encoder's limit {vmax:g} m/s applies to the instantaneous speed, so "
            "the check uses the peak speed; eq. 6.1's frequency limit 0.135/(4 Δx) is π/2 times too optimistic.\n"
            + "\n".join(f"{key}: {val}" for key, val in enc.items()),
        )
    results = {
        "resonances_hz": [float(q.frequency_Hz) for q in resonances],
        "frf_file": str(frf_file),
        "resonances": _resonance_rows(resonances),
        "simulated": simulated,
        "n_samples": int(rec.n_samples),
        "sample_rate_Hz": float(fs),
        "duration_s": float(rec.duration_s),
        "estimator": main.estimator,
        "segment_s": L,
        "frequency_resolution_Hz": main.resolution_Hz,
        "analysed_band_Hz": _band_of(est_for_plant),
        "frf_unit": unit_exc,
        "encoder": enc,
        "max_abs_position_m": checks["record_max_abs_position_m"],
        **extras,
    }
    if not resonances:
        run.add_warning("no resonance stands out in the analysed band (coherence >= "
                        f"{MIN_COHERENCE:g}, prominence >= {MIN_PROMINENCE_DB:g} dB)")
    return results


def _model_closed_loop(model, reference_m: np.ndarray, fs: float):
    """The model's own loop on the same reference, ideal instruments; None if the rates differ."""
    from nanocal.sim.controller import references_from_position, simulate_closed_loop

    if abs(fs - model.rig.sample_rate_Hz) > 1e-6 * fs:
        return None
    res = simulate_closed_loop(model, references_from_position(reference_m, fs), ideal=True)
    return None if res.unstable_at >= 0 else res


# ---- prbs-test ---------------------------------------------------------------------------------------


def _prbs_options(order: int, bit_period: float, periods: int) -> None:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 2 <= order <= 31:
        raise InputError(f"--order must be an integer between 2 and 31, got {order!r}")
    _finite_positive(bit_period, "--bit-period", "s")
    if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) or periods < 1:
        raise InputError(f"--periods must be an integer >= 1, got {periods!r}")


def prbs_test_command(
    *, measured: Path | None, order: int, bit_period: float, amplitude: float, periods: int, out: Path | None,
    export_only: Path | None, generic: bool, mat_columns: str | None, model_file: Path | None, seed: int,
    report_dir: Path | None, argv: list[str],
) -> dict:
    """Open-loop maximum-length PRBS test (section 6.3): simulate, analyse a record, or export it.

    Defaults for the CLI: order 10, bit period 0.002 s, amplitude 0.1 V, 4 periods.
    """
    from nanocal import signals
    from nanocal import records as data
    from nanocal.commands.pipeline import _check_out_path, _model_input
    from nanocal.report.run import Run

    if measured is not None and export_only is not None:
        raise InputError("--measured and --export-only exclude each other (analyse a record or write an excitation)")
    if measured is not None and out is not None:
        raise InputError("--out names the simulated record; with --measured nothing is simulated")
    if export_only is not None and out is not None:
        raise InputError("--out names the simulated record; with --export-only use the --export-only file name")
    _prbs_options(order, bit_period, periods)
    model, inputs = _model_input(model_file)
    vmax = model.rig.encoder_max_speed_m_per_s
    rec = None
    if measured is not None:
        rec = _read_measured(Path(measured), generic, mat_columns)
        inputs = [Path(measured), *inputs]
        if rec.kind != "open":
            raise InputError(f"{measured}: a closed-loop record; prbs-test analyses open-loop records "
                             "(time_s, voltage_V, position_m) — section 6.3 applied the PRBS without control")
        fs = rec.sample_rate_Hz
        amp = _half_range(rec.voltage_V)
    else:
        fs = model.rig.sample_rate_Hz
        amp = _finite_positive(amplitude, "--amplitude", "V")
        if amp > model.rig.dac_range_V:
            raise InputError(f"--amplitude {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V")
    n_bit_f = bit_period * fs
    if round(n_bit_f) < 1:
        raise InputError(f"--bit-period {bit_period:g} s is shorter than one sample at {fs:g} Hz")
    if export_only is not None:
        mat, csv = _export_paths(Path(export_only))
        _check_export(mat, csv)
    elif measured is None:
        out = Path(out) if out is not None else _default_out("prbs", seed)
        _check_out_path(out)

    options = dict(order=order, bit_period_s=bit_period, periods=periods, amplitude_V=amp,
                   measured=None if measured is None else str(measured),
                   export_only=None if export_only is None else str(export_only), generic=generic)
    run = Run("prbs-test", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
              inputs=inputs, options=options, outputs=_outputs(out, export_only))
    with run:
        base = {"loop": "open", "order": int(order), "bit_period_s": float(bit_period), "periods": int(periods),
                "amplitude_V": amp, "seed": seed}
        if rec is None:
            p = signals.prbs(order, bit_period, amp, fs, periods=periods, seed=seed)
            n_period = p.bits_per_period * p.samples_per_bit
            _prbs_band_note(run, bit_period, fs)
            if export_only is not None:
                write_excitation(mat, csv, p.time_s, p.signal, "voltage_V")
                run.add_output(mat, "excitation as the Simulink structure with time X (Appendix B)")
                run.add_output(csv, "excitation as CSV")
                _prbs_time_figure(run, p.time_s, p.signal, None, n_period, fs)
                results = dict(base, data_file=str(csv), mat_file=str(mat), resonances_hz=[], frf_file=None,
                               export_only=True, resonances=[], n_samples=int(p.signal.size), sample_rate_Hz=fs,
                               duration_s=float(p.signal.size / fs), period_s=n_period / fs)
                run.results = results
                folder = run.finish()
                return dict(results, report=str(folder), warnings=list(run.warnings))
            from nanocal.sim.plant import simulate_open_loop

            sim = simulate_open_loop(model, p.signal, seed=seed)
            rec = data.record_from_arrays(sim.to_columns(), kind="open", source=str(out))
            _write_sim_record(out, rec)
            run.add_output(out, "simulated open-loop PRBS record")
            data_file = out
        else:
            data_file = Path(measured)
            n_bit = round(n_bit_f)
            n_period = (2 ** order - 1) * n_bit
            if abs(n_bit_f - n_bit) > 1e-6:
                run.add_warning(f"--bit-period {bit_period:g} s is not a whole number of samples at {fs:g} Hz: "
                                "the periodic estimate is not possible, Welch is used")
                n_period = 0
            _prbs_band_note(run, bit_period, fs)

        results = _analyse_prbs(run, rec, model, order=order, n_period=n_period, amp=amp, vmax=vmax, generic=generic)
        results = dict(base, data_file=str(data_file), simulated=measured is None, **results)
        run.results = results
        folder = run.finish()
    return dict(results, report=str(folder), warnings=list(run.warnings))


def _prbs_band_note(run, bit_period: float, fs: float) -> None:
    f3 = 0.443 / bit_period  # sinc^2 envelope -3 dB
    run.add_text("PRBS spectrum",
                 f"A PRBS of bit period {bit_period:g} s has the power envelope sinc²(f·T_b): -3 dB at {f3:.4g} Hz, "
                 f"first null at {1 / bit_period:.4g} Hz; Nyquist is {fs / 2:g} Hz.")


def _prbs_time_figure(run, t, u, x, n_period: int, fs: float) -> None:
    from nanocal.plotting import new_figure

    rows = 2 if x is not None else 1
    fig, axes = new_figure(rows, 2, figsize=(11, 2.8 * rows + 0.6), squeeze=False,
                           gridspec_kw={"width_ratios": [3, 1]})
    zoom = slice(max(0, min(n_period, t.size - 1)), min(t.size, max(0, n_period) + int(0.25 * fs)))
    curves = [("voltage_V [V]", u, "r-")] + ([("position [µm]", x * 1e6, "b-")] if x is not None else [])
    for i, (label, y, style) in enumerate(curves):
        axes[i, 0].plot(t, y, style, lw=0.4)
        axes[i, 1].plot(t[zoom], y[zoom], style, lw=0.8, drawstyle="steps-post" if i == 0 else "default")
        axes[i, 0].set_ylabel(label)
        for a in axes[i]:
            a.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[-1, 1].set_xlabel("time [s] (0.25 s after the first period)")
    axes[0, 0].set_title("PRBS input and output (Fig. 6.11)")
    run.add_figure(fig, "time_response", "PRBS record", "Command voltage and encoder position; right: a close-up.")


def _analyse_prbs(run, rec, model, *, order: int, n_period: int, amp: float, vmax: float, generic: bool) -> dict:
    fs = rec.sample_rate_Hz
    t = rec.time_s - rec.time_s[0]
    u, x = rec.voltage_V, rec.position_m
    checks = _common_record_checks(run, rec, vmax, generic)
    est = periodic_estimate(u, x, fs, n_period, None if generic else model.rig.encoder_resolution_m) if n_period else None
    n_whole = u.size // n_period if n_period else 0
    if est is None:
        seg = (n_period / fs) if n_period and n_period <= u.size else max(u.size / fs / 4, 256 / fs)
        from nanocal.analysis.frequency import h1_estimate

        frf = h1_estimate(u, x, fs, segment_s=seg)
        nper = min(round(seg * fs), u.size)
        est = Estimate(frf, _energy_mask(_welch_psd(u, fs, seg)),
                       f"H1, Welch (Hann, 50 % overlap), segments of {nper / fs:g} s", fs / nper)
        run.add_warning(f"the record holds {n_whole} whole PRBS period(s) of {n_period / fs if n_period else 0:g} s: "
                        "the periodic estimate needs two or more; Welch was used (leakage, less accurate damping)")
    elif n_whole < 3:
        run.add_warning("with only two periods one period is averaged and the coherence is 1 by construction; "
                        "use --periods 3 or more for a meaningful coherence")
    if n_period and u.size % n_period:
        run.add_warning(f"the record is not a whole number of PRBS periods ({u.size} samples, period {n_period}); "
                        "the samples after the last whole period are not used")
    if n_period:  # the main lobe of the PRBS spectrum only (below the first null at 1/T_b)
        n_bit = n_period // (2 ** order - 1)
        est.usable &= est.frf.frequency_Hz < fs / n_bit
    resonances = detect_resonances(est)
    _coherence_warning(run, est, "estimate", "more --periods or a larger --amplitude help")
    _harmonic_warnings(run, resonances)
    _prbs_time_figure(run, t, u, x, n_period if n_period else int(fs), fs)
    overlays = []
    if not generic:
        f = est.frf.frequency_Hz
        overlays.append((model_linear_response(model, f, fs), "r--", "model eq. 3.3 kf kd/(m s²+c s+k)"))
        eff = model_effects_response(model, f, fs)
        if eff is not None:
            overlays.append((eff, "g-.", "model with its effects (small signal)"))
    _frf_figure(run, "frf", "PRBS frequency response position / voltage", est, "m/V", resonances, overlays)
    _resonance_table(run, "Resonances (position / voltage)", resonances, "m/V")
    frf_file = _write_frf(run, "frf.csv", est, "magnitude_m_per_V")
    if not resonances:
        run.add_warning("no resonance stands out in the analysed band (coherence >= "
                        f"{MIN_COHERENCE:g}, prominence >= {MIN_PROMINENCE_DB:g} dB)")
    return {
        "resonances_hz": [float(q.frequency_Hz) for q in resonances],
        "frf_file": str(frf_file),
        "resonances": _resonance_rows(resonances),
        "n_samples": int(rec.n_samples),
        "sample_rate_Hz": float(fs),
        "duration_s": float(rec.duration_s),
        "period_s": n_period / fs if n_period else None,
        "estimator": est.estimator,
        "frequency_resolution_Hz": est.resolution_Hz,
        "analysed_band_Hz": _band_of(est),
        "frf_unit": "m/V",
        "encoder": {"limit_mps": vmax, "record_max_speed_mps": checks["record_max_speed_mps"]},
        "max_abs_position_m": checks["record_max_abs_position_m"],
    }


# ---- rendering ---------------------------------------------------------------------------------------
