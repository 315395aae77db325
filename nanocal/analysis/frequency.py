"""Frequency responses from records (chapter 6): H1 estimates with coherence, resonances, the
model's predicted response, and the analyses of a swept-sine (chirp) and a PRBS record.

Plain functions over arrays and Records; spectra by scipy.signal (Welch averaging, Hann window).
``analyse_chirp`` and ``analyse_prbs`` return result objects (``.to_dict()``, ``.figures()``);
the commands ``chirp-test`` and ``prbs-test`` word their findings and write the reports.

Loops
- chirp, open loop: the command voltage u = amplitude [V] * chirp; FRF position/voltage [m/V].
- chirp, closed loop (as Fig. 6.2): the reference x_ref = amplitude [m] * chirp run through the
  controller of Fig. 4.5; FRF position/reference [m/m] (the closed loop), and the plant
  position/voltage [m/V] by the indirect (joint input-output) estimate G = H_{r->y} / H_{r->u},
  which the feedback does not bias (H1 of u -> y in closed loop tends to -1/C where noise
  dominates). The resonances reported are the plant's; the peaks of the closed loop (shifted by
  the controller) are listed too.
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

Resonance search (detect_resonances) is restricted to bins where (i) the input has energy (its
PSD within 10 dB of its maximum: below that the output is noise over a tiny input), (ii) the
band of (i) above and (iii) the coherence is >= 0.8; peaks need 3 dB prominence. Why these:
the random error of |H1| is sqrt(1 - g^2) / (|g| sqrt(2 n_d)) (Bendat & Piersol), i.e. about
0.6 dB at g^2 = 0.8 with n_d = 7 averages, so a 3 dB bump is ~5 sigma; a lightly damped mode
(zeta < 0.1) stands out by far more (the 107 Hz mode of weight 0.05 by ~8 dB, the main mode by
~25 dB). Candidates whose neighbourhood (+-2 bins) touches a masked bin, or that are not a
local maximum of the unmasked |H|, are dropped: find_resonances fills masked bins with the
lowest level, which turns the rising edge of a good band into a false "peak".

Encoder speed (eq. 6.1). A sine x = dx sin(2 pi f t) has the PEAK speed 2 pi f dx; eq. 6.1's
4 dx f is the MEAN speed over a quarter period (dx in T/4), 2/pi of the peak. The encoder
loses counts when the instantaneous speed exceeds 0.135 m/s, so the check uses the peak speed;
the eq. 6.1 figure is reported beside it. Its frequency limit 0.135/(4 dx) (Fig. 6.6) is
pi/2 = 1.57 times too optimistic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nanocal.errors import InputError

__all__ = [
    "FRF", "h1_estimate", "Resonance", "find_resonances",
    "Estimate", "chirp_segment_s", "chirp_estimate", "indirect_estimate", "periodic_estimate", "welch_estimate",
    "detect_resonances", "resonance_rows", "CoherenceGap", "low_coherence", "Harmonic", "harmonic_pairs",
    "model_linear_response", "model_effects_response",
    "encoder_speeds", "public_speeds", "SpeedCheck", "speed_check", "predicted_speed_check",
    "Sweep", "chirp_sweep", "check_nyquist", "alias_risk", "chirp_amplitude", "check_prbs_options",
    "prbs_amplitude", "prbs_samples_per_bit", "RecordChecks", "record_checks", "half_range",
    "ChirpResult", "analyse_chirp", "closed_loop_chirp", "chirp_test", "PrbsResult", "analyse_prbs", "prbs_test",
    "chirp_time_figure", "frf_figure", "prbs_time_figure",
]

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
MAX_CLOSED_AMPLITUDE_M = 0.01  # a closed-loop chirp's amplitude is a reference in metres

DEFAULT_CLOSED_AMPLITUDE_M = 3e-6  # Fig. 6.3
DEFAULT_OPEN_AMPLITUDE_V = 0.02  # keeps the 42 Hz peak within ~0.1 mm, the linear range


@dataclass(frozen=True)
class FRF:
    """A frequency response: frequencies [Hz], the complex response (output per input unit, e.g.
    m/V) and the coherence [0, 1] at each."""

    frequency_Hz: np.ndarray  # (F,)
    response: np.ndarray  # (F,) complex, output unit per input unit (e.g. m/V)
    coherence: np.ndarray  # (F,) in [0, 1]

    @property
    def magnitude(self) -> np.ndarray:
        return np.abs(self.response)

    @property
    def phase_deg(self) -> np.ndarray:
        return np.degrees(np.unwrap(np.angle(self.response)))


def h1_estimate(u: np.ndarray, y: np.ndarray, fs_Hz: float, *, segment_s: float | None = None) -> FRF:
    """H1 estimate of the frequency response from input u to output y (both sampled at fs_Hz).

    segment_s: Welch segment length [s] (default: an eighth of the record, at least 256 samples);
    frequency resolution is 1/segment_s.
    """
    from scipy import signal

    u = np.asarray(u, dtype=float) - np.mean(u)
    y = np.asarray(y, dtype=float) - np.mean(y)
    n = u.size
    nper = int(round(segment_s * fs_Hz)) if segment_s else max(256, n // 8)
    nper = min(nper, n)
    f, puu = signal.welch(u, fs_Hz, nperseg=nper)
    _, puy = signal.csd(u, y, fs_Hz, nperseg=nper)
    _, pyy = signal.welch(y, fs_Hz, nperseg=nper)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = puy / puu  # scipy's csd(u, y) = E[conj(U) Y]: H1 = S_uy / S_uu
        coh = np.abs(puy) ** 2 / (puu * pyy)
    keep = f > 0
    return FRF(f[keep], h[keep], np.nan_to_num(coh[keep]))


@dataclass(frozen=True)
class Resonance:
    """A resonance found in an FRF: modal frequency [Hz] and damping ratio from a local single-mode
    fit, the peak's gain (output per input unit) and where |H| peaks [Hz]."""

    frequency_Hz: float  # modal frequency from a local single-mode fit (not the raw |H| peak)
    peak_gain: float  # |H| at the peak, output per input unit
    damping_ratio: float  # modal damping ratio from the same fit
    peak_frequency_Hz: float  # where |H| itself peaks


def _fit_mode(f: np.ndarray, h: np.ndarray, i: int, zeta0: float) -> tuple[float, float]:
    """Fit H ~ r/(w_r^2 - w^2 + 2j zeta w_r w) + c0 + c1 j w near bin i (variable projection).

    The background terms absorb the tails of the other modes, so that the modal frequency and
    damping are not pulled by them. Returns (f_r [Hz], zeta).
    """
    from scipy.optimize import least_squares

    df = f[1] - f[0]
    half_bw = max(zeta0 * f[i], df)
    sel = np.abs(f - f[i]) <= max(4 * half_bw, 4 * df)
    fw, hw = f[sel], h[sel]
    w = 2 * np.pi * fw

    def basis(params):
        wr, z = np.exp(params)
        return np.stack([1.0 / (wr**2 - w**2 + 2j * z * wr * w), np.ones_like(w), 1j * w / w.mean()], axis=1)

    def resid(params):
        B = basis(params)
        coef, *_ = np.linalg.lstsq(B, hw, rcond=None)
        e = B @ coef - hw
        return np.concatenate([e.real, e.imag]) / np.abs(hw).max()

    x0 = np.log([2 * np.pi * f[i], max(zeta0, 1e-3)])
    sol = least_squares(resid, x0, method="lm", x_scale=np.array([1e-3, 0.3]))
    wr, z = np.exp(sol.x)
    fr = wr / (2 * np.pi)
    if not (fw[0] <= fr <= fw[-1]) or not np.isfinite(fr):
        return float(f[i]), zeta0
    return float(fr), float(z)


def find_resonances(
    frf: FRF, *, min_prominence_db: float = 3.0, min_coherence: float = 0.5, f_max_Hz: float | None = None
) -> list[Resonance]:
    """Peaks of |H| that stand out by at least min_prominence_db where the coherence is good.

    Each peak is refined by a local fit of one mode plus a smooth background, which gives the
    modal frequency and damping ratio (a raw |H| peak is shifted by the neighbouring modes).
    """
    from scipy.signal import find_peaks

    f, mag = frf.frequency_Hz, frf.magnitude
    ok = frf.coherence >= min_coherence
    if f_max_Hz is not None:
        ok &= f <= f_max_Hz
    if not ok.any():
        return []
    db = 20 * np.log10(np.where(mag > 0, mag, np.nan))
    db = np.where(ok, db, np.nanmin(db[ok]))
    peaks, _ = find_peaks(db, prominence=min_prominence_db)
    out = []
    for i in peaks:
        half = db[i] - 3.0103
        lo, hi = i, i
        while lo > 0 and db[lo] > half:
            lo -= 1
        while hi < db.size - 1 and db[hi] > half:
            hi += 1
        zeta0 = max((f[hi] - f[lo]) / (2 * f[i]), 1e-3)
        fr, zeta = _fit_mode(f, frf.response, i, zeta0)
        out.append(Resonance(fr, float(mag[i]), zeta, float(f[i])))
    return out


# ---- estimates for the chapter 6 tests --------------------------------------------------------------


@dataclass
class Estimate:
    """An FRF with the mask of bins where resonances may be searched."""

    frf: FRF
    usable: np.ndarray  # bool, per bin: inside the band, input energy present
    estimator: str
    resolution_Hz: float
    averages: int | None = None  # segments (Welch) or periods (periodic) averaged; None: not known

    @property
    def coherence_is_evidence(self) -> bool:
        """False with a single averaging segment: the coherence is then 1 by construction
        (|S_uy|^2 = S_uu S_yy for one segment, whatever the output), so it shows nothing."""
        return self.averages is None or self.averages >= 2

    @property
    def band_Hz(self) -> list[float] | None:
        """[lowest, highest] usable frequency [Hz], or None when no bin is usable."""
        f = self.frf.frequency_Hz[self.usable]
        return [float(f.min()), float(f.max())] if f.size else None


def chirp_segment_s(n_samples: int, fs: float) -> float:
    """Welch segment [s] for a chirp of n samples: ~T/8 within 2..8 s (<= T/4), tiling the record."""
    T = n_samples / fs
    target = min(max(T * CHIRP_SEGMENT_FRACTION, CHIRP_SEGMENT_MIN_S), CHIRP_SEGMENT_MAX_S, T / 4)
    target = max(target, min(256, n_samples) / fs)
    k = max(1, round(2 * n_samples / (target * fs) - 1))  # segments with 50 % overlap
    nper = int(2 * n_samples // (k + 1))
    nper -= nper % 2
    return max(nper, min(256, n_samples)) / fs


def _welch_psd(u: np.ndarray, fs: float, segment_s: float) -> np.ndarray:
    from scipy import signal

    u = np.asarray(u, float) - np.mean(u)
    nper = min(round(segment_s * fs), u.size)
    f, p = signal.welch(u, fs, nperseg=nper)
    return p[f > 0]


def _energy_mask(psd: np.ndarray) -> np.ndarray:
    top = np.max(psd) if psd.size else 0.0
    return psd >= top * 10 ** (INPUT_ENERGY_DB / 10) if top > 0 else np.zeros(psd.size, bool)


def _welch_name(nper: int, fs: float) -> str:
    return f"H1, Welch (Hann, 50 % overlap), segments of {nper / fs:g} s"


def _welch_averages(n: int, nper: int) -> int:
    """How many segments scipy's Welch averages (50 % overlap, a trailing partial segment dropped)."""
    nper = min(nper, n)
    step = nper - nper // 2
    return 1 + (n - nper) // step if nper > 0 else 0


def _no_evidence(frf: FRF) -> FRF:
    """The FRF with its coherence blanked (NaN): one segment, coherence 1 by construction."""
    return FRF(frf.frequency_Hz, frf.response, np.full(frf.coherence.shape, np.nan))


def chirp_estimate(u, y, fs, *, f_lo, f_hi, segment_s) -> Estimate:
    """H1 (Welch) of u -> y for a chirp swept over [f_lo, f_hi] [Hz]."""
    frf = h1_estimate(u, y, fs, segment_s=segment_s)
    margin = 1.0 / segment_s
    f = frf.frequency_Hz
    usable = (f >= f_lo + margin) & (f <= f_hi - margin) & _energy_mask(_welch_psd(u, fs, segment_s))
    nper = min(round(segment_s * fs), len(u))
    k = _welch_averages(len(u), nper)
    return Estimate(frf if k >= 2 else _no_evidence(frf), usable, _welch_name(nper, fs), fs / nper, k)


def indirect_estimate(r, y, u, fs, *, f_lo, f_hi, segment_s) -> tuple[Estimate, Estimate]:
    """Closed loop: (T = y/r, G = (y/r)/(u/r)), both Welch H1 with reference r as the input."""
    t = chirp_estimate(r, y, fs, f_lo=f_lo, f_hi=f_hi, segment_s=segment_s)
    s = chirp_estimate(r, u, fs, f_lo=f_lo, f_hi=f_hi, segment_s=segment_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = t.frf.response / s.frf.response
    g = np.where(np.isfinite(g), g, 0.0)
    plant = FRF(t.frf.frequency_Hz, g, np.minimum(t.frf.coherence, s.frf.coherence))
    est = Estimate(plant, t.usable & s.usable & np.isfinite(g) & (g != 0),
                   t.estimator + "; plant indirectly as H1(r->position) / H1(r->voltage)", t.resolution_Hz, t.averages)
    return t, est


def periodic_estimate(u, y, fs, n_period: int, resolution_m: float | None = None) -> Estimate | None:
    """H1 on the lines of a periodic input, averaged over the periods after the first.

    resolution_m: the encoder's step; lines whose output power is less than 20 dB over its
    quantisation floor (N q^2/12 per line and period) are not searched. For a periodic input
    the quantisation error repeats with the period, so it is coherent over the periods and the
    coherence cannot reveal it (it gave a false 'mode' near Nyquist at 0.05 V).
    None when the record holds fewer than two whole periods.
    """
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
    if P - 1 < 2:
        frf = _no_evidence(frf)
    return Estimate(frf, usable, f"H1 on the PRBS lines, periodic, averaged over {P - 1} period(s) after the first",
                    fs / n_period, P - 1)


def welch_estimate(u, y, fs, segment_s: float) -> Estimate:
    """H1 (Welch) of u -> y over every bin with input energy (a broadband input, no band edges)."""
    frf = h1_estimate(u, y, fs, segment_s=segment_s)
    nper = min(round(segment_s * fs), len(u))
    k = _welch_averages(len(u), nper)
    return Estimate(frf if k >= 2 else _no_evidence(frf), _energy_mask(_welch_psd(u, fs, segment_s)),
                    _welch_name(nper, fs), fs / nper, k)


def detect_resonances(est: Estimate, *, min_prominence_db: float = MIN_PROMINENCE_DB,
                      min_coherence: float = MIN_COHERENCE) -> list[Resonance]:
    """Resonances of est.frf inside est.usable, with the checks of the module docstring; none from
    an estimate of one averaging segment (its coherence is 1 by construction: no evidence)."""
    if not est.coherence_is_evidence:
        return []
    frf = est.frf
    f = frf.frequency_Hz
    ok = est.usable & (frf.coherence >= min_coherence) & (frf.magnitude > 0)
    if ok.sum() < 5:
        return []
    masked = FRF(f, frf.response, np.where(ok, frf.coherence, 0.0))
    cands = find_resonances(masked, min_prominence_db=min_prominence_db, min_coherence=min_coherence)
    mag = frf.magnitude
    out: list[Resonance] = []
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


def resonance_rows(resonances: list[Resonance]) -> list[dict]:
    """The resonances as plain dicts (as the commands' JSON lists them)."""
    return [{"frequency_Hz": float(r.frequency_Hz), "peak_gain": float(r.peak_gain),
             "damping_ratio": float(r.damping_ratio), "peak_frequency_Hz": float(r.peak_frequency_Hz)}
            for r in resonances]


@dataclass(frozen=True)
class CoherenceGap:
    """Part of the analysed band where the coherence is too low to search resonances."""

    n_low: int  # usable bins with a low coherence
    n_usable: int
    f_min_Hz: float
    f_max_Hz: float

    @property
    def fraction(self) -> float:
        return self.n_low / self.n_usable


def low_coherence(est: Estimate, min_coherence: float = MIN_COHERENCE,
                  warn_fraction: float = LOW_COHERENCE_WARN_FRACTION) -> CoherenceGap | None:
    """The low-coherence part of the usable band when it is more than ``warn_fraction`` of it."""
    n = int(est.usable.sum())
    if not n:
        return None
    low = est.usable & (est.frf.coherence < min_coherence)
    if low.sum() > warn_fraction * n:
        f = est.frf.frequency_Hz[low]
        return CoherenceGap(int(low.sum()), n, float(f.min()), float(f.max()))
    return None


@dataclass(frozen=True)
class Harmonic:
    """A peak at a simple ratio ("2", "3", "1/2", "1/3") of a stronger one: maybe a harmonic, not a mode."""

    resonance: Resonance
    stronger: Resonance
    ratio: str


def harmonic_pairs(resonances: list[Resonance]) -> list[Harmonic]:
    """Peaks at 2x, 3x (or 1/2, 1/3) of a stronger one (within 2 %), the first such ratio per pair.

    A nonlinear spring (the asymmetric errorL of the two directions gives even harmonics, the
    cubic term odd ones) turns a large motion at the main mode into lines at its multiples; the
    periodic PRBS makes them coherent, so coherence cannot tell them apart from a mode.
    """
    out = []
    for r in resonances:
        for s in resonances:
            if s is r or s.peak_gain <= r.peak_gain:
                continue
            for n, name in ((2, "2"), (3, "3"), (0.5, "1/2"), (1 / 3, "1/3")):
                if abs(r.frequency_Hz / s.frequency_Hz - n) <= 0.02 * n:
                    out.append(Harmonic(r, s, name))
                    break
    return out


# ---- the model's prediction --------------------------------------------------------------------------


def _sampled_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, f_Hz: np.ndarray, fs: float,
                      delay_s: float = 0.0) -> np.ndarray:
    """FRF from held input samples to output samples of dx = A x + B u(t - delay), y = C x.

    Exact for the DAC's zero-order hold, also for a fractional delay (the held input then
    switches inside the sample interval: x[n+1] = Phi x[n] + G_a u[n-d-1] + G_b u[n-d]).
    """
    from nanocal.sim.discretise import hold_ramp

    n = A.shape[0]
    T = 1.0 / fs
    nd = math.floor(delay_s / T + 1e-12)
    frac = delay_s / T - nd
    frac = 0.0 if frac < 1e-12 else frac
    Phi, _, _ = hold_ramp(A, B, T)
    Pb, Gb, _ = hold_ramp(A, B, (1.0 - frac) * T)  # the part of the interval after the switch
    _, Ga0, _ = hold_ramp(A, B, frac * T)
    Ga = Pb @ Ga0  # the part before the switch, propagated to the end of the interval
    z = np.exp(2j * np.pi * np.asarray(f_Hz, float) / fs)
    gam = Gb[None, :] + Ga[None, :] / z[:, None]
    mats = z[:, None, None] * np.eye(n)[None] - Phi[None]
    x = np.linalg.solve(mats, gam.astype(complex)[..., None])[..., 0]
    return (x @ C) * z ** (-nd)


def model_linear_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray:
    """kf kd / (m s^2 + c s + k) (eq. 3.3) [m/V], sampled through the DAC's hold as the record is."""
    lin = model.linear
    m, c, k = lin.mass_kg, lin.damping_Ns_per_m, lin.stiffness_N_per_m
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([0.0, lin.gain_N_per_V / m])
    return _sampled_response(A, B, np.array([1.0, 0.0]), f_Hz, fs)


def model_effects_response(model, f_Hz: np.ndarray, fs: float) -> np.ndarray | None:
    """The model's small-signal plant with its linear effects (modes, lag, delay), or None without them."""
    from nanocal.effects import CATALOGUE
    from nanocal.sim.plant import compile_plant, linear_state_space, measurement_row

    if not any(CATALOGUE[e.name].linear for e in model.effects):
        return None
    plant = compile_plant(model)
    A, B = linear_state_space(plant)
    return _sampled_response(A, B, measurement_row(plant), f_Hz, fs, plant.delay_s)


def _model_overlays(model, f_Hz: np.ndarray, fs: float) -> list[tuple[np.ndarray, str, str]]:
    """The model's responses as (response, line style, label) for an FRF figure."""
    out = [(model_linear_response(model, f_Hz, fs), "r--", "model eq. 3.3 kf kd/(m s²+c s+k)")]
    eff = model_effects_response(model, f_Hz, fs)
    if eff is not None:
        out.append((eff, "g-.", "model with its effects (small signal)"))
    return out


def _model_closed_loop(model, reference_m: np.ndarray, fs: float):
    """The model's own loop on the same reference, ideal instruments; None if the rates differ."""
    from nanocal.sim.controller import references_from_position, simulate_closed_loop

    if abs(fs - model.rig.sample_rate_Hz) > 1e-6 * fs:
        return None
    res = simulate_closed_loop(model, references_from_position(reference_m, fs), ideal=True)
    return None if res.unstable_at >= 0 else res


# ---- encoder speed (eq. 6.1) --------------------------------------------------------------------------


def encoder_speeds(freq_Hz: np.ndarray, displacement_m: np.ndarray) -> dict:
    """Peak speed 2 pi f dx and eq. 6.1's mean speed 4 dx f of sines of amplitude dx(f); the maxima.

    The "_peak" entry holds the peak speed per frequency (see public_speeds for the rest).
    """
    freq_Hz = np.atleast_1d(np.asarray(freq_Hz, float))
    dx = np.broadcast_to(np.asarray(displacement_m, float), freq_Hz.shape)
    peak = 2 * np.pi * freq_Hz * dx
    mean = 4 * dx * freq_Hz
    i = int(np.argmax(peak))
    return {"max_peak_speed_mps": float(peak[i]), "max_mean_speed_mps_eq_6_1": float(np.max(mean)),
            "at_frequency_Hz": float(freq_Hz[i]), "displacement_m": float(dx[i]), "_peak": peak}


def public_speeds(speeds: dict) -> dict:
    """encoder_speeds without its per-frequency array."""
    return {k: v for k, v in speeds.items() if not k.startswith("_")}


@dataclass(frozen=True)
class SpeedCheck:
    """Peak speeds of a sweep's motion (``what``) against the encoder's limit."""

    what: str  # "reference", "position (...)", ...
    speeds: dict  # encoder_speeds(...)
    limit_mps: float
    first_over_Hz: float | None  # the first frequency whose peak speed exceeds the limit

    @property
    def exceeded(self) -> bool:
        return self.speeds["max_peak_speed_mps"] > self.limit_mps


def speed_check(what: str, freq_Hz: np.ndarray, displacement_m, limit_mps: float) -> SpeedCheck:
    """encoder_speeds of sines of amplitude ``displacement_m`` [m] at ``freq_Hz`` against the limit."""
    sp = encoder_speeds(freq_Hz, displacement_m)
    first = None
    if sp["max_peak_speed_mps"] > limit_mps:
        first = float(np.atleast_1d(np.asarray(freq_Hz, float))[np.argmax(sp["_peak"] > limit_mps)])
    return SpeedCheck(what, sp, limit_mps, first)


def predicted_speed_check(model, loop: str, amplitude: float, fs: float, f_lo: float, f_hi: float) -> SpeedCheck:
    """Before a test: the reference's speeds (closed loop) or the position the model predicts (open loop)."""
    f = np.linspace(f_lo, f_hi, 2001)
    vmax = model.rig.encoder_max_speed_m_per_s
    if loop == "closed":
        return speed_check("reference", f, amplitude, vmax)
    h = model_effects_response(model, f, fs) if model.effects else None
    if h is None:  # no effect, or none that the small-signal response holds
        h = model_linear_response(model, f, fs)
    return speed_check("position the model predicts", f, np.abs(h) * amplitude, vmax)


# ---- the tests' parameters ----------------------------------------------------------------------------


def _finite_positive(value, name: str, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}", parameter=name) from None
    if not math.isfinite(v) or v <= 0:
        raise InputError(f"{name} must be > 0 {unit}, got {v:g}", parameter=name)
    return v


def half_range(x: np.ndarray) -> float:
    """Amplitude of an excitation read from a record: (max - min) / 2 (offset-free)."""
    return float((np.max(x) - np.min(x)) / 2.0)


@dataclass(frozen=True)
class Sweep:
    """A linear sweep between f0_Hz and f1_Hz at rate_Hz_per_s, "up" (f0 -> f1) or "down"."""

    f0_Hz: float
    f1_Hz: float
    rate_Hz_per_s: float
    direction: str

    @property
    def start_Hz(self) -> float:
        return self.f0_Hz if self.direction == "up" else self.f1_Hz

    @property
    def slope_Hz_per_s(self) -> float:
        """Signed rate: the instantaneous frequency is start_Hz + slope_Hz_per_s t."""
        end = self.f1_Hz if self.direction == "up" else self.f0_Hz
        return math.copysign(self.rate_Hz_per_s, end - self.start_Hz)

    @property
    def f_lo(self) -> float:
        return min(self.f0_Hz, self.f1_Hz)

    @property
    def f_hi(self) -> float:
        return max(self.f0_Hz, self.f1_Hz)

    @property
    def duration_s(self) -> float:
        return abs(self.f1_Hz - self.f0_Hz) / self.rate_Hz_per_s


def chirp_sweep(f0_Hz: float, f1_Hz: float, rate_Hz_per_s: float, direction: str = "up") -> Sweep:
    """The checked sweep of a chirp test (frequencies >= 0 Hz and different, rate > 0 Hz/s)."""
    for name, v in (("f0_Hz", f0_Hz), ("f1_Hz", f1_Hz)):
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"{name} must be a frequency >= 0 Hz, got {v!r}", parameter=name)
    if f0_Hz == f1_Hz:
        raise InputError(f"f1_Hz must differ from f0_Hz, both are {f0_Hz:g} Hz", parameter=("f1_Hz", "f0_Hz"))
    rate = _finite_positive(rate_Hz_per_s, "rate_Hz_per_s", "Hz/s")
    if direction not in ("up", "down"):
        raise InputError(f"direction must be up or down, got {direction!r}", parameter="direction")
    return Sweep(f0_Hz, f1_Hz, rate, direction)


def check_nyquist(fs: float, frequencies_Hz: dict[str, float]) -> None:
    """InputError naming the first parameter whose frequency is above fs/2."""
    nyq = fs / 2.0
    for name, f in frequencies_Hz.items():
        if f > nyq:
            raise InputError(f"{name} = {f:g} Hz is above the Nyquist frequency {nyq:g} Hz (sampling at {fs:g} Hz)",
                             parameter=name)


def alias_risk(fs: float, frequencies_Hz: dict[str, float]) -> tuple[str, float] | None:
    """(parameter, frequency) of the highest frequency when it is above 0.3 fs (rich in aliases), else None."""
    name, f = max(frequencies_Hz.items(), key=lambda kv: kv[1])
    return (name, f) if f > ALIAS_WARN_FRACTION * fs else None


def chirp_amplitude(model, closed_loop: bool, amplitude: float | None) -> float:
    """The amplitude of a simulated chirp: the reference [m] closed loop (default 3e-6 m, Fig. 6.3)
    or the command [V] open loop (default 0.02 V); None takes the default."""
    if closed_loop:
        amp = DEFAULT_CLOSED_AMPLITUDE_M if amplitude is None else _finite_positive(amplitude, "amplitude_m",
                                                                                    "m (closed loop)")
        if amp > MAX_CLOSED_AMPLITUDE_M:
            raise InputError(f"amplitude_m {amp:g} m is beyond 10 mm: a closed-loop chirp's amplitude is the reference "
                             "in metres (3e-6 = 3 µm, Fig. 6.3)", parameter="amplitude_m")
        return amp
    amp = DEFAULT_OPEN_AMPLITUDE_V if amplitude is None else _finite_positive(amplitude, "amplitude_V", "V (open loop)")
    if amp > model.rig.dac_range_V:
        raise InputError(f"amplitude_V {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V",
                         parameter="amplitude_V")
    return amp


def check_prbs_options(order: int, bit_period_s: float, periods: int) -> None:
    """Order 2..31, bit period > 0 s, periods >= 1 (whole numbers)."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 2 <= order <= 31:
        raise InputError(f"order must be an integer between 2 and 31, got {order!r}", parameter="order")
    _finite_positive(bit_period_s, "bit_period_s", "s")
    if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) or periods < 1:
        raise InputError(f"periods must be an integer >= 1, got {periods!r}", parameter="periods")


def prbs_amplitude(model, amplitude_V: float) -> float:
    """The level [V] of a simulated PRBS: > 0 and within the DAC's range."""
    amp = _finite_positive(amplitude_V, "amplitude_V", "V")
    if amp > model.rig.dac_range_V:
        raise InputError(f"amplitude_V {amp:g} V is beyond the DAC's ±{model.rig.dac_range_V:g} V",
                         parameter="amplitude_V")
    return amp


def prbs_samples_per_bit(bit_period_s: float, fs: float) -> tuple[int, bool]:
    """(samples per bit, whether the bit period is a whole number of samples at fs)."""
    n_bit_f = bit_period_s * fs
    n_bit = round(n_bit_f)
    if n_bit < 1:
        raise InputError(f"bit_period_s {bit_period_s:g} s is shorter than one sample at {fs:g} Hz",
                         parameter="bit_period_s")
    return int(n_bit), abs(n_bit_f - n_bit) <= 1e-6


# ---- checks of a record --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordChecks:
    """What a test record shows about the encoder's speed and the flexure's linear range."""

    limit_mps: float  # the encoder's
    max_speed_mps: float | None  # None for a generic record (not checked)
    speed_source: str  # "true velocity" or "encoder position's sample-to-sample speed"
    max_abs_position_m: float
    generic: bool

    @property
    def over_speed(self) -> bool:
        return self.max_speed_mps is not None and self.max_speed_mps > self.limit_mps

    @property
    def beyond_linear_range(self) -> bool:
        return not self.generic and self.max_abs_position_m > LINEAR_RANGE_M


def record_checks(rec, limit_mps: float, generic: bool) -> RecordChecks:
    """The record's largest speed (its velocity column, else the encoder's steps) and |position|."""
    xmax = float(np.max(np.abs(rec.position_m)))
    source = "true velocity" if rec.has_column("velocity_mps") else "encoder position's sample-to-sample speed"
    if generic:
        return RecordChecks(limit_mps, None, source, xmax, True)
    if rec.has_column("velocity_mps"):
        v = float(np.max(np.abs(rec.column("velocity_mps"))))
    else:
        x = rec.position_m
        v = float(np.max(np.abs(np.diff(x))) * rec.sample_rate_Hz) if x.size > 1 else 0.0
    return RecordChecks(limit_mps, v, source, xmax, False)


# ---- chirp analysis ------------------------------------------------------------------------------------


@dataclass
class ChirpResult:
    """A chirp record analysed: FRF estimates, resonances, and what the record shows besides.

    Closed loop: ``estimate`` is position / reference [m/m], ``plant`` the indirect position /
    voltage [m/V]; open loop both are position / voltage. ``resonances`` are the plant's.
    """

    loop: str  # "open" or "closed"
    sweep: Sweep
    amplitude: float  # of the reference [m] closed loop, of the command [V] open loop
    sample_rate_Hz: float
    n_samples: int
    duration_s: float
    source: str  # the record's file (or name)
    segment_s: float
    estimate: Estimate
    plant: Estimate
    resonances: list[Resonance]
    closed_loop_resonances: list[Resonance] | None
    checks: RecordChecks
    encoder: dict  # the JSON's "encoder" entry
    speed_checks: list[SpeedCheck]
    coherence_gap: CoherenceGap | None  # of the plant estimate
    harmonics: list[Harmonic]
    generic: bool
    time_s: np.ndarray = field(repr=False)
    voltage_V: np.ndarray = field(repr=False)
    position_m: np.ndarray = field(repr=False)
    reference_m: np.ndarray | None = field(repr=False)
    overlays: list = field(repr=False, default_factory=list)  # the model's plant responses
    closed_loop_overlays: list = field(repr=False, default_factory=list)  # the model's own loop

    @property
    def amplitude_unit(self) -> str:
        return "m" if self.loop == "closed" else "V"

    @property
    def duration_mismatch(self) -> bool:
        """The record's length does not fit the sweep (the frequency axis then assumes it starts at t = 0)."""
        expected = self.sweep.duration_s
        return abs(self.duration_s - expected) > max(1.0, 0.05 * expected)

    def to_dict(self) -> dict:
        """The keys of the JSON of ``nanocal chirp-test`` that the analysis computes, in its order (the
        command adds what it knows besides: seed, data_file, simulated and the FRF files it writes)."""
        s = self.sweep
        d = {"loop": self.loop, "f0_Hz": float(s.f0_Hz), "f1_Hz": float(s.f1_Hz), "rate_Hz_per_s": s.rate_Hz_per_s,
             "direction": s.direction, f"amplitude_{self.amplitude_unit}": self.amplitude,
             "resonances_hz": [float(q.frequency_Hz) for q in self.resonances],
             "resonances": resonance_rows(self.resonances), "n_samples": int(self.n_samples),
             "sample_rate_Hz": float(self.sample_rate_Hz), "duration_s": float(self.duration_s),
             "estimator": self.estimate.estimator, "segment_s": self.segment_s,
             "frequency_resolution_Hz": self.estimate.resolution_Hz, "analysed_band_Hz": self.plant.band_Hz,
             "averages": self.plant.averages, "coherence_is_evidence": self.plant.coherence_is_evidence,
             "frf_unit": "m/m" if self.loop == "closed" else "m/V", "encoder": dict(self.encoder),
             "max_abs_position_m": self.checks.max_abs_position_m}
        if self.loop == "closed":
            d.update(closed_loop_resonances=resonance_rows(self.closed_loop_resonances),
                     closed_loop_resonances_hz=[float(q.frequency_Hz) for q in self.closed_loop_resonances])
        return d

    def figures(self) -> list:
        """time_response, frf and (closed loop) plant_frf, as nanocal.plotting.FigureItem."""
        s, t, u, x, r = self.sweep, self.time_s, self.voltage_V, self.position_m, self.reference_m
        if self.loop == "closed":
            rows = [("position [µm]", [(r * 1e6, "r-", "reference"), (x * 1e6, "b-", "position (encoder)")]),
                    ("error [µm]", [((r - x) * 1e6, "k-", "reference - position")]),
                    ("voltage [V]", [(u, "g-", "command")])]
            title = f"Closed-loop chirp, amplitude {self.amplitude * 1e6:.4g} µm, {s.rate_Hz_per_s:g} Hz/s (Fig. 6.2)"
            return [chirp_time_figure(t, rows, s.start_Hz, s.slope_Hz_per_s, title),
                    frf_figure("frf", "Closed-loop frequency response position / reference", self.estimate, "m/m",
                               self.closed_loop_resonances, self.closed_loop_overlays),
                    frf_figure("plant_frf", "Plant frequency response position / voltage (indirect)", self.plant, "m/V",
                               self.resonances, self.overlays)]
        rows = [("voltage [V]", [(u, "r-", "command")]), ("position [µm]", [(x * 1e6, "b-", "position (encoder)")])]
        title = f"Open-loop chirp, amplitude {self.amplitude:g} V, {s.rate_Hz_per_s:g} Hz/s (Fig. 6.10)"
        return [chirp_time_figure(t, rows, s.start_Hz, s.slope_Hz_per_s, title),
                frf_figure("frf", "Open-loop frequency response position / voltage", self.estimate, "m/V",
                           self.resonances, self.overlays)]


def _chirp_encoder(checks: RecordChecks, main: Estimate, sweep: Sweep, loop: str, amp: float,
                   generic: bool) -> tuple[dict, list[SpeedCheck]]:
    """The JSON's "encoder" entry and the speed checks: the reference (closed loop) along the sweep,
    the position |H| x amplitude over the analysed part of the band."""
    vmax = checks.limit_mps
    enc: dict[str, Any] = {"limit_mps": vmax, "record_max_speed_mps": checks.max_speed_mps}
    out: list[SpeedCheck] = []
    if generic:
        return enc, out
    f = main.frf.frequency_Hz
    band = (f >= sweep.f_lo) & (f <= sweep.f_hi) & main.usable
    if loop == "closed":
        c = speed_check("reference", np.linspace(sweep.f_lo, sweep.f_hi, 2001), amp, vmax)
        enc["reference"] = public_speeds(c.speeds)
        out.append(c)
    if band.any():
        c = speed_check("position (|H| × amplitude from the estimate)", f[band], main.frf.magnitude[band] * amp, vmax)
        enc["position"] = public_speeds(c.speeds)
        out.append(c)
    return enc, out


def analyse_chirp(record, model, *, f0_Hz: float, f1_Hz: float, rate_Hz_per_s: float, direction: str = "up",
                  amplitude: float | None = None, generic: bool = False) -> ChirpResult:
    """FRF and resonances of a chirp record (chapter 6); its loop is the record's kind.

    record: an open-loop (time_s, voltage_V, position_m) or closed-loop (with reference_m)
    nanocal.records.Record of the sweep f0_Hz -> f1_Hz at rate_Hz_per_s (``direction``), which
    starts at t = 0. amplitude: the sweep's amplitude (reference [m] or command [V]); None reads
    it from the record. generic: the record is not from the rig (no model overlays, no encoder
    or linear-range checks).
    """
    from nanocal.analysis.response import check_record

    sweep = chirp_sweep(f0_Hz, f1_Hz, rate_Hz_per_s, direction)
    check_record(record)  # a constant input, or a position that does not respond: no FRF to show
    loop, fs = record.kind, record.sample_rate_Hz
    x, u = record.position_m, record.voltage_V
    r = record.reference_m if loop == "closed" else None
    amp = float(amplitude) if amplitude is not None else half_range(r if loop == "closed" else u)
    L = chirp_segment_s(record.n_samples, fs)
    checks = record_checks(record, model.rig.encoder_max_speed_m_per_s, generic)
    f_lo, f_hi = sweep.f_lo, sweep.f_hi
    cl_res, overlays_cl = None, []
    if loop == "closed":
        main, plant = indirect_estimate(r, x, u, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
        cl_res = detect_resonances(main)
        ideal = None if generic else _model_closed_loop(model, r, fs)
        if ideal is not None:
            ie = chirp_estimate(r, ideal.position_m, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
            overlays_cl.append((np.where(main.usable, ie.frf.response, np.nan), "g--",
                                "model's loop, simulated ideal (same estimate)"))
    else:
        main = plant = chirp_estimate(u, x, fs, f_lo=f_lo, f_hi=f_hi, segment_s=L)
    resonances = detect_resonances(plant)
    overlays = [] if generic else _model_overlays(model, main.frf.frequency_Hz, fs)
    enc, speeds = _chirp_encoder(checks, main, sweep, loop, amp, generic)
    t = record.time_s
    return ChirpResult(
        loop=loop, sweep=sweep, amplitude=amp, sample_rate_Hz=float(fs), n_samples=int(record.n_samples),
        duration_s=float(record.duration_s), source=str(record.source), segment_s=L, estimate=main, plant=plant,
        resonances=resonances, closed_loop_resonances=cl_res, checks=checks, encoder=enc, speed_checks=speeds,
        coherence_gap=low_coherence(plant), harmonics=harmonic_pairs(resonances), generic=generic,
        time_s=t - t[0], voltage_V=u, position_m=x, reference_m=r, overlays=overlays,
        closed_loop_overlays=overlays_cl,
    )


def closed_loop_chirp(record, model, *, f0_Hz: float, f1_Hz: float, rate_Hz_per_s: float, direction: str = "up",
                      generic: bool = False) -> ChirpResult:
    """analyse_chirp of a closed-loop record (reference_m, position_m, voltage_V), the amplitude
    read from its reference; an open-loop record is refused (naming its file)."""
    if record.kind != "closed":
        raise InputError(f"{record.source}: an open-loop record (no reference_m column); the closed-loop chirp "
                         "analysis needs the reference")
    return analyse_chirp(record, model, f0_Hz=f0_Hz, f1_Hz=f1_Hz, rate_Hz_per_s=rate_Hz_per_s, direction=direction,
                         generic=generic)


def _record_and_model(record, model, generic: bool = False):
    """The record and the model of a library test: a Record or a record file's path, a StageModel or a
    model file's path (None: the thesis rig); another type is a TypeError that says what to pass."""
    from nanocal.model import as_model
    from nanocal.records import as_record

    return as_record(record, generic=generic), as_model(model, default=True)


def chirp_test(record, model=None, *, f0_Hz: float = 0.0, f1_Hz: float = 300.0, rate_Hz_per_s: float = 1.0,
               direction: str = "up", amplitude: float | None = None, generic: bool = False) -> ChirpResult:
    """The swept-sine test of chapter 6 on a measured record (``nanocal chirp-test`` of a measured record).

    record: a nanocal.records.Record of the sweep f0_Hz -> f1_Hz [Hz] at rate_Hz_per_s [Hz/s]
    (``direction`` "up" or "down"), starting at t = 0; open loop (time_s, voltage_V, position_m:
    the FRF position / voltage [m/V]) or closed loop (with reference_m: the FRF position /
    reference [m/m] and the plant's by the indirect estimate). model: the nanocal.model.StageModel
    for the encoder check and the overlays (None: nanocal.model.default_model()). amplitude: of
    the reference [m] or the command [V]; None reads it from the record (half its range).
    generic: the record is not from the rig. Returns a ChirpResult (``.resonances``,
    ``.estimate``, ``.plant``, ``.to_dict()``, ``.figures()``).
    """
    record, model = _record_and_model(record, model, generic)
    check_nyquist(record.sample_rate_Hz, {"f0_Hz": float(f0_Hz), "f1_Hz": float(f1_Hz)})
    return analyse_chirp(record, model, f0_Hz=f0_Hz, f1_Hz=f1_Hz, rate_Hz_per_s=rate_Hz_per_s, direction=direction,
                         amplitude=amplitude, generic=generic)


# ---- PRBS analysis ---------------------------------------------------------------------------------------


@dataclass
class PrbsResult:
    """A PRBS record analysed (open loop): the FRF position / voltage [m/V] and its resonances."""

    order: int
    bit_period_s: float
    amplitude_V: float
    sample_rate_Hz: float
    n_samples: int
    duration_s: float
    whole_bits: bool  # the bit period is a whole number of samples (else no periodic estimate)
    n_period: int  # samples per PRBS period (0: not periodic at this rate)
    n_whole_periods: int
    periodic: bool  # the periodic estimate was used (else Welch)
    estimate: Estimate
    resonances: list[Resonance]
    checks: RecordChecks
    coherence_gap: CoherenceGap | None
    harmonics: list[Harmonic]
    generic: bool
    time_s: np.ndarray = field(repr=False)
    voltage_V: np.ndarray = field(repr=False)
    position_m: np.ndarray = field(repr=False)
    overlays: list = field(repr=False, default_factory=list)

    @property
    def leftover_samples(self) -> int:
        """Samples after the last whole period (not used by the periodic estimate)."""
        return self.n_samples % self.n_period if self.n_period else 0

    def to_dict(self) -> dict:
        """The keys of the JSON of ``nanocal prbs-test`` that the analysis computes, in its order (the
        command adds periods, seed, data_file, simulated and the frf_file it writes)."""
        fs, est = self.sample_rate_Hz, self.estimate
        return {"loop": "open", "order": int(self.order), "bit_period_s": float(self.bit_period_s),
                "amplitude_V": self.amplitude_V,
                "resonances_hz": [float(q.frequency_Hz) for q in self.resonances],
                "resonances": resonance_rows(self.resonances), "n_samples": int(self.n_samples),
                "sample_rate_Hz": float(fs), "duration_s": float(self.duration_s),
                "period_s": self.n_period / fs if self.n_period else None, "estimator": est.estimator,
                "frequency_resolution_Hz": est.resolution_Hz, "analysed_band_Hz": est.band_Hz, "frf_unit": "m/V",
                "averages": est.averages, "coherence_is_evidence": est.coherence_is_evidence,
                "encoder": {"limit_mps": self.checks.limit_mps, "record_max_speed_mps": self.checks.max_speed_mps},
                "max_abs_position_m": self.checks.max_abs_position_m}

    def figures(self) -> list:
        """time_response and frf, as nanocal.plotting.FigureItem."""
        fs = self.sample_rate_Hz
        return [prbs_time_figure(self.time_s, self.voltage_V, self.position_m, self.n_period or int(fs), fs),
                frf_figure("frf", "PRBS frequency response position / voltage", self.estimate, "m/V",
                           self.resonances, self.overlays)]


def analyse_prbs(record, model, *, order: int, bit_period_s: float, amplitude_V: float | None = None,
                 generic: bool = False) -> PrbsResult:
    """FRF and resonances of an open-loop PRBS record (section 6.3) of the given order and bit period.

    The periodic estimate needs a bit period of a whole number of samples and two or more whole
    periods (the first is dropped as the transient); otherwise Welch with one-period segments.
    The search is limited to the PRBS's main lobe (below 1/bit period). amplitude_V: the level
    [V]; None reads it from the record. generic: not from the rig (no overlays, no encoder floor).
    """
    from nanocal.analysis.response import check_record

    check_prbs_options(order, bit_period_s, 1)
    check_record(record)  # a position that does not respond to the PRBS: its "resonances" would be noise
    fs = record.sample_rate_Hz
    u, x = record.voltage_V, record.position_m
    amp = float(amplitude_V) if amplitude_V is not None else half_range(u)
    n_bit, whole = prbs_samples_per_bit(bit_period_s, fs)
    n_period = (2 ** order - 1) * n_bit if whole else 0
    checks = record_checks(record, model.rig.encoder_max_speed_m_per_s, generic)
    est = None
    if n_period:
        est = periodic_estimate(u, x, fs, n_period, None if generic else model.rig.encoder_resolution_m)
    periodic = est is not None
    if est is None:  # fewer than two periods: Welch with three half-record segments (one period as a
        # single segment would make the coherence 1 by construction); otherwise quarter-record ones
        seg = (u.size // 4 * 2 / fs) if n_period and n_period <= u.size else max(u.size / fs / 4, 256 / fs)
        est = welch_estimate(u, x, fs, seg)
    if n_period:  # the main lobe of the PRBS spectrum only (below the first null at 1/T_b)
        est.usable &= est.frf.frequency_Hz < fs / n_bit
    resonances = detect_resonances(est)
    t = record.time_s
    return PrbsResult(
        order=int(order), bit_period_s=float(bit_period_s), amplitude_V=amp, sample_rate_Hz=float(fs),
        n_samples=int(record.n_samples), duration_s=float(record.duration_s), whole_bits=whole, n_period=n_period,
        n_whole_periods=u.size // n_period if n_period else 0, periodic=periodic, estimate=est,
        resonances=resonances, checks=checks, coherence_gap=low_coherence(est), harmonics=harmonic_pairs(resonances),
        generic=generic, time_s=t - t[0], voltage_V=u, position_m=x,
        overlays=[] if generic else _model_overlays(model, est.frf.frequency_Hz, fs),
    )


def prbs_test(record, model=None, *, order: int = 10, bit_period_s: float = 0.002, amplitude_V: float | None = None,
              generic: bool = False) -> PrbsResult:
    """The open-loop PRBS test of section 6.3 on a measured record (``nanocal prbs-test`` of a measured record).

    record: an open-loop nanocal.records.Record (time_s, voltage_V, position_m) of a
    maximum-length PRBS of the given order (period 2^order - 1 bits) and bit period [s]; a
    closed-loop record is refused. model: the nanocal.model.StageModel for the encoder floor and
    the overlays (None: nanocal.model.default_model()). amplitude_V: the PRBS level [V]; None
    reads it from the record. Returns a PrbsResult (``.resonances``, ``.estimate``,
    ``.to_dict()``, ``.figures()``): the FRF position / voltage [m/V].
    """
    record, model = _record_and_model(record, model, generic)
    if record.kind != "open":
        raise InputError(f"{record.source}: a closed-loop record; the PRBS test analyses open-loop records "
                         "(time_s, voltage_V, position_m) — section 6.3 applied the PRBS without control")
    check_prbs_options(order, bit_period_s, 1)
    prbs_samples_per_bit(bit_period_s, record.sample_rate_Hz)
    return analyse_prbs(record, model, order=order, bit_period_s=bit_period_s, amplitude_V=amplitude_V,
                        generic=generic)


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
