"""`nanocal bench`: nanocal's compiled paths against their peers, timed in the same process run.

``run`` runs the cases of nanocal.workflows.bench (the start-up case times ``nanocal --help``)
and writes the report: the table of times, ratios and goals, the notes and the speed-up figure.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nanocal.commands._common import command
from nanocal.progress import Progress

__all__ = ["report_sections", "run", "startup_command", "cold_start_command"]


def startup_command() -> list[str]:
    """The command line whose start-up the bench times: the CLI's help."""
    from nanocal.workflows.bench import nanocal_executable

    return [*nanocal_executable(), "--help"]


def cold_start_command(out: Path) -> list[str]:
    """The command line of the bench's cold start: 1 s simulated on the default model, written to ``out``."""
    from nanocal.workflows.bench import nanocal_executable

    return [*nanocal_executable(), "simulate", "--duration", "1", "--no-report", "--out", str(out)]


@command()
def run(*, quick: bool, report_dir: Path | None, argv: list[str], progress: Progress | None = None,
        no_report: bool = False) -> dict:
    """Every case (about a tenth of the sizes with ``quick``); the --json dict with the report folder."""
    from nanocal.report.run import Run
    from nanocal.workflows.bench import run_bench

    report = Run("bench", argv, report_dir=report_dir, options={"quick": quick}, no_report=no_report)
    with report:
        result = run_bench(quick, startup_command(), progress, cold_start_command)
        report_sections(report, result)
        results = result.to_dict()
        report.results = results
        report.finish()
    return dict(results, report=report.report)


def _met(v) -> str:
    return "—" if v is None else ("yes" if v else "NO")


def _table_rows(cases: list[dict]) -> list[list[Any]]:
    return [[c["name"], c.get("nanocal_s"), c["peer"], c.get("peer_s"), c.get("ratio"), c.get("accuracy_ratio"),
             c.get("max_abs_difference"), c.get("goal", ""), _met(c.get("met"))] for c in cases]


def report_sections(report, result) -> None:
    """A bench run (nanocal.workflows.bench.BenchResult) in a report: the table, the notes, the figure."""
    report.add_table(
        "Benchmark",
        ["case", "nanocal [s]", "peer", "peer [s]", "ratio", "accuracy ratio", "max |difference|", "goal", "met?"],
        _table_rows(result.cases),
        note="Times are medians of repeats after a warm-up (start-up: best of runs; the peers of .[peers]: one "
             "timed run after a warm-up); ratio = peer time / nanocal time; accuracy ratio = the peer's error / "
             "nanocal's (worst coefficient error, or held-out RMS simulation error).",
    )
    notes = result.notes()
    if notes:
        report.add_text("Notes", "\n".join(notes))
    for item in result.figures():
        report.add_figure(item.figure, item.name, item.title, item.caption)
