"""Where the gap lies: the residual's spectrum and peaks, the residual force against position and
velocity, by time. The evidence seeds every candidate's start and is the report's figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nanocal.analysis.diagnose.data import Segment, _plant_stiffness
from nanocal.model import StageModel

__all__ = ["Evidence", "MAIN_MODE_BAND", "gather_evidence"]


MAIN_MODE_BAND = math.log(1.2)  # residual peaks within a factor 1.2 of the main mode seed no resonance


@dataclass
class Evidence:
    """Where the residual lies: by frequency, by position and velocity, by time. The candidates take
    their starting values from it (each its own regression on x, v and the residual force)."""

    residual_peaks_Hz: list[float]
    max_current_A: float
    max_abs_x: float
    rms_x: float
    k_small: float  # the model's small-signal stiffness the evidence was computed with
    frac_positive: float
    excited_band_Hz: tuple[float, float]
    sample_rate_Hz: float
    x: np.ndarray  # the measured position of every record, concatenated
    v: np.ndarray  # its numerical derivative
    residual_force_N: np.ndarray  # -(m e'' + c e' + k e), e = measured - simulated: the force the model misses
    by_frequency: dict = field(default_factory=dict)
    by_position: dict = field(default_factory=dict)
    by_velocity: dict = field(default_factory=dict)
    by_time: dict = field(default_factory=dict)
    u: np.ndarray | None = None  # the input of every record [V], concatenated as x
    lengths: tuple[int, ...] = ()  # the records' lengths in x, v and u
    model_effects: tuple = ()  # the effects of the model the evidence was computed with


MIN_PEAK_BINS = 4  # a residual peak lies at least this many Welch bins above 0 Hz


def _welch_size(n: int) -> int:
    return int(min(max(256, n // 16), 8192))


def _residual_peaks(model: StageModel, f: np.ndarray, pe: np.ndarray, pu: np.ndarray, fs: float):
    """(the peaks of the residual spectrum within the excited band, strongest first; the band)."""
    from scipy import signal

    # excited band: where the input's spectrum is within 30 dB of its typical level (a strong slow
    # sine must not hide the broadband part)
    ref = np.quantile(pu[f > 1.0], 0.75) if (f > 1.0).any() else np.max(pu)
    band = pu > 1e-3 * ref
    f_lo = float(f[band][0]) if band.any() else 0.0
    f_hi = float(f[band][-1]) if band.any() else fs / 2
    # a peak needs a few frequency bins below it to be resolved (else it is the spectrum's slope towards 0 Hz:
    # the drift of an integrating plant's residual, not a mode)
    sel = band & (f > max(1.0, MIN_PEAK_BINS * (f[1] - f[0] if f.size > 1 else 0.0)))
    peaks = []
    if sel.sum() > 5:
        db = 10 * np.log10(np.where(sel, pe, np.nan) + 1e-300)
        db_s = np.where(sel, db, np.nanmin(db[sel]))
        idx, prop = signal.find_peaks(db_s, prominence=6.0)
        order = np.argsort(-prop["prominences"])
        # a peak at the main mode is that mode's own mismatch (m, c, k), not a second mode
        f_main = model.linear.characteristic_rate_rad_s / (2 * math.pi)
        peaks = [float(f[idx[i]]) for i in order if abs(math.log(f[idx[i]] / f_main)) > MAIN_MODE_BAND][:5]
    return peaks, (f_lo, f_hi)


def _residual_force(model: StageModel, segs: list[Segment], yhat: list[np.ndarray]):
    """(x, v, the residual force) over all records: -(m e'' + c e' + k e) with e = y - yhat, the model's
    own dynamics applied to the output error (the force missing from the model, to first order)."""
    lin = model.linear
    k_small = _plant_stiffness(model)
    xs, vs, res_f = [], [], []
    for s, yh in zip(segs, yhat):
        T = 1.0 / s.fs
        e = s.y - yh
        ve = np.gradient(e, T)
        ae = np.gradient(ve, T)
        # m y'' + c y' + F_s(y) + F_extra = F for the truth, the same without F_extra for the model:
        # m e'' + c e' + k e = -F_extra to first order; r is F_extra (spring excess, friction, ...)
        r = -(lin.mass_kg * ae + lin.damping_Ns_per_m * ve + k_small * e)
        xs.append(s.y)
        vs.append(np.gradient(s.y, T))
        res_f.append(r)
    return np.concatenate(xs), np.concatenate(vs), np.concatenate(res_f)


def _by_position(x: np.ndarray, rf: np.ndarray) -> dict:
    """The mean residual force in ten position bins (equal counts)."""
    edges = np.quantile(x, np.linspace(0, 1, 11)) if x.size > 20 else np.array([x.min(), x.max()])
    centres, mean = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel_b = (x >= lo) & (x <= hi)
        if sel_b.any():
            centres.append(float(0.5 * (lo + hi)))
            mean.append(float(np.mean(rf[sel_b])))
    return {"x_centres_m": centres, "mean_residual_force_N": mean}


def gather_evidence(model: StageModel, segs: list[Segment], yhat: list[np.ndarray]) -> Evidence:
    """Where the residual lies, and what the candidates start from."""
    from scipy import signal

    fs = segs[0].fs
    # frequency: residual spectrum against the output spectrum (Welch), excited band of the input
    e_all = np.concatenate([s.y - yh for s, yh in zip(segs, yhat)])
    u_all = np.concatenate([s.u for s in segs])
    nper = _welch_size(e_all.size)
    f, pe = signal.welch(e_all, fs, nperseg=min(nper, e_all.size))
    _, pu = signal.welch(u_all, fs, nperseg=min(nper, u_all.size))
    peaks, band = _residual_peaks(model, f, pe, pu, fs)
    # position / velocity: the residual force, binned by the measured position and the velocity's sign
    x, v, rf = _residual_force(model, segs, yhat)
    e_rms_t = [float(np.sqrt(np.mean(c**2))) for c in np.array_split(e_all, 10)]
    return Evidence(
        residual_peaks_Hz=peaks, max_current_A=float(np.max(np.abs(u_all)) * model.linear.amplifier_gain_A_per_V),
        max_abs_x=float(np.max(np.abs(x))), rms_x=float(np.sqrt(np.mean(x**2))), k_small=_plant_stiffness(model),
        frac_positive=float(np.mean(x > 0)), excited_band_Hz=band, sample_rate_Hz=fs, x=x, v=v, residual_force_N=rf,
        by_frequency={"frequency_Hz": f, "residual_psd": pe, "peaks_Hz": peaks},
        by_position=_by_position(x, rf),
        by_velocity={"mean_residual_force_positive_v_N": float(np.mean(rf[v > 0])) if (v > 0).any() else 0.0,
                     "mean_residual_force_negative_v_N": float(np.mean(rf[v < 0])) if (v < 0).any() else 0.0},
        by_time={"segment_rms_m": e_rms_t}, u=u_all, lengths=tuple(int(s.y.size) for s in segs),
        model_effects=tuple(model.effects),
    )


def _regression(ev: Evidence, g: np.ndarray, where: np.ndarray | None = None) -> float:
    """The least-squares factor of the residual force on g (over `where`): the size of a force shaped g."""
    rf = ev.residual_force_N if where is None else ev.residual_force_N[where]
    return float(np.dot(rf, g) / np.dot(g, g)) if np.dot(g, g) > 0 else 0.0
