"""The nanocal command line: parse options, call one pipeline function, render the result.

Heavy modules (numpy, scipy, numba, matplotlib, control) are imported inside the commands so
that `nanocal --help` starts fast.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from nanocal.errors import NanocalError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="nanocal: identification and calibration of compliant nano-positioning stages "
    "(SI units throughout: m, s, V, N, Hz).",
)

# ---- shared options ------------------------------------------------------------------------
JsonOpt = typer.Option(False, "--json", help="Print exactly one JSON object on stdout (human output goes to stderr).")
ModelOpt = typer.Option(
    None, "--model", help="Stage model file (TOML). Default: the thesis rig shipped with nanocal.",
    dir_okay=False,
)
SeedOpt = typer.Option(0, "--seed", help="Seed of every random element (noise, PRBS, phases); same seed, same data.")
ReportDirOpt = typer.Option(
    None, "--report-dir", help="Report folder to create (must not exist). Default: reports/<UTC time>-<command>-<id>/.",
    file_okay=False,
)
MatColumnsOpt = typer.Option(
    None, "--mat-columns",
    help="For .mat files: which variable holds each column, e.g. time_s=t,voltage_V=u,position_m=y "
    "(default: variables named like the columns).",
)
GenericOpt = typer.Option(
    False, "--generic", help="The record is not from the rig: accept any units and scale of the columns."
)


class Intersample(str, Enum):
    zoh = "zoh"
    foh = "foh"


IntersampleOpt = typer.Option(
    Intersample.zoh, "--intersample",
    help="How the input moves between samples: zoh (held, the rig's DAC) or foh (ramped, smooth generators).",
)


def _console():
    from rich.console import Console

    return Console(stderr=True)


def _emit(results: dict, as_json: bool, render) -> None:
    """Print results: JSON on stdout, or a human rendering on stderr."""
    if as_json:
        from nanocal.runs import to_jsonable

        sys.stdout.write(json.dumps(to_jsonable(results), allow_nan=False) + "\n")
    else:
        render(_console(), results)


def _argv() -> list[str]:
    return ["nanocal", *sys.argv[1:]]


# ---- range ---------------------------------------------------------------------------------
class LawChoice(str, Enum):
    model = "model"
    theoretical = "theoretical"


@app.command("range")
def range_cmd(
    law: LawChoice = typer.Option(
        LawChoice.model, "--law",
        help="Force law: the model's errorL/errorN (model) or the theory of eq. 3.18 (errorL = 0 N/m, errorN = 2.88).",
    ),
    model: Optional[Path] = ModelOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Motion range [m]: stress-limited (eq. 3.14, 30 % safety) and actuator-limited (133.8 N continuous, 445 N peak)."""
    from nanocal import pipeline

    results = pipeline.range_command(law=law.value, model_file=model, report_dir=report_dir, argv=_argv())
    _emit(results, as_json, pipeline.render_range)


# ---- simulate ------------------------------------------------------------------------------
class SignalChoice(str, Enum):
    prbs = "prbs"
    chirp = "chirp"
    multisine = "multisine"
    sine = "sine"
    step = "step"


@app.command("simulate")
def simulate_cmd(
    out: Path = typer.Option(..., "--out", help="Record to write (.csv or .parquet); never overwritten.", dir_okay=False),
    signal: SignalChoice = typer.Option(SignalChoice.prbs, "--signal", help="Excitation of the open-loop test."),
    duration: float = typer.Option(10.0, "--duration", help="Record length [s] (prbs: rounded to whole periods if --periods is not given)."),
    amplitude: float = typer.Option(0.1, "--amplitude", help="Command amplitude at the amplifier input [V] (peak)."),
    f0: float = typer.Option(1.0, "--f0", help="chirp start / multisine lowest frequency [Hz]."),
    f1: float = typer.Option(300.0, "--f1", help="chirp end / multisine highest frequency [Hz]."),
    rate: Optional[float] = typer.Option(None, "--rate", help="chirp sweep rate [Hz/s] (default: |f1-f0|/duration)."),
    direction: str = typer.Option("up", "--direction", help="chirp direction: up (f0 -> f1) or down (f1 -> f0)."),
    frequency: float = typer.Option(40.0, "--frequency", help="sine frequency [Hz]."),
    order: int = typer.Option(10, "--order", help="prbs register order (period 2^order - 1 bits)."),
    bit_period: float = typer.Option(0.002, "--bit-period", help="prbs bit duration [s] (a whole number of samples)."),
    periods: Optional[int] = typer.Option(None, "--periods", help="prbs periods (default: as many as fit in --duration)."),
    levels: str = typer.Option("0.5,-0.5,1,-1,0", "--levels", help="step levels [V], comma separated."),
    dwell: float = typer.Option(1.0, "--dwell", help="step dwell time per level [s]."),
    ideal: bool = typer.Option(False, "--ideal", help="Bypass the instruments: no DAC or encoder quantisation, no noise."),
    intersample: Intersample = IntersampleOpt,
    model: Optional[Path] = ModelOpt,
    seed: int = SeedOpt,
    report_dir: Optional[Path] = ReportDirOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Write an open-loop record (time_s, voltage_V, position_m) of the model on the simulated rig."""
    from nanocal import pipeline

    results = pipeline.simulate_command(
        out=out, signal=signal.value, duration=duration, amplitude=amplitude, f0=f0, f1=f1, rate=rate,
        direction=direction, frequency=frequency, order=order, bit_period=bit_period, periods=periods,
        levels=levels, dwell=dwell, ideal=ideal, intersample=intersample.value, model_file=model,
        seed=seed, report_dir=report_dir, argv=_argv(),
    )
    _emit(results, as_json, pipeline.render_simulate)


# ---- check ---------------------------------------------------------------------------------
class KindChoice(str, Enum):
    auto = "auto"
    open = "open"
    closed = "closed"


@app.command("check")
def check_cmd(
    file: Path = typer.Argument(..., help="Data record (.csv, .parquet or .mat).", dir_okay=False),
    kind: KindChoice = typer.Option(KindChoice.auto, "--kind", help="open (time_s, voltage_V, position_m), closed (+ reference_m) or auto."),
    generic: bool = GenericOpt,
    mat_columns: Optional[str] = MatColumnsOpt,
    as_json: bool = JsonOpt,
) -> None:
    """Validate a data record against the file rules and summarise it (rate [Hz], duration [s], ranges)."""
    from nanocal import pipeline

    results = pipeline.check_command(file=file, kind=kind.value, generic=generic, mat_columns=mat_columns)
    _emit(results, as_json, pipeline.render_check)


# ---- entry point ---------------------------------------------------------------------------
def _click_exceptions():
    """The click exception module typer uses (recent typer vendors click as typer._click)."""
    try:
        from typer._click import exceptions
    except ImportError:  # older typer on top of click
        from click import exceptions
    return exceptions


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    click_exc = _click_exceptions()
    try:
        rv = app(args=args, prog_name="nanocal", standalone_mode=False)
        code = rv if isinstance(rv, int) else 0
    except NanocalError as exc:
        print(f"error: {exc}".replace("\n", " "), file=sys.stderr)
        code = exc.exit_code
    except click_exc.UsageError as exc:
        print(f"error: {exc.format_message()}".replace("\n", " "), file=sys.stderr)
        code = 2
    except click_exc.Abort:
        print("error: interrupted", file=sys.stderr)
        code = 130
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        code = 130
    if argv is None:
        sys.exit(code)
    return code
