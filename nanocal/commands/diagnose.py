"""`nanocal diagnose`: read the records, run the diagnosis (nanocal.analysis.diagnose), write the
diagnosed model and the report folder, return the `--json` dict.

``report_sections(run, result)`` puts a diagnosis into a report (tables, texts, figures);
`nanocal calibrate` reuses it for its diagnosis stage.
"""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, model_input, read_records, reading_report
from nanocal.errors import InputError

__all__ = ["run", "save_model", "report_sections"]


@command()
def run(*, files: list, out: Path | None, generic: bool, intersample: str, mat_columns: str | None,
        model_file: Path | None, max_effects: int, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False, reading: dict | None = None, accept_low_snr: bool = False) -> dict:
    """Diagnose the model of ``model_file`` (default: the thesis rig) on the records ``files``, read
    with the reading options ``reading`` (commands._common.READING_DEFAULTS).

    out: where to write the diagnosed model (never overwritten; default: diagnosed_model.toml in the
    report folder). progress: ``progress(text, fraction)`` while the diagnosis runs.
    """
    from nanocal.analysis import diagnose as dg
    from nanocal.report.run import Run

    intersample = str(getattr(intersample, "value", intersample))
    dg.check_options(intersample=intersample, max_effects=max_effects)
    from nanocal.commands._common import check_new_file

    check_new_file(out)
    model, inputs = model_input(model_file)
    if not files:
        raise InputError("give at least one measured record (time_s, voltage_V, position_m)")
    records = read_records([Path(f) for f in files], "auto", generic=generic, mat_columns=mat_columns,
                           reading=reading, model=model)
    run_ = Run("diagnose", argv, report_dir=report_dir, model=model, model_file=model_file,
               inputs=[Path(f) for f in files] + inputs,
               options=dict(files=[str(f) for f in files], generic=generic, intersample=intersample,
                            max_effects=max_effects, out=None if out is None else str(out),
                            accept_low_snr=accept_low_snr),
               outputs=[("--out", out)], no_report=no_report)
    with run_:
        result = dg.diagnose(records, model, generic=generic, intersample=intersample, max_effects=max_effects,
                             progress=progress, accept_low_snr=accept_low_snr)
        results = result.to_dict()
        failed = _unnamed_structure(results)  # a failed diagnosis writes no model: its report says why
        saved = None if failed else save_model(run_, result.model.with_provenance(**run_.provenance()), out)
        results["model_file"] = None if saved is None else str(saved)
        report_sections(run_, result)
        if failed:
            run_.add_warning(failed)
        results["reading"] = reading_report(run_, records)
        run_.results = results
        run_.finish()
    if failed:
        from nanocal.errors import Failure

        raise Failure(failed + (f"; the report is in {run_.report}" if run_.report else "")
                      + ("; the model file was not written" if out is not None else ""))
    return dict(results, report=run_.report, warnings=list(run_.warnings))


#: no effect named while this many points of held-out fit remain in structure the diagnosis knows is a
#: failed diagnosis (exit 1), not "effects: []"
UNNAMED_FAILURE_POINTS = 10.0


def _unnamed_structure(results: dict) -> str | None:
    """Why the diagnosis failed, when no effect is named but the remaining structure is worth tens of points (e.g.
    a start model too far from the data to name what is missing: it did not find the model right), else None."""
    rem = results.get("remaining") or {}
    gain = float(rem.get("fit_gain_points", 0.0))
    if results.get("effects") or not rem.get("structured") or not gain >= UNNAMED_FAILURE_POINTS:
        return None
    return (f"the diagnosis named no effect, yet structure worth {gain:.3g} points of fit remains in the held-out "
            f"residual (fit {results['fit_percent']['after']:.3g} %): the diagnosis failed, it did not find the model "
            "right; check that the start model fits the records (nanocal identify, and for a drive without a spring a "
            "model with k = 0)")


def _refuse_unnamed_structure(results: dict, report) -> None:
    """Raise the Failure of _unnamed_structure (naming the report), if any."""
    from nanocal.errors import Failure

    why = _unnamed_structure(results)
    if why is not None:
        raise Failure(why + (f"; the report is in {report}" if report else ""))


def save_model(run, model, out: Path | None) -> Path | None:
    """Write the diagnosed model to ``out`` (or into the report folder) and return where it will be
    (None: no ``out`` and no report)."""
    if out is not None and not Path(out).exists():
        model.save(run.stage_output(out, "diagnosed stage model"))  # published when the run completes
        return Path(out)
    if out is not None and not run.writes_report:
        raise InputError(f"--out {out}: appeared during the run; nanocal never overwrites files (the diagnosed "
                         "model was not written)")
    if out is None and not run.writes_report:
        return None
    if out is not None:  # it appeared during the run: keep the work, say where the model is
        run.add_warning(f"--out {out}: appeared during the run and was not overwritten; the diagnosed model "
                        "is diagnosed_model.toml in the report folder")
    model.save(run.path_for("diagnosed_model.toml"))
    run.add_output(run.path_for("diagnosed_model.toml"), "diagnosed stage model")
    return run.final_path_for("diagnosed_model.toml")


def report_sections(run, result) -> None:
    """The diagnosis in a report: the effects and why, the fit, each iteration's candidates, what the
    records cannot decide, and the figures."""
    for w in getattr(result, "warnings", []):
        run.add_warning(w)
    _initial_state_text(run, result)
    _effect_tables(run, result)
    _iteration_tables(run, result)
    if result.undecidable:
        run.add_text("What these records cannot decide", " ".join(f"- {u}" for u in result.undecidable))
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)


def _initial_state_text(run, result) -> None:
    """Which records were simulated from an estimated initial state (not at rest at their start)."""
    moved = [(seg.name, st) for seg, st in zip(result.segments, result.initial_states) if st["state"] == "estimated"]
    if not moved:
        return
    run.add_text("Initial state", "; ".join(
        f"{name} does not start at rest (Wald test p = {st['p_value']:.3g} < {st['level']:g}): every model is simulated "
        f"on it from an initial state estimated by least squares, as MATLAB's compare does (diagnosed model: "
        f"position {st['position_m']:.6g} m, velocity {st['velocity_mps']:.6g} m/s)" for name, st in moved)
        + ". The other records start at rest and are simulated from rest.")


def _effect_tables(run, result) -> None:
    from nanocal.analysis import diagnose as dg

    rows = []
    for e in result.effects:
        for k, v in e.params.items():
            rows.append([e.name, k, v, e.uncertainty.get(k, float("nan")), e.fit_percent["before"], e.fit_percent["after"]])
    if rows:
        run.add_table("Effects added (in the order found)", ["effect", "parameter [SI]", "estimate", "standard deviation",
                                                             "fit before [%]", "fit after [%]"], rows,
                      note="all parameters refitted together with m, c, k after each addition; standard deviations of "
                           "the output-error estimate under the AR noise model of the residual (sandwich covariance)")
    else:
        run.add_text("Effects added", "none: no candidate passes the criterion (evidence on the training and on the "
                                      "held-out blocks against one noise model, an own parameter beyond "
                                      f"{dg.SIGNIFICANCE:g} standard deviations, a fit gain of at least "
                                      f"{dg.MIN_FIT_GAIN:g} points) — the model explains the data as far as they can tell.")
    for e in result.effects:
        name = e.name + (f" {e.params['term']}" if "term" in e.params else "")
        run.add_text(f"Why {name}", e.signature + (f". Physical reading: {e.meaning}" if e.meaning else ""))
    rem = getattr(result, "remaining", None) or {}
    if rem:
        run.add_text("What remains", rem["statement"][0].upper() + rem["statement"][1:] + ".")
        if rem["structured"]:  # in the summary of warnings; stated once in the report, in its section above
            run.add_warning("diagnose: " + rem["statement"], inline=False)
    h, fp = result.held_out(), result.fit_percent
    run.add_table("Fit (MATLAB compare)", ["", "all samples: fit [%]", "held-out blocks: fit [%]",
                                           "held-out blocks: RMS error [position_m's unit]"],
                  [["model as given", fp["before"], h["fit_percent_before"], h["rms_error_before"]],
                   ["diagnosed model", fp["after"], h["fit_percent_after"], h["rms_error_after"]]],
                  note=f"held out (never fitted): {h['blocks']}")


def _iteration_tables(run, result) -> None:
    from nanocal.analysis import diagnose as dg

    for it in result.iterations:
        cand_rows = [[c["effect"] + (f" {c['term']}" if c.get("term") else ""), c["delta_bic"], c["held_out_log_likelihood_gain"], c["fit_gain_points"],
                      "-" if c["significance_sigma"] is None else c["significance_sigma"],
                      "yes" if c["passes"] else "no"] for c in it.get("candidates", [])]
        scr = ", ".join(f"{s['effect']}{' ' + s['term'] if s.get('term') else ''} ({s['delta_score_screen']:.0f})"
                        for s in it.get("screened", [])) or "none beat the model"
        run.add_table(f"Iteration {it['iteration']}: chosen {it['chosen'] or 'none'}",
                      ["candidate (refitted)", "ΔBIC (training)", "log-likelihood gain (held out)",
                       "held-out fit gain [points]", "own parameter [σ]", "passes"],
                      cand_rows, note=f"screening score on {dg.N_WINDOWS} windows spread over the training blocks: {scr}. "
                                      f"Pass: ΔBIC < -{dg.MIN_BIC_GAIN:g}, held-out gain > {dg.MIN_HELD_OUT_GAIN:g}, fit "
                                      f"gain > {dg.MIN_FIT_GAIN:g}, own parameter > {dg.SIGNIFICANCE:g} σ "
                                      f"(linear_mismatch: m, c or k moved by more than {dg.LINEAR_TOLERANCE:.0%}).")
