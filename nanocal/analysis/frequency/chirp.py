"""The chirp test (chapter 6): ``analyse_chirp``, ``chirp_test`` and its result (nanocal.analysis.frequency)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nanocal.errors import InputError
from nanocal.analysis.frequency.estimates import (CoherenceGap, Estimate, Harmonic, Resonance, chirp_estimate,
    chirp_segment_s, detect_resonances, harmonic_pairs, indirect_estimate, low_coherence, resonance_rows)
from nanocal.analysis.frequency.figures import chirp_time_figure, frf_figure
from nanocal.analysis.frequency.model import SpeedCheck, _model_closed_loop, _model_overlays, public_speeds, speed_check
from nanocal.analysis.frequency.params import RecordChecks, Sweep, check_nyquist, chirp_sweep, half_range, record_checks

__all__ = ["ChirpResult", "analyse_chirp", "closed_loop_chirp", "chirp_test"]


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
    low_snr: str | None = None  # the warning of a record accepted although it fails the response test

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
                  amplitude: float | None = None, generic: bool = False, accept_low_snr: bool = False) -> ChirpResult:
    """FRF and resonances of a chirp record (chapter 6); its loop is the record's kind.

    record: an open-loop (time_s, voltage_V, position_m) or closed-loop (with reference_m)
    nanocal.records.Record of the sweep f0_Hz -> f1_Hz at rate_Hz_per_s (``direction``), which
    starts at t = 0. amplitude: the sweep's amplitude (reference [m] or command [V]); None reads
    it from the record. generic: the record is not from the rig (no model overlays, no encoder
    or linear-range checks). accept_low_snr: a position the response test cannot tell from noise is
    analysed, with a warning (``low_snr``), not refused.
    """
    from nanocal.analysis.response import check_record

    sweep = chirp_sweep(f0_Hz, f1_Hz, rate_Hz_per_s, direction)
    low_snr = check_record(record, accept_low_snr)  # a position that does not respond: no FRF to show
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
        closed_loop_overlays=overlays_cl, low_snr=low_snr,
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
               direction: str = "up", amplitude: float | None = None, generic: bool = False,
               accept_low_snr: bool = False) -> ChirpResult:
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
                         amplitude=amplitude, generic=generic, accept_low_snr=accept_low_snr)
