"""Frequency-response estimates from records: H1 = S_uy / S_uu with coherence, resonance peaks.

Plain functions over arrays; spectra by scipy.signal (Welch averaging, Hann window).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FRF:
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
