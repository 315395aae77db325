"""`nanocal range`: the motion range [m] (stress and actuator limits) and the flexure's figures
(nanocal.analysis.ranges.motion_range; here the report's tables)."""

from __future__ import annotations

from pathlib import Path

from nanocal.commands._common import command, model_input

__all__ = ["run"]


@command()
def run(*, law: str, model_file: Path | None, report_dir: Path | None, argv: list[str], progress=None,
        no_report: bool = False) -> dict:
    from nanocal.analysis.ranges import motion_range
    from nanocal.report.run import Run

    model, inputs = model_input(model_file)
    run = Run("range", argv, report_dir=report_dir, model=model, model_file=model_file, inputs=inputs,
              options={"law": law}, no_report=no_report)
    with run:
        result = motion_range(model, law)
        results = result.to_dict()
        for item in result.figures():
            run.add_figure(item.figure, item.name, item.title, item.caption)
        run.add_table(
            "Ranges",
            ["quantity", "positive [mm]", "negative [mm]"],
            [
                ["stress limit (eq. 3.14)", results["mechanical_range_m"] * 1e3, -results["mechanical_range_m"] * 1e3],
                ["safe range (30 % safety)", results["safe_range_m"] * 1e3, -results["safe_range_m"] * 1e3],
                ["continuous force 133.8 N", results["actuator_range_m"]["continuous"]["positive"] * 1e3,
                 results["actuator_range_m"]["continuous"]["negative"] * 1e3],
                ["peak force 445 N", results["actuator_range_m"]["peak"]["positive"] * 1e3,
                 results["actuator_range_m"]["peak"]["negative"] * 1e3],
            ],
        )
        run.add_table(
            "Encoder frequency limit (eq. 6.1, f = v_max / (4 dx))",
            ["sine amplitude", "frequency limit [Hz]"],
            [[k, v] for k, v in results["encoder_frequency_limit_Hz"].items()],
        )
        run.add_text(
            "Other figures",
            f"natural frequency of the linear model (eq. 3.4): {results['natural_frequency_Hz']:.4g} Hz; "
            f"cross-coupling force increase (eq. 7.5) at X = 1 mm, Y = 2 mm: "
            f"{results['cross_coupling_force_N_at_x1mm_y2mm']:.4g} N (Table 7.1 measured 2.74 N).",
        )
        run.results = results
        run.finish()
    results = dict(results, report=run.report)
    return results
