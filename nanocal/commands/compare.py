"""`nanocal compare`: one or more model files against records (MATLAB's ``compare``).

``run`` reads the records (with the reading options) and the model files, calls
nanocal.analysis.compare.compare and writes the report folder; it returns the ``--json`` dict.
"""

from __future__ import annotations

import os
from pathlib import Path

from nanocal.commands._common import command, read_records, reading_report
from nanocal.errors import InputError

__all__ = ["report_sections", "run"]


@command({"initial_state": "--initial-state", "records": "RECORD", "names": "--model"})
def run(*, files: list, model_files: list, generic: bool, intersample: str, initial_state: str,
        report_dir: Path | None, argv: list[str], no_report: bool = False, reading: dict | None = None,
        mat_columns: str | None = None) -> dict:
    """Compare each model of ``model_files`` (at least one) with the records ``files``, read with the
    reading options ``reading`` (commands._common.READING_DEFAULTS); write the report."""
    from nanocal.analysis.compare import INITIAL_STATES, compare
    from nanocal.analysis.identify import check_intersample
    from nanocal.model import load
    from nanocal.report.run import Run

    intersample = check_intersample(str(getattr(intersample, "value", intersample)))
    initial_state = str(getattr(initial_state, "value", initial_state))
    if initial_state not in INITIAL_STATES:
        raise InputError(f"--initial-state must be one of {', '.join(INITIAL_STATES)}, got {initial_state!r}")
    if not model_files:
        raise InputError("--model: give the model file to compare (repeat --model to compare several side by side)")
    if not files:
        raise InputError("give at least one record (time_s, voltage_V, position_m)")
    paths = [Path(m) for m in model_files]
    seen: dict[str, Path] = {}
    for p in paths:  # the same file under two spellings (dir/../m.toml, a link) is the same model
        key = os.path.realpath(p)
        if key in seen:
            same = "" if str(seen[key]) == str(p) else f" ({seen[key]} and {p} are the same file, {key})"
            raise InputError(f"--model: the same model file is given twice{same}; give each model once")
        seen[key] = p
    models = [load(p) for p in paths]
    records = read_records([Path(f) for f in files], "auto", generic=generic, mat_columns=mat_columns,
                           reading=reading, model=models[0], model_name=str(paths[0]))
    for m, p in zip(models[1:], paths[1:]):  # every model must be plausible at the records' rates
        _check_rates(records, m, p, reading)
    run_ = Run("compare", argv, report_dir=report_dir, model=models[0], model_file=paths[0],
               inputs=[Path(f) for f in files] + paths,
               options=dict(files=[str(f) for f in files], models=[str(p) for p in paths], generic=generic,
                            intersample=intersample, initial_state=initial_state),
               no_report=no_report)
    with run_:
        result = compare(records, models, intersample=intersample, generic=generic, initial_state=initial_state,
                         names=[str(p) for p in paths])
        results = result.to_dict()
        report_sections(run_, result)
        results["reading"] = reading_report(run_, records)
        run_.results = results
        run_.finish()
    return dict(results, report=run_.report, warnings=list(run_.warnings))


def _check_rates(records, model, path: Path, reading: dict | None) -> None:
    """Refuse records whose rate is implausible for ``model`` (as read_records does for the first)."""
    from nanocal import records as rec_mod
    from nanocal.commands._common import reading_options

    f0 = rec_mod.lowest_natural_frequency_Hz(model)
    for rec in records:
        rec_mod.check_sample_rate(rec, f0, time_unit=reading_options(reading)["time_unit"], what=str(path))


def report_sections(run, result) -> None:
    """A comparison in a report: the scores per model and record, the initial states, the figures."""
    unit = "record's unit" if result.generic else "m"
    rows = []
    for m in result.models:
        for r in m.records:
            rows.append([m.name, Path(r.name).name, r.samples, r.fit_percent, r.rms_error, r.max_abs_error])
        if len(m.records) > 1:
            rows.append([m.name, "all records", sum(r.samples for r in m.records), m.fit_percent, m.rms_error,
                         m.max_abs_error])
    start = ("from an initial state estimated by least squares (MATLAB compare's 'e')"
             if result.initial_state == "estimate" else "from rest")
    run.add_table("Fit of each model on each record",
                  ["model", "record", "samples", "fit [%]", f"RMS error [{unit}]", f"largest |error| [{unit}]"], rows,
                  note=f"Each model driven by the record's measured voltage_V ({result.intersample}, ideal instruments), "
                       f"simulated {start}; fit = 100 (1 - ||y - ŷ|| / ||y - mean(y)||).")
    if result.initial_state == "estimate":
        srows = [[m.name, Path(r.name).name, r.initial_state["position_m"], r.initial_state["velocity_mps"]]
                 for m in result.models for r in m.records if r.initial_state is not None]
        run.add_table("Estimated initial states", ["model", "record", f"position [{unit}]",
                                                   f"velocity [{unit}/s]"], srows)
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)
