"""`nanocal tune-pid`: Ziegler-Nichols tuning of the model's PID (options in, report folder out)."""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, model_input
from nanocal.errors import InputError


def report_sections(run, result) -> None:
    """The tune-pid report: the figure of the experiment and the table of Ku, Tu and the gains."""
    for item in result.figures():
        run.add_figure(item.figure, item.name, item.title, item.caption)
    d = result.to_dict()
    run.add_table("Ziegler-Nichols (Table 4.1)", ["quantity", "value"],
                  [[k, v] for k, v in d.items() if k != "margin_check"],
                  note=f"gains in Table 4.2 units: 1 unit = {result.gain_unit_V_per_m:g} V/m of position error")


@command()
def run(*, rule: str, ultimate_gain: float | None, ultimate_period: float | None, out: Path | None,
        model_file: Path | None, report_dir: Path | None, argv: list[str], progress=None) -> dict:
    from nanocal.analysis.pid import check_options, tune_pid
    from nanocal.report.run import Run

    if out is not None and Path(out).exists():
        raise InputError(f"--out {out}: already exists; nanocal never overwrites files — choose another name")
    model, inputs = model_input(model_file)
    check_options(rule, ultimate_gain, ultimate_period)  # refused before the report folder exists
    r = Run("tune-pid", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
            options=dict(rule=rule, ultimate_gain=ultimate_gain, ultimate_period_s=ultimate_period),
            outputs=[("--out", out)])
    with r:
        result = tune_pid(model, rule, ultimate_gain=ultimate_gain, ultimate_period_s=ultimate_period)
        report_sections(r, result)
        results = result.to_dict()
        if out is not None:
            result.model.save(out)
            r.add_output(out, "model with the tuned PID gains")
            results["model_file"] = str(out)
        r.results = results
        folder = r.finish()
    return dict(results, report=str(folder))
