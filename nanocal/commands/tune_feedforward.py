"""`nanocal tune-feedforward`: errorL [N/m] and errorN of eq. 5.3 per direction from settled steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands._common import (command, model_input, place_before, read_records, reading_report,
                                      refuse_reading_options, with_observer_force)
from nanocal.errors import InputError

__all__ = ["with_model_file", "report_sections", "run"]


def with_model_file(results: dict, path: Path | None) -> dict:
    """The command's JSON with ``model_file`` (the model it wrote, None: none) where it has it."""
    return place_before(results, "actuator_range_m", model_file=None if path is None else str(path))


def report_sections(run, result) -> None:
    """The tune-feedforward report: Table 5.1's layout, the estimates, the force law, the range."""
    d = result.to_dict()
    before, after = result.before, result.after
    rows = []
    for mag in sorted({abs(float(k)) for k in before}):
        kp, kn = f"{mag:+g}", f"{-mag:+g}"
        rows.append([mag, before.get(kp), after.get(kp), before.get(kn), after.get(kn)])
    run.add_table("Max transient error [% of target] (layout of Table 5.1)",
                  ["|target| [mm]", "before, positive", "after, positive", "before, negative", "after, negative"], rows,
                  note=f"after: {d['after_is']}; error = reference - position")
    srows = []
    for side in ("positive", "negative"):
        s = d[side]
        if s is None:
            srows.append([side, "no records", "", "", ""])
            continue
        srows.append([side, s["errorL"], s["uncertainty"]["errorL"],
                      s["errorN"] if s["errorN"] is not None else "not identifiable",
                      s["uncertainty"]["errorN"] if s["uncertainty"]["errorN"] is not None else ""])
    run.add_table("Estimated correction factors (eq. 5.3)", ["direction", "errorL [N/m]", "sd", "errorN", "sd"], srows)
    for side in ("positive", "negative"):
        s = d[side]
        if s is not None and s.get("statement"):
            run.add_warning(f"{side}: {s['statement']}")
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)
    rng = d["actuator_range_m"]
    run.add_table("Actuator-limited range with the tuned law", ["force", "positive [mm]", "negative [mm]"],
                  [["continuous 133.8 N", rng["continuous"]["positive"] * 1e3, rng["continuous"]["negative"] * 1e3],
                   ["peak 445 N", rng["peak"]["positive"] * 1e3, rng["peak"]["negative"] * 1e3]])


def _check(files, simulate: bool, out: Path | None, rise: float, targets, rig_file=None) -> None:
    if simulate == bool(files):
        raise InputError("give step-test record FILES or --simulate (not both, not neither)")
    ignored = [flag for flag, v in (("--rig", rig_file), ("--targets", targets)) if files and v is not None]
    if ignored:  # silently ignored they would look as if they had been applied
        raise InputError(f"{' and '.join(ignored)}: {'they apply' if len(ignored) > 1 else 'it applies'} to the "
                         "simulated steps (--simulate) only; with record FILES the steps are the records'")
    from nanocal.commands._common import check_new_file

    check_new_file(out)
    if not np.isfinite(rise) or rise <= 0:
        raise InputError(f"--rise must be > 0 s, got {rise:g}")
    if targets is not None and (not targets or any(not np.isfinite(v) or v == 0 or abs(v) > 0.01 for v in targets)):
        raise InputError(f"--targets must be non-zero distances within ±0.01 m, got {','.join(map(str, targets))}")


@command()
def run(*, files: list[Path], simulate: bool, rig_file: Path | None, law: str, targets: list[float] | None,
        rise: float, duration: float, out: Path | None, generic: bool, mat_columns: str | None,
        model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False, reading: dict | None = None, observer_force: str | None = None) -> dict:
    """Tune errorL/errorN from the step records ``files`` (read with the reading options ``reading``,
    commands._common.READING_DEFAULTS) or from steps on the simulator (``simulate``).

    ``observer_force`` ("commanded" or "applied", None: the model's) is the observer's input of the
    controller that runs the simulated steps and predicts the steps after tuning; the tuned model
    keeps it."""
    from nanocal import records
    from nanocal.analysis.feedforward import STANDARD_TARGETS_M, tune_feedforward
    from nanocal.analysis.metrics import target_key
    from nanocal.model import THEORETICAL_LAW, load, load_or_default
    from nanocal.report.run import Run
    from nanocal.workflows.rig import VirtualRig, check_duration

    files = list(files or [])
    _check(files, simulate, out, rise, targets, rig_file)
    if simulate:
        refuse_reading_options(reading, mat_columns, "--simulate simulates the steps")
    model, inputs = model_input(model_file)
    model, observer_note = with_observer_force(model, observer_force)
    start = model.replace(force_law=THEORETICAL_LAW) if law == "theoretical" else model
    truth = None
    if simulate:
        truth = load(rig_file) if rig_file is not None else load_or_default(None)
        if rig_file is not None:
            inputs.append(Path(rig_file))
    check_duration(duration, (truth or model).rig.sample_rate_Hz)
    tlist = (tuple(targets) if targets is not None else STANDARD_TARGETS_M) if simulate else ()
    r = Run("tune-feedforward", argv, report_dir=report_dir, seed=seed, model=start, model_file=model_file,
            inputs=inputs + [Path(f) for f in files],
            options=dict(simulate=simulate, law=law, targets_m=list(tlist), rise_s=rise, duration_s=duration,
                         observer_force=model.controller.observer_force),
            outputs=[("--out", out)], no_report=no_report)
    with r:
        if observer_note:
            r.add_warning(observer_note)
        if simulate:
            result, recs = VirtualRig(truth, seed).tune_feedforward(start, tlist, rise_s=rise, duration_s=duration,
                                                                     seed=seed, progress=progress)
            for t, rec in zip(tlist, recs) if r.writes_report else ():
                records.write_record(r.path_for(f"steps/step_{target_key(t)}mm.csv"), rec)
        else:
            recs = read_records(files, "closed", generic=generic, mat_columns=mat_columns, reading=reading,
                                model=model)
            result = tune_feedforward(recs, start, rise_s=rise, duration_s=duration, seed=seed)
        results = result.to_dict()
        results["observer_force"] = model.controller.observer_force  # of the controller that ran the steps
        results["reading"] = [] if simulate else reading_report(r, recs)
        report_sections(r, result)
        model = result.model.with_provenance(**r.provenance())
        if out is not None:  # published when the run completes
            model.save(r.stage_output(out, "model with the tuned force law"))
        elif r.writes_report:
            model.save(r.path_for("tuned_model.toml"))
        model_path = out if out is not None else r.final_path_for("tuned_model.toml")
        results = with_model_file(results, model_path)
        r.results = results
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
