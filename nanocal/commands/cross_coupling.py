"""`nanocal cross-coupling`: the x force [N] against the y displacement [m], beside eq. 7.5 (chapter 7)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nanocal.commands._common import command, model_input, read_records, reading_report, refuse_reading_options
from nanocal.errors import InputError


def coupling_figure(model, lines):
    from nanocal import flexure
    from nanocal.plotting import FigureItem, new_figure

    fig, ax = new_figure(figsize=(8, 4.5))
    x = np.array([ln.x_m for ln in lines])
    order = np.argsort(x)
    ax.plot(x[order] * 1e3, np.array([ln.delta_F_at_ymax_N for ln in lines])[order], "o-",
            label="measured ΔF at y_max (line fit)")
    xx = np.linspace(-1.1e-3, 1.1e-3, 221)
    ymax = max(ln.y_max_m for ln in lines)
    ax.plot(xx * 1e3, np.abs(flexure.cross_coupling_force(xx, ymax, model.flexure)), "--",
            label=f"eq. 7.5 at y = {ymax * 1e3:g} mm")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("|ΔF_x| [N]")
    ax.set_title("Cross-axis coupling: force increase against X (Fig. 7.3 section)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return FigureItem("cross_coupling", "Cross-coupling",
                      "Force increase caused by the y displacement, measured and eq. 7.5.", fig)


def _points(recs, model) -> list:
    from nanocal.analysis.feedforward import settled_point

    points = []
    for rec in recs:
        if not rec.has_column("position_y_m"):
            raise InputError(f"{rec.path or rec.source}: column 'position_y_m' is missing; cross-coupling needs the "
                             "second axis's displacement")
        p = settled_point(rec, model)
        points.append((p.target_m, p.position_m, float(np.mean(rec.column("position_y_m"))), p.force_N))
    return points


def _lines(run, model, files, simulate, table_7_1, scale, x_targets, y_values, duration, generic, mat_columns, seed,
           reading=None, read=None):
    """(lines, scale fit, mode); ``read`` (a list) gets what reading did to each record read."""
    from nanocal import records
    from nanocal.analysis import coupling
    from nanocal.workflows.rig import cross_coupling_records

    if table_7_1:
        return coupling.table_7_1_lines(model), None, "table 7.1 (thesis, as given)"
    if simulate:
        xs = coupling.DEFAULT_X_TARGETS_M if x_targets is None else tuple(x_targets)
        ys = coupling.DEFAULT_Y_M if y_values is None else tuple(y_values)
        made = cross_coupling_records(model, xs, ys, coupling_scale=scale, duration_s=duration, seed=seed)
        for x, y, rec in made if run.writes_report else ():
            records.write_record(run.path_for(f"records/x{x * 1e3:+g}mm_y{y * 1e3:g}mm.csv"), rec)
        recs = [rec for _, _, rec in made]
        mode = "simulated"
    else:
        recs = read_records(files, "closed", generic=generic, mat_columns=mat_columns, reading=reading, model=model)
        if read is not None:
            read.extend(reading_report(run, recs))
        mode = "records"
    lines, scale_fit = coupling.analyse_points(_points(recs, model), model)
    return lines, scale_fit, mode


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
        lines, scale_fit, mode = _lines(r, model, files, simulate, table_7_1, scale, x_targets, y_values, duration,
                                        generic, mat_columns, seed, reading, read)
        rows = [[ln.x_m * 1e3, ln.slope_N_per_m * 1e-3, ln.intercept_N, ln.r, ln.delta_F_at_ymax_N, ln.y_max_m * 1e3,
                 ln.theory_delta_F_N] for ln in lines]
        r.add_table("Cross-axis coupling (Table 7.1 layout)",
                    ["X [mm]", "slope [N/mm]", "intercept [N]", "R", "ΔF at y_max [N]", "y_max [mm]", "eq. 7.5 ΔF [N]"],
                    rows)
        item = coupling_figure(model, lines)
        r.add_figure(item.figure, item.name, item.title, item.caption)
        results = {
            "mode": mode,
            "lines": [{"x_m": ln.x_m, "slope_N_per_m": ln.slope_N_per_m, "intercept_N": ln.intercept_N, "r": ln.r,
                       "delta_F_at_ymax_N": ln.delta_F_at_ymax_N, "y_max_m": ln.y_max_m,
                       "theory_delta_F_N": ln.theory_delta_F_N} for ln in lines],
            "coupling_scale": scale_fit,
            "simulated_coupling_scale": scale if simulate else None,
            "reading": read,
        }
        r.results = results
        r.finish()
    return dict(results, report=r.report, warnings=list(r.warnings))
