"""The PRBS test (section 6.3): ``analyse_prbs``, ``prbs_test`` and its result (nanocal.analysis.frequency)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nanocal.errors import InputError
from nanocal.analysis.frequency.chirp import _record_and_model
from nanocal.analysis.frequency.estimates import (CoherenceGap, Estimate, Harmonic, Resonance, detect_resonances,
    harmonic_pairs, low_coherence, periodic_estimate, resonance_rows, welch_estimate)
from nanocal.analysis.frequency.figures import frf_figure, prbs_time_figure
from nanocal.analysis.frequency.model import _model_overlays
from nanocal.analysis.frequency.params import (RecordChecks, check_prbs_options, half_range, prbs_samples_per_bit,
    record_checks)

__all__ = ["PrbsResult", "analyse_prbs", "prbs_test"]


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
    low_snr: str | None = None  # the warning of a record accepted although it fails the response test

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


def repeating_order(u, n_bit: int, orders=range(2, 21)) -> int | None:
    """The order whose PRBS period ((2^order - 1) bits of n_bit samples) the input repeats with, sample for sample,
    over at least two periods; None when no order's does (a record shorter than two periods of every order, or
    an input that is not a periodic PRBS)."""
    u = np.asarray(u, dtype=float)
    scale = float(np.max(np.abs(u))) or 1.0
    for n in orders:
        p = (2 ** n - 1) * n_bit
        if 2 * p > u.size:
            break
        if np.max(np.abs(u[p:] - u[:-p])) <= 1e-9 * scale:
            return n
    return None


def _check_period(source: str, u, n_bit: int, order: int, bit_period_s: float) -> None:
    """Refuse a record whose input repeats with another PRBS order's period than ``order`` (its FRF at the
    wrong period is leakage, and the "resonances" in it are not the stage's)."""
    found = repeating_order(u, n_bit)
    if found is not None and found != order:
        p = (2 ** found - 1) * n_bit
        raise InputError(f"{source}: its voltage_V repeats every {p} samples, the period of a PRBS of order {found} "
                         f"at bit_period_s = {bit_period_s:g} s, not of order {order}; pass order {found}",
                         parameter="order")


def analyse_prbs(record, model, *, order: int, bit_period_s: float, amplitude_V: float | None = None,
                 generic: bool = False, accept_low_snr: bool = False) -> PrbsResult:
    """FRF and resonances of an open-loop PRBS record (section 6.3) of the given order and bit period.

    The periodic estimate needs a bit period of a whole number of samples and two or more whole
    periods (the first is dropped as the transient); otherwise Welch with one-period segments.
    The search is limited to the PRBS's main lobe (below 1/bit period). amplitude_V: the level
    [V]; None reads it from the record. generic: not from the rig (no overlays, no encoder floor).
    accept_low_snr: a position the response test cannot tell from noise is analysed, with a warning
    (``low_snr``), not refused.
    """
    from nanocal.analysis.response import check_record

    check_prbs_options(order, bit_period_s, 1)
    low_snr = check_record(record, accept_low_snr)  # a position that does not respond: its "resonances" are noise
    fs = record.sample_rate_Hz
    u, x = record.voltage_V, record.position_m
    amp = float(amplitude_V) if amplitude_V is not None else half_range(u)
    n_bit, whole = prbs_samples_per_bit(bit_period_s, fs)
    if whole:
        _check_period(record.source, u, n_bit, order, bit_period_s)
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
        overlays=[] if generic else _model_overlays(model, est.frf.frequency_Hz, fs), low_snr=low_snr,
    )


def prbs_test(record, model=None, *, order: int = 10, bit_period_s: float = 0.002, amplitude_V: float | None = None,
              generic: bool = False, accept_low_snr: bool = False) -> PrbsResult:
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
                        generic=generic, accept_low_snr=accept_low_snr)
