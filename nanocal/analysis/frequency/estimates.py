"""The frequency-response estimates of the chapter 6 tests (H1, Welch, periodic, indirect for a closed loop), their
tuning, and the resonances found in them (nanocal.analysis.frequency)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MIN_PROMINENCE_DB", "MIN_COHERENCE", "INPUT_ENERGY_DB", "OUTPUT_SNR_DB", "ALIAS_WARN_FRACTION",
           "CHIRP_SEGMENT_FRACTION", "CHIRP_SEGMENT_MIN_S", "CHIRP_SEGMENT_MAX_S", "LOW_COHERENCE_WARN_FRACTION",
           "LINEAR_RANGE_M", "MAX_CLOSED_AMPLITUDE_M", "DEFAULT_CLOSED_AMPLITUDE_M", "DEFAULT_OPEN_AMPLITUDE_V",
           "FRF", "h1_estimate", "Resonance", "find_resonances", "Estimate", "chirp_segment_s", "chirp_estimate",
           "indirect_estimate", "periodic_estimate", "welch_estimate", "detect_resonances", "resonance_rows",
           "CoherenceGap", "low_coherence", "Harmonic", "harmonic_pairs"]


# ---- tuning (reasons in the package docstring, nanocal.analysis.frequency) -----------------------------------------------------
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

EXCITED_FRACTION = 0.01  # an FRF bin is excited when the input's PSD there is at least this fraction of its median
DEFAULT_CLOSED_AMPLITUDE_M = 3e-6  # Fig. 6.3
DEFAULT_OPEN_AMPLITUDE_V = 0.02  # keeps the 42 Hz peak within ~0.1 mm, the linear range


@dataclass(frozen=True)
class FRF:
    """A frequency response: frequencies [Hz], the complex response (output per input unit, e.g.
    m/V), the coherence [0, 1] at each and, from an H1 estimate, the input's power spectral density
    [input unit²/Hz] (None when not known)."""

    frequency_Hz: np.ndarray  # (F,)
    response: np.ndarray  # (F,) complex, output unit per input unit (e.g. m/V)
    coherence: np.ndarray  # (F,) in [0, 1]
    input_psd: np.ndarray | None = None  # (F,) [input unit²/Hz]

    def excited(self, fraction: float = EXCITED_FRACTION) -> np.ndarray:
        """The bins where the input has power: its PSD at least ``fraction`` of its median over the bins (a
        PRBS's spectral nulls, a multisine's gaps and the band a chirp never swept are left out: the response
        there is noise over a vanishing input). All bins when the input's spectrum is not known."""
        if self.input_psd is None:
            return np.ones(self.frequency_Hz.shape, dtype=bool)
        med = float(np.median(self.input_psd)) if self.input_psd.size else 0.0
        return self.input_psd >= fraction * med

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
    # each signal scaled to unit RMS first: a record in any units (up to the reader's limit) keeps its
    # spectra and their products within double precision; H is scaled back, the coherence has no unit
    su, sy = (float(np.std(a)) or 1.0 for a in (u, y))
    u, y = u / su, y / sy
    n = u.size
    nper = int(round(segment_s * fs_Hz)) if segment_s else max(256, n // 8)
    nper = min(nper, n)
    f, puu = signal.welch(u, fs_Hz, nperseg=nper)
    _, puy = signal.csd(u, y, fs_Hz, nperseg=nper)
    _, pyy = signal.welch(y, fs_Hz, nperseg=nper)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = puy / puu * (sy / su)  # scipy's csd(u, y) = E[conj(U) Y]: H1 = S_uy / S_uu
        coh = np.abs(puy) ** 2 / (puu * pyy)
    keep = f > 0
    return FRF(f[keep], h[keep], np.nan_to_num(coh[keep]), puu[keep] * su**2)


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
        if not 0.0 < r.damping_ratio < 1.0:  # an overdamped "mode" (or a fit gone astray) is no resonance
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
