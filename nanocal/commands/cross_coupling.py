"""`nanocal cross-coupling`: the x force [N] against the y displacement [m], beside eq. 7.5 (chapter 7)
(nanocal.workflows.coupling.cross_coupling; here the options, the records read and the report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands._common import command, model_input, read_records, reading_report, refuse_reading_options
from nanocal.errors import InputError

__all__ = ["run"]


def _result(run, model, files, simulate, table_7_1, scale, x_targets, y_values, duration, generic, mat_columns,
            seed, reading=None, read=None):
    """The CouplingResult of nanocal.cross_coupling on the records read from ``files``, or simulated
    (their records written into the report), or Table 7.1; ``read`` (a list) gets what reading did
    to each record read."""
    from nanocal import records
    from nanocal.workflows.coupling import cross_coupling

    recs = None
    if files:
        recs = read_records(files, "closed", generic=generic, mat_columns=mat_columns, reading=reading, model=model)
        if read is not None:
            read.extend(reading_report(run, recs))
    result = cross_coupling(recs, model, simulate=simulate, table_7_1=table_7_1, coupling_scale=scale,
                            x_targets_m=x_targets, y_values_m=y_values, duration_s=duration, seed=seed)
    for x, y, rec in result.simulated if run.writes_report else ():
        records.write_record(run.path_for(f"records/x{x * 1e3:+g}mm_y{y * 1e3:g}mm.csv"), rec)
    return result


@command({"target_m": "--x-targets"})
def run(*, files: list[Path], simulate: bool, table_7_1: bool, scale: float, x_targets: list[float] | None,
        y_values: list[float] | None, duration: float, generic: bool, mat_columns: str | None,
        model_file: Path | None, seed: int, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False, reading: dict | None = None) -> dict:
    """The coupling lines from ``files`` (read with the reading options ``reading``,
    commands._common.READING_DEFAULTS), the simulator or Table 7.1."""
    from nanocal.report.run import Run
    from nanocal.workflows.rig import check_duration

    files = list(files or [])
    if sum([bool(files), simulate, table_7_1]) != 1:
        raise InputError("give records FILES with position_y_m, or --simulate, or --table-7-1 (exactly one)")
    if not files:
        refuse_reading_options(reading, mat_columns, "--simulate and --table-7-1 read no record")
    if not np.isfinite(scale) or scale < 0:
        raise InputError(f"--coupling-scale must be >= 0, got {scale:g}")
    if x_targets is not None and any(not np.isfinite(v) or v == 0 or abs(v) > 0.01 for v in x_targets):
        raise InputError(f"--x-targets must be non-zero distances within ±0.01 m, got {','.join(f'{v:g}' for v in x_targets)}")
    model, inputs = model_input(model_file)
    if simulate:
        check_duration(duration, model.rig.sample_rate_Hz)
    r = Run("cross-coupling", argv, report_dir=report_dir, seed=seed, model=model, model_file=model_file,
            inputs=inputs + [Path(f) for f in files],
            options=dict(simulate=simulate, table_7_1=table_7_1, coupling_scale=scale), no_report=no_report)
    with r:
        read: list[dict] = []
        result = _result(r, model, files, simulate, table_7_1, scale, x_targets, y_values, duration, generic,
                         mat_columns, seed, reading, read)
        lines = result.lines
        rows = [[ln.x_m * 1e3, ln.slope_N_per_m * 1e-3, ln.intercept_N, ln.r, ln.delta_F_at_ymax_N, ln.y_max_m * 1e3,
                 ln.theory_delta_F_N] for ln in lines]
        r.add_table("Cross-axis coupling (Table 7.1 layout)",
                    ["X [mm]", "slope [N/mm]", "intercept [N]", "R", "ΔF at y_max [N]", "y_max [mm]", "eq. 7.5 ΔF [N]"],
                    rows)
        for item in result.figures():
            r.add_figure(item.figure, item.name, item.title, item.caption)
        results = dict(result.to_dict(), reading=read)
        r.results = results
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
