"""`nanocal tune-pid`: Ziegler-Nichols tuning of the model's PID (options in, report folder out)."""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, model_input

__all__ = ["report_sections", "run"]


def report_sections(run, result) -> None:
    """The tune-pid report: the figure of the experiment and the table of Ku, Tu and the gains."""
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)
    d = result.to_dict()
    run.add_table(f"Ziegler-Nichols (Table 4.1), rule {d['rule']}", ["quantity", "SI", "unit", "Table 4.2 units"],
                  [["ultimate gain Ku", d["ultimate_gain_V_per_m"], "V/m", d["ultimate_gain"]],
                   ["ultimate period Tu", d["ultimate_period_s"], "s", d["ultimate_period_s"]],
                   ["proportional gain kp", d["kp_V_per_m"], "V/m", d["kp"]],
                   ["integral gain ki", d["ki_V_per_m_s"], "V/(m s)", d["ki"]],
                   ["derivative gain kd", d["kd_V_s_per_m"], "V s/m", d["kd"]]],
                  note=f"Table 4.2 units: 1 unit = {result.gain_unit_V_per_m:g} V/m of position error "
                       "(controller.pid_unit_V_per_m, the unit the model file stores)")


@command({"ultimate_gain_V_per_m": "--ultimate-gain"})
def run(*, rule: str, ultimate_gain_V_per_m: float | None, ultimate_period: float | None, out: Path | None,
        model_file: Path | None, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False) -> dict:
    from nanocal.analysis.pid import check_options, tune_pid
    from nanocal.report.run import Run

    from nanocal.commands._common import check_new_file

    check_new_file(out)
    model, inputs = model_input(model_file)
    # refused before the report folder exists
    check_options(rule, None, ultimate_period, ultimate_gain_V_per_m=ultimate_gain_V_per_m)
    r = Run("tune-pid", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
            options=dict(rule=rule, ultimate_gain_V_per_m=ultimate_gain_V_per_m, ultimate_period_s=ultimate_period),
            outputs=[("--out", out)], no_report=no_report)
    with r:
        result = tune_pid(model, rule, ultimate_gain_V_per_m=ultimate_gain_V_per_m, ultimate_period_s=ultimate_period)
        report_sections(r, result)
        results = result.to_dict()
        if out is not None:
            result.model.with_provenance(**r.provenance()).save(r.stage_output(out, "model with the tuned PID gains"))
            results["model_file"] = str(out)
        r.results = results
        r.finish()
    return dict(results, report=r.report)
