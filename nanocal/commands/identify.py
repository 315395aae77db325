"""`nanocal identify`: the linear model from an open-loop working record (section 6.3).

``run`` reads the working (and validation) record, calls nanocal.analysis.identify.identify,
writes the identified model file and the report folder, and returns the ``--json`` dict.
``report_sections`` puts an identification's texts, warnings, tables and figures into a report;
``calibrate`` reuses it for its identification stage.
"""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, model_input, place, place_before, read_records, reading_report
from nanocal.progress import Progress, notify

__all__ = ["THESIS_GAIN_WARNING", "report_sections", "run", "with_model_file"]

#: identify without --model (nanocal.analysis.identify's warning "thesis_gain", with the options to give another)
THESIS_GAIN_WARNING = ("no --model: m, c and k use the thesis rig's force constant kf kd = {gain:g} N/V; for your own "
                       "stage or drive: nanocal new-model --force-constant N_PER_V --out m.toml, then --model m.toml")


def with_model_file(results: dict, path: Path | None) -> dict:
    """The command's JSON with ``model_file`` (the model it wrote, None: none) where it has it."""
    return place(results, "uncertainty_white_noise", model_file=None if path is None else str(path))


@command()
def run(
    *,
    working: Path,
    validation: Path | None,
    keep_stiffness: bool,
    out: Path | None,
    intersample: str,
    generic: bool,
    mat_columns: str | None,
    model_file: Path | None,
    report_dir: Path | None,
    argv: list[str],
    offset: bool = False,
    keep_law: bool = False,
    unusual_stage: bool = False,
    accept_low_snr: bool = False,
    progress: Progress | None = None,
    no_report: bool = False,
    reading: dict | None = None,
) -> dict:
    """Identify the linear model from ``working`` (checked on ``validation``); write the model file
    (the input model with its linear part replaced; ``out`` or the report folder) and the report.

    The identified model's plant spring is linear (k x) unless ``keep_law`` (see
    nanocal.analysis.identify.identify). ``reading``: the reading options of both records
    (commands._common.READING_DEFAULTS)."""
    from nanocal.analysis.identify import check_intersample, identify
    from nanocal.report.run import Run

    intersample = check_intersample(str(getattr(intersample, "value", intersample)))
    from nanocal.commands._common import check_new_file

    check_new_file(out)
    notify(progress, "identify: reading the records", 0.0)
    files = [Path(working)] + ([Path(validation)] if validation is not None else [])
    model, model_inputs = model_input(model_file)
    recs = read_records(files, "open", generic=generic, mat_columns=mat_columns, reading=reading, model=model)
    options = dict(working=str(working), validation=None if validation is None else str(validation),
                   keep_stiffness=keep_stiffness, intersample=intersample, generic=generic, offset=offset,
                   keep_law=keep_law, unusual_stage=unusual_stage, out=None if out is None else str(out),
                   accept_low_snr=accept_low_snr)
    report = Run("identify", argv, report_dir=report_dir, model=model, model_file=model_file,
                 inputs=files + model_inputs, options=options, outputs=[("--out", out)], no_report=no_report)
    with report:
        notify(progress, "identify: fitting the model", 0.1)
        # no --model: the library's default (the thesis rig), and its note that the thesis's kf kd was used
        result = identify(recs[0], model if model_file is not None else None,
                          recs[1] if validation is not None else None, intersample=intersample,
                          generic=generic, keep_stiffness=keep_stiffness, offset=offset, keep_law=keep_law,
                          unusual_stage=unusual_stage, accept_low_snr=accept_low_snr)
        notify(progress, "identify: writing the report", 0.7)
        results = result.to_dict()
        saved = _save_model(report, result.model.with_provenance(**report.provenance()), out)
        results = with_model_file(results, saved)
        report_sections(report, result)
        results["reading"] = reading_report(report, recs)
        report.results = {k: v for k, v in results.items() if k not in ("report", "warnings")}
        report.finish()
    notify(progress, "identify: done", 1.0)
    return place_before(results, "warnings", report=report.report) | {"warnings": list(report.warnings)}


def _save_model(run, model, out: Path | None) -> Path | None:
    """Write the identified model to ``out`` or into the report; the path it will have (None: no
    ``out`` and no report)."""
    if out is not None:
        model.save(run.stage_output(out, "identified stage model"))  # published when the run completes
        return Path(out)
    if not run.writes_report:
        return None
    model.save(run.path_for("identified_model.toml"))
    run.add_output(run.path_for("identified_model.toml"), "identified stage model")
    return run.final_path_for("identified_model.toml")


def report_sections(run, result) -> None:
    """An identification (nanocal.analysis.identify.IdentifyResult) in a report: notes on the
    model update and the physical values, the warnings, the tables and the figures."""
    warnings = result.warnings_by_topic
    if "thesis_gain" in warnings:  # said with the command's options
        run.add_warning(THESIS_GAIN_WARNING.format(gain=result.input_model.linear.gain_N_per_V))
    for topic in ("low_snr", "validation_low_snr"):  # accept_low_snr: the record fails the response test
        if topic in warnings:
            run.add_warning(warnings[topic])
    if "start" in warnings:
        run.add_warning(warnings["start"])
    for topic in ("initial_state", "validation_state"):
        if topic in warnings:
            run.add_warning(warnings[topic])
    _initial_state_note(run, result)
    _model_notes(run, result)
    if "model" in warnings:
        run.add_warning(warnings["model"])
    if "spring" in warnings:
        run.add_warning(warnings["spring"])
    phys = result.physical
    if result.generic:
        run.add_text(
            "Note on the physical values",
            f"--generic: the record is not from the rig, but the physical values m = kf kd / b0, c = a1 m, "
            f"k = a0 m use the model's kf kd = {phys.gain_N_per_V:.6g} N/V; they mean a stage only if that "
            "force constant applies.",
        )
    if result.keep_stiffness:
        run.add_text("Kept stiffness", f"k = {phys.stiffness_N_per_m:.6g} N/m is the input model's; m and c were "
                                       "estimated with k fixed (section 6.3, Fig. 6.13).")
    if "residuals" in warnings:
        run.add_warning(warnings["residuals"])
    _residual_table(run, result.residual_test)
    _tables(run, result)
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)


def _residual_table(run, resid: dict) -> None:
    """The residual test as a table: whiteness (Ljung-Box) and independence of the input."""
    def lags(v):
        return ", ".join(str(k) for k in v) if v else "none"

    run.add_table(
        "Residual test", ["test", "p", f"lags outside the 99 % bounds (of ±{resid['max_lag']})"],
        [["whiteness (Ljung-Box)", f"{resid['ljung_box_p']:.3g}", lags(resid["failed_autocorrelation_lags"])],
         ["independence of the input (cross-correlation)", f"{resid['cross_p']:.3g}",
          lags(resid["failed_cross_correlation_lags"])]],
        note=("Passed." if resid["passed"] else
              "Residuals that are only coloured are expected on the rig (its amplifier noise enters at the input "
              "and the stage filters it; the uncertainties allow for that). Residuals that follow the input mean "
              "the model misses dynamics: nanocal diagnose tests which."))


def _initial_state_note(run, result) -> None:
    """Which records were simulated from rest and which from an estimated initial state."""
    parts = []
    for name, st in result.initial_state.items():
        if st is None:
            continue
        if st["state"] == "estimated":
            parts.append(f"the {name} record does not start at rest (Wald test p = {st['p_value']:.3g} < {st['level']:g}) "
                         f"and is simulated from its estimated initial state, position {st['position_m']:.6g} m, "
                         f"velocity {st['velocity_mps']:.6g} m/s (least squares, as MATLAB's compare)")
        elif "p_value" not in st:  # no test made (no spring)
            parts.append(f"the {name} record is simulated from rest (the rest test was {st['test']})")
        else:
            parts.append(f"the {name} record starts at rest (p = {st['p_value']:.3g} ≥ {st['level']:g}) and is "
                         "simulated from rest")
    if parts:
        run.add_text("Initial state", "; ".join(parts) + ". The test: the initial state (position, velocity) that best explains the simulation error from "
                     "rest, against zero, a Wald test allowing for the residual's colour (Newey-West).")


def _model_notes(run, result) -> None:
    """How the identified model's plant spring came about."""
    if result.spring_linearised:
        run.add_text("Spring", "--generic: the identified model's plant spring is linear (k x); the rig's "
                               "flexure law does not apply to another system." if result.generic else
                     "The identified model's plant spring is linear (k x): a second-order fit does not estimate "
                     "the force law's errorL/errorN, which the model keeps for the feedforward only (tune them "
                     "with nanocal tune-feedforward, or keep the input model's law as the spring with --keep-law).")
    if result.law_errorL_shift_N_per_m is not None:
        run.add_text(
            "Stiffness and the force law",
            "The model's plant spring is the force law (eq. 5.3): errorL of both directions was moved by "
            f"{result.law_errorL_shift_N_per_m:+.6g} N/m "
            "so that the law's small-signal stiffness equals the identified k (the asymmetry and errorN are "
            "kept; tune them with nanocal tune-feedforward).",
        )


def _tables(run, result) -> None:
    fit, phys, u = result.fit, result.physical, result.uncertainty
    rows = [
        ["b0 [m/(V s^2) or output/(input s^2)]", fit.b0, u["b0"]],
        ["a1 [1/s]", fit.a1, u["a1"]],
        ["a0 [1/s^2]", fit.a0, u["a0"]],
        ["mass m [kg]", phys.mass_kg, u["mass_kg"]],
        ["damping c [N s/m]", phys.damping_Ns_per_m, u["damping_Ns_per_m"]],
        ["stiffness k [N/m]" + (" (kept)" if phys.stiffness_fixed else ""), phys.stiffness_N_per_m,
         u["stiffness_N_per_m"]],
        ["natural frequency [Hz]", fit.natural_frequency_Hz, float("nan")],
        ["damping ratio", fit.damping_ratio, float("nan")],
    ]
    run.add_table(
        "Identified model X(s)/V(s) = b0 / (s^2 + a1 s + a0) = kf kd / (m s^2 + c s + k)",
        ["parameter", "estimate", "standard deviation"], rows,
        note=f"output-error fit, intersample {fit.intersample}, kf kd = {phys.gain_N_per_V:.6g} N/V",
    )
    fp = result.fit_percent
    st = result.initial_state

    def start(name):
        e = st.get(name)
        return "-" if e is None else ("estimated initial state" if e["state"] == "estimated" else "rest")

    run.add_table("Fit (MATLAB compare)", ["record", "fit [%]", "simulated from"],
                  [["working", fp["working"], start("working")],
                   ["validation", fp["validation"] if fp["validation"] is not None else "-", start("validation")]])
