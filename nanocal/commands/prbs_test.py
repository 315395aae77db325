"""`nanocal prbs-test`: the open-loop maximum-length PRBS test of section 6.3.

``run`` simulates the PRBS on the rig, or analyses a measured open-loop record (``measured``),
estimates the frequency response position / voltage [m/V] (periodic H1 on the PRBS lines,
nanocal.analysis.frequency.analyse_prbs) and lists the resonances; or, with ``export_only``,
writes the excitation for the real rig (Appendix B's structure with time, plus a CSV).
Section 6.3 applied the PRBS without control: open loop only.

``report_sections`` puts a PRBS analysis into a report.
"""

from __future__ import annotations

from pathlib import Path

from nanocal.analysis import frequency as fq
from nanocal.commands import _excitation as ex
from nanocal.commands._common import (command, model_input, place, read_records, reading_report,
                                      refuse_reading_options)
from nanocal.errors import InputError
from nanocal.progress import Progress, notify

__all__ = ["report_sections", "run"]


@command()
def run(
    *, measured: Path | None, order: int, bit_period: float, amplitude: float, periods: int, out: Path | None,
    export_only: Path | None, generic: bool, mat_columns: str | None, model_file: Path | None, seed: int,
    report_dir: Path | None, argv: list[str], progress: Progress | None = None, no_report: bool = False,
    reading: dict | None = None,
    accept_low_snr: bool = False,
) -> dict:
    """Open-loop maximum-length PRBS test (section 6.3): simulate, analyse a record, or export it.

    Defaults for the CLI: order 10, bit period 0.002 s, amplitude 0.05 V, 4 periods. ``reading``: the
    reading options of the measured record (commands._common.READING_DEFAULTS).
    """
    from nanocal import records, signals
    from nanocal.report.run import Run

    ex.check_exclusive(measured, out, export_only)
    fq.check_prbs_options(order, bit_period, periods)
    model, inputs = model_input(model_file)
    if accept_low_snr and measured is None:
        raise InputError("accept_low_snr applies to a measured record (pass measured): a simulated one always "
                         "responds", parameter=("accept_low_snr", "measured"))
    rec = None
    if measured is None:
        refuse_reading_options(reading, mat_columns, "without --measured the record is simulated or exported")
    if measured is not None:
        (rec,) = read_records([Path(measured)], "auto", generic=generic, mat_columns=mat_columns, reading=reading,
                              model=model)
        inputs = [Path(measured), *inputs]
        if rec.kind != "open":
            raise InputError(f"{measured}: a closed-loop record; prbs-test analyses open-loop records "
                             "(time_s, voltage_V, position_m) — section 6.3 applied the PRBS without control")
        _check_two_levels(measured, rec.voltage_V)
        fs = rec.sample_rate_Hz
        amp = fq.half_range(rec.voltage_V)
    else:
        fs = model.rig.sample_rate_Hz
        amp = fq.prbs_amplitude(model, amplitude)
    fq.prbs_samples_per_bit(bit_period, fs)
    out, export = ex.check_destination(measured, out, export_only, "prbs", seed)

    options = dict(order=order, bit_period_s=bit_period, periods=periods, amplitude_V=amp,
                   measured=None if measured is None else str(measured),
                   export_only=None if export_only is None else str(export_only), generic=generic,
                   accept_low_snr=accept_low_snr)
    report = Run("prbs-test", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
                 inputs=inputs, options=options, outputs=ex.outputs(out, export_only), no_report=no_report)
    with report:
        base = {"loop": "open", "order": int(order), "bit_period_s": float(bit_period), "periods": int(periods),
                "amplitude_V": amp, "seed": seed}
        if rec is None:
            p = signals.prbs(order, bit_period, amp, fs, periods=periods, seed=seed)
            if export is not None:
                return _export(report, p, fs, bit_period, base, *export)
            from nanocal.sim.plant import simulate_open_loop

            notify(progress, "prbs-test: simulating the PRBS", 0.0)
            sim = simulate_open_loop(model, p.signal, seed=seed)
            rec = records.record_from_arrays(sim.to_columns(), kind="open", source=str(out))
            ex.write_sim_record(report, out, rec, "simulated open-loop PRBS record")
        notify(progress, "prbs-test: estimating the frequency response", 0.5)
        result = fq.analyse_prbs(rec, model, order=order, bit_period_s=bit_period, amplitude_V=amp, generic=generic,
                                  accept_low_snr=accept_low_snr)
        notify(progress, "prbs-test: writing the report", 0.8)
        results = report_sections(report, result)
        # a measured record: its own whole periods, and no seed (nothing random was drawn)
        results.update(periods=int(periods) if measured is None else int(result.n_whole_periods),
                       seed=seed if measured is None else None,
                       data_file=str(out if measured is None else Path(measured)), simulated=measured is None)
        results["reading"] = reading_report(report, [rec]) if measured is not None else []
        results = ex.finish(report, results)
    notify(progress, "prbs-test: done", 1.0)
    return results


#: the share of a PRBS record's voltage samples that must lie near its two levels (within 5 % of the span)
PRBS_LEVEL_SHARE = 0.8


def _check_two_levels(measured, u) -> None:
    """Refuse a measured record whose input is not a PRBS: a PRBS switches between two levels, so nearly every
    sample of voltage_V lies near its lowest or its highest value (a chirp or noise spreads over the span)."""
    import numpy as np

    lo, hi = float(np.min(u)), float(np.max(u))
    if not hi > lo:
        raise InputError(f"{measured}: voltage_V is constant ({lo:g} V); a PRBS record's input switches between two "
                         "levels")
    tol = 0.05 * (hi - lo)
    share = float(np.mean((np.abs(u - lo) <= tol) | (np.abs(u - hi) <= tol)))
    if share < PRBS_LEVEL_SHARE:
        raise InputError(f"{measured}: not a PRBS record: only {100 * share:.0f} % of its voltage_V samples lie at its "
                         f"two extreme levels ({lo:.4g} V and {hi:.4g} V), where a PRBS keeps nearly all of them; a "
                         "chirp is analysed by nanocal chirp-test --measured, any record by nanocal identify")


def _band_note(report, bit_period: float, fs: float) -> None:
    f3 = 0.443 / bit_period  # sinc^2 envelope -3 dB
    report.add_text("PRBS spectrum",
                    f"A PRBS of bit period {bit_period:g} s has the power envelope sinc²(f·T_b): -3 dB at {f3:.4g} Hz, "
                    f"first null at {1 / bit_period:.4g} Hz; Nyquist is {fs / 2:g} Hz.")


def _export(report, p, fs: float, bit_period: float, base: dict, mat: Path, csv: Path) -> dict:
    """--export-only: the PRBS for the rig (no simulation)."""
    n_period = p.bits_per_period * p.samples_per_bit
    _band_note(report, bit_period, fs)
    ex.export(report, mat, csv, p.time_s, p.signal, "voltage_V")
    ex.add_figure(report, fq.prbs_time_figure(p.time_s, p.signal, None, n_period, fs))
    results = dict(base, data_file=str(csv), mat_file=str(mat), resonances_hz=[], frf_file=None, export_only=True,
                   resonances=[], n_samples=int(p.signal.size), sample_rate_Hz=fs,
                   duration_s=float(p.signal.size / fs), period_s=n_period / fs)
    return ex.finish(report, results)


def report_sections(report, result: fq.PrbsResult) -> dict:
    """A PRBS analysis in a report: the spectrum note, its warnings, the figures, the resonance
    table and frf.csv. Returns result.to_dict() with frf_file filled in and the keys periods, seed,
    data_file and simulated (None) the caller fills, in the order of the command's JSON."""
    fs = result.sample_rate_Hz
    if not result.whole_bits:
        report.add_warning(f"--bit-period {result.bit_period_s:g} s is not a whole number of samples at {fs:g} Hz: "
                           "the periodic estimate is not possible, Welch is used")
    _band_note(report, result.bit_period_s, fs)
    if result.low_snr:
        report.add_warning(result.low_snr)
    ex.record_warnings(report, result.checks)
    n_period = result.n_period
    if not result.periodic:
        report.add_warning(f"the record holds {result.n_whole_periods} whole PRBS period(s) of "
                           f"{n_period / fs if n_period else 0:g} s: the periodic estimate needs two or more; Welch "
                           "was used (leakage, less accurate damping)")
    if not result.estimate.coherence_is_evidence:
        report.add_warning("the estimate averages a single segment"
                           + (" (two periods: the first is dropped as the transient)" if result.periodic else "")
                           + ": its coherence is 1 by construction and is no evidence of a response, so it is not "
                           "shown and no resonance is listed from it; use --periods 3 or more (a longer record)")
    if result.leftover_samples:
        report.add_warning(f"the record is not a whole number of PRBS periods ({result.n_samples} samples, period "
                           f"{n_period}); the samples after the last whole period are not used")
    ex.coherence_warning(report, result.coherence_gap, "estimate", "more --periods or a larger --amplitude help")
    ex.harmonic_warnings(report, result.harmonics)
    for item in result.figures():
        ex.add_figure(report, item)
    ex.resonance_table(report, "Resonances (position / voltage)", result.resonances, "m/V")
    frf_file = ex.write_frf(report, "frf.csv", result.estimate, "magnitude_m_per_V")
    ex.no_resonance_warning(report, result.resonances, result.estimate.coherence_is_evidence)
    results = place(result.to_dict(), "bit_period_s", periods=None)
    results = place(results, "amplitude_V", seed=None, data_file=None, simulated=None)
    return place(results, "resonances_hz", frf_file=None if frf_file is None else str(frf_file))
