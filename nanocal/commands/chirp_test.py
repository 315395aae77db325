"""`nanocal chirp-test`: the swept-sine test of chapter 6 (sections 6.0-6.2).

``run`` excites the stage (the simulated rig, or a measured record given with ``measured``),
estimates the frequency response (H1 with coherence, nanocal.analysis.frequency.analyse_chirp)
and lists the resonances found where the estimate is trustworthy; or, with ``export_only``,
writes the excitation for the real rig as the Simulink "structure with time" of Appendix B
(``X.time``, ``X.signals.values``) plus a CSV. Open loop the command voltage is swept [V];
closed loop (``closed_loop``, as Fig. 6.2) the position reference [m] runs through the
controller of Fig. 4.5 and the plant is estimated indirectly.

``report_sections`` puts a chirp analysis into a report; ``calibrate`` reuses it.
"""

from __future__ import annotations

from pathlib import Path

from nanocal.analysis import frequency as fq
from nanocal.commands import _excitation as ex
from nanocal.commands._common import (command, model_input, place, read_records, reading_report,
                                      refuse_reading_options, with_observer_force)
from nanocal.errors import Failure, InputError
from nanocal.progress import Progress, notify

__all__ = ["report_sections", "run"]


@command()
def run(
    *, measured: Path | None, closed_loop: bool, f0: float, f1: float, rate: float, direction: str,
    amplitude: float | None, out: Path | None, export_only: Path | None, generic: bool, mat_columns: str | None,
    model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str], progress: Progress | None = None,
    no_report: bool = False, reading: dict | None = None, observer_force: str | None = None,
    accept_low_snr: bool = False,
) -> dict:
    """Swept-sine test (chapter 6): simulate, analyse a measured record, or export the excitation.

    amplitude: metres of reference for a closed-loop chirp (default 3e-6 m, Fig. 6.3), volts at the
    amplifier input open loop (default 0.02 V); None takes the default. With `measured` the
    record's columns decide the loop and the amplitude is read from the record, which is read with
    the reading options ``reading`` (commands._common.READING_DEFAULTS). ``observer_force``
    ("commanded" or "applied", None: the model's) is the observer's input in a simulated
    closed-loop chirp, the only one that runs the controller.
    """
    from nanocal.report.run import Run

    ex.check_exclusive(measured, out, export_only)
    sweep = fq.chirp_sweep(f0, f1, rate, direction)
    model, inputs = model_input(model_file)
    if observer_force is not None and (measured is not None or export_only is not None or not closed_loop):
        raise InputError("--observer-force sets the controller of a closed-loop chirp on the simulator (--closed-loop, "
                         "without --measured or --export-only); for the model's loop beside a measured record, set "
                         "controller.observer_force in the --model file")
    model, observer_note = with_observer_force(model, observer_force)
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
        loop = rec.kind
        if closed_loop and loop != "closed":
            raise InputError(f"{measured}: --closed-loop given but this is an open-loop record (no reference_m column)")
        fs = rec.sample_rate_Hz
        amp = fq.half_range(rec.reference_m if loop == "closed" else rec.voltage_V)
    else:
        loop = "closed" if closed_loop else "open"
        fs = model.rig.sample_rate_Hz
        amp = fq.chirp_amplitude(model, closed_loop, amplitude)
    band = {"f0_Hz": float(f0), "f1_Hz": float(f1)}
    fq.check_nyquist(fs, band)
    alias = ex.alias_warning(fs, fq.alias_risk(fs, band))
    out, export = ex.check_destination(measured, out, export_only, "chirp", seed)

    amp_unit = "m" if loop == "closed" else "V"
    options = dict(loop=loop, f0_Hz=f0, f1_Hz=f1, rate_Hz_per_s=sweep.rate_Hz_per_s, direction=direction,
                   amplitude=amp, amplitude_unit=amp_unit, measured=None if measured is None else str(measured),
                   export_only=None if export_only is None else str(export_only), generic=generic,
                   accept_low_snr=accept_low_snr)
    simulated_loop = measured is None and export_only is None and loop == "closed"
    if simulated_loop:
        options["observer_force"] = model.controller.observer_force
    report = Run("chirp-test", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
                 inputs=inputs, options=options, outputs=ex.outputs(out, export_only), no_report=no_report)
    with report:
        if alias:
            report.add_warning(alias)
        if observer_note:
            report.add_warning(observer_note)
        base = {"loop": loop, "f0_Hz": float(f0), "f1_Hz": float(f1), "rate_Hz_per_s": sweep.rate_Hz_per_s,
                "direction": direction, f"amplitude_{amp_unit}": amp, "seed": seed}
        if export is not None:
            return _export(report, model, sweep, loop, amp, fs, base, *export)
        if rec is None:
            notify(progress, f"chirp-test: simulating the {loop}-loop chirp", 0.0)
            rec = _simulate(report, model, sweep, loop, amp, fs, seed, out)
        notify(progress, "chirp-test: estimating the frequency response", 0.5)
        result = fq.analyse_chirp(rec, model, f0_Hz=f0, f1_Hz=f1, rate_Hz_per_s=rate, direction=direction,
                                  amplitude=amp, generic=generic, accept_low_snr=accept_low_snr)
        notify(progress, "chirp-test: writing the report", 0.8)
        results = report_sections(report, result)
        results.update(seed=seed if measured is None else None, data_file=str(out if measured is None else Path(measured)),
                       simulated=measured is None,
                       observer_force=model.controller.observer_force if simulated_loop else None)
        results["reading"] = reading_report(report, [rec]) if measured is not None else []
        results = ex.finish(report, results)
    notify(progress, "chirp-test: done", 1.0)
    return results


def _simulate(report, model, sweep: fq.Sweep, loop: str, amp: float, fs: float, seed: int, out: Path):
    """The chirp on the simulated rig (nanocal.workflows.rig.simulated_chirp), written to out."""
    from nanocal.workflows.rig import simulated_chirp

    try:
        rec, saturated = simulated_chirp(model, sweep, loop, amp, fs, seed, source=str(out))
    except Failure as exc:
        raise Failure(f"chirp-test: {exc}; check the controller or lower --amplitude") from None
    if saturated:
        report.add_warning(f"the controller's command reached the DAC's ±{model.rig.dac_range_V:g} V: the loop "
                           "saturated and the response is not linear there; lower --amplitude")
    ex.write_sim_record(report, out, rec, f"simulated {loop}-loop chirp record")
    return rec


def _export(report, model, sweep: fq.Sweep, loop: str, amp: float, fs: float, base: dict, mat: Path,
            csv: Path) -> dict:
    """--export-only: the excitation for the rig, with the encoder speed the sweep is expected to reach."""
    from nanocal import signals

    ch = signals.chirp(sweep.f0_Hz, sweep.f1_Hz, sweep.rate_Hz_per_s, amp, fs, direction=sweep.direction)
    column = "reference_m" if loop == "closed" else "voltage_V"
    ex.export(report, mat, csv, ch.time_s, ch.signal, column)
    check = fq.predicted_speed_check(model, loop, amp, fs, sweep.f_lo, sweep.f_hi)
    warning = ex.encoder_warning(check)
    if warning:
        report.add_warning(warning)
    enc = {"limit_mps": check.limit_mps,
           ("reference" if loop == "closed" else "position_predicted_by_model"): fq.public_speeds(check.speeds)}
    fa, k = sweep.start_Hz, sweep.slope_Hz_per_s
    ex.add_figure(report, fq.chirp_time_figure(
        ch.time_s, [(f"{column}", [(ch.signal, "r-", column)])], fa, k,
        f"Exported {loop}-loop chirp {fa:g} -> {fa + k * ch.time_s[-1]:g} Hz at {sweep.rate_Hz_per_s:g} Hz/s"))
    results = dict(base, data_file=str(csv), mat_file=str(mat), resonances_hz=[], frf_file=None, export_only=True,
                   resonances=[], n_samples=int(ch.signal.size), sample_rate_Hz=fs, duration_s=float(ch.time_s[-1]),
                   encoder=enc)
    return ex.finish(report, results)


def report_sections(report, result: fq.ChirpResult) -> dict:
    """A chirp analysis in a report: its warnings, the time and FRF figures, the resonance tables,
    the FRF files (frf.csv; closed loop also plant_frf.csv) and the encoder check.

    Returns result.to_dict() with frf_file (and plant_frf_file) filled in and the keys seed,
    data_file and simulated (None) the caller fills, in the order of the command's JSON.
    """
    closed = result.loop == "closed"
    if result.duration_mismatch:
        s = result.sweep
        report.add_warning(
            f"{result.source} lasts {result.duration_s:.4g} s but a {s.f0_Hz:g} -> {s.f1_Hz:g} Hz sweep at "
            f"{s.rate_Hz_per_s:g} Hz/s lasts {s.duration_s:.4g} s: the equivalent-frequency axis and the analysed "
            "band assume the sweep starts at t = 0 (give the --f0/--f1/--rate/--direction of the test)"
        )
    if result.low_snr:
        report.add_warning(result.low_snr)
    ex.record_warnings(report, result.checks)
    figures = {item.name: item for item in result.figures()}
    ex.add_figure(report, figures["time_response"])
    if closed:
        ex.add_figure(report, figures["frf"])
        frf_file = ex.write_frf(report, "frf.csv", result.estimate, "magnitude_m_per_m")
        plant_file = ex.write_frf(report, "plant_frf.csv", result.plant, "magnitude_m_per_V")
        ex.resonance_table(report, "Closed-loop peaks (position / reference)", result.closed_loop_resonances, "m/m")
        ex.add_figure(report, figures["plant_frf"])
    else:
        frf_file = ex.write_frf(report, "frf.csv", result.estimate, "magnitude_m_per_V")
        ex.add_figure(report, figures["frf"])
    ex.resonance_table(report, "Resonances of the plant (position / voltage)", result.resonances, "m/V")
    ex.coherence_warning(report, result.coherence_gap, "estimate",
                         "a slower --rate (longer record) or a larger --amplitude helps")
    ex.harmonic_warnings(report, result.harmonics)
    if not result.generic:
        _encoder_section(report, result)
    if not result.plant.coherence_is_evidence:
        report.add_warning("the estimate averages a single Welch segment (a very short record): its coherence is 1 "
                           "by construction and is no evidence of a response, so no resonance is listed from it")
    ex.no_resonance_warning(report, result.resonances, result.plant.coherence_is_evidence)
    results = place(result.to_dict(), f"amplitude_{result.amplitude_unit}", seed=None, data_file=None)
    results = place(results, "resonances_hz", frf_file=None if frf_file is None else str(frf_file))
    results = place(results, "resonances", simulated=None)
    if closed:
        results = place(results, "max_abs_position_m", plant_frf_file=None if plant_file is None else str(plant_file))
    return results


def _encoder_section(report, result: fq.ChirpResult) -> None:
    """The encoder speed (eq. 6.1) along the sweep: the warnings and a note with the numbers."""
    for check in result.speed_checks:
        warning = ex.encoder_warning(check)
        if warning:
            report.add_warning(warning)
    report.add_text(
        "Encoder speed (eq. 6.1)",
        "A sine of amplitude Δx at f peaks at the speed 2π·f·Δx; eq. 6.1's 4·Δx·f is its mean speed over a "
        f"quarter period (2/π of the peak). The encoder's limit {result.checks.limit_mps:g} m/s applies to the "
        "instantaneous speed, so the check uses the peak speed; eq. 6.1's frequency limit 0.135/(4 Δx) is π/2 times "
        "too optimistic.\n" + "\n".join(f"{key}: {val}" for key, val in result.encoder.items()),
    )
