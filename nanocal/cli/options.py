"""The CLI's shared options (one definition each; the reading options as one bundle, ``reading_options``)
and the helpers every command uses to check its options and print its result."""

from __future__ import annotations

import json
import sys
import typing
from enum import Enum
from typing import Optional

import typer

__all__ = ["JsonOpt", "ModelOpt", "SeedOpt", "ReportDirOpt", "NoReportOpt", "MatColumnsOpt", "GenericOpt", "ObserverForce",
           "ObserverForceOpt", "TimeUnit", "PositionUnit", "VoltageUnit", "Detrend", "ColumnsOpt", "TimeUnitOpt", "WindowOpt", "DetrendOpt",
           "ResampleOpt", "CommentOpt", "SkipRowsOpt", "SepOpt", "DecimalOpt", "reading_options", "Intersample",
           "IntersampleOpt"]


# ---- shared options ------------------------------------------------------------------------
JsonOpt = typer.Option(False, "--json", help="Print exactly one JSON object on stdout instead of the human output (warnings and errors stay on stderr).")
ModelOpt = typer.Option(
    None, "--model", help="Stage model file (TOML). Default: the thesis rig shipped with nanocal.",
    dir_okay=False,
)
SeedOpt = typer.Option(0, "--seed", min=0, help="Seed of every random element (noise, PRBS, phases), a whole number >= 0; same seed, same data.")
ReportDirOpt = typer.Option(
    None, "--report-dir", help="Report folder to create (must not exist). Default: reports/<UTC time>-<command>-<id>/.",
    file_okay=False,
)
NoReportOpt = typer.Option(
    False, "--no-report", help="Write no report folder (no reports/ either); the results are printed, and --out files are still written.",
)
MatColumnsOpt = typer.Option(
    None, "--mat-columns", metavar="COLUMN=VAR,...",
    help="For .mat files: which variable holds each column, e.g. time_s=t,voltage_V=u,position_m=y "
    "(default: variables named like the columns).",
)
AcceptLowSnrOpt = typer.Option(
    False, "--accept-low-snr", help="Analyse a measured record whose position the response test cannot tell from noise "
    "(a low signal-to-noise ratio), with a warning; by default it is refused as not responding to its input.")
GenericOpt = typer.Option(
    False, "--generic", help="The record is not from the rig: accept any units and scale of the columns."
)


class ObserverForce(str, Enum):
    """The values the CLI accepts for an option (ObserverForce); .value is the library's string."""

    commanded = "commanded"
    applied = "applied"


ObserverForceOpt = typer.Option(
    None, "--observer-force",
    help="The velocity observer's force input (Fig. 4.11's F/m): commanded (the feedforward's acceleration "
    "[m/s^2], as the thesis) or applied (the force of the DAC code sent: the rounded voltage [V] x kf kd "
    "[N/V], over m [kg]); default: the model's controller.observer_force.",
)


# ---- reading options (CONTRACT "Reading options"): defined once, passed as one bundle ------------
class TimeUnit(str, Enum):
    """The values the CLI accepts for an option (TimeUnit); .value is the library's string."""

    s = "s"
    ms = "ms"
    us = "us"


class PositionUnit(str, Enum):
    """The values the CLI accepts for an option (PositionUnit); .value is the library's string."""

    m = "m"
    mm = "mm"
    um = "um"
    nm = "nm"


class VoltageUnit(str, Enum):
    """The values the CLI accepts for an option (VoltageUnit); .value is the library's string."""

    V = "V"
    mV = "mV"


class Detrend(str, Enum):
    """The values the CLI accepts for an option (Detrend); .value is the library's string."""

    none = "none"
    offset = "offset"
    linear = "linear"


ColumnsOpt = typer.Option(
    None, "--columns", metavar="COLUMN=NAME,...",
    help="Which file column (CSV, Parquet) or .mat variable holds each signal, e.g. "
    "time_s=t,voltage_V=u,position_m=y[,reference_m=r]; the data keep the columns' units (s, V, m; "
    "see --time-unit, --position-unit, --voltage-unit). Default: columns named like the signals. Applies to every record the command reads.",
)
TimeUnitOpt = typer.Option(
    TimeUnit.s, "--time-unit",
    help="Unit of the file's time column: s, ms or us (converted to seconds). A rate below 5 times the "
    "model's lowest natural frequency [Hz] is refused as a likely unit slip (not with --generic).",
)
PositionUnitOpt = typer.Option(
    None, "--position-unit", case_sensitive=True,
    help="Unit of the file's position columns (position_m, reference_m, position_y_m, ...): m, mm, um or nm; "
    "converted to metres on reading (the report says so). Default: the unit a CSV's units row gives, else m.",
)
VoltageUnitOpt = typer.Option(
    None, "--voltage-unit", case_sensitive=True,
    help="Unit of the file's voltage columns (voltage_V, ...): V or mV; converted to volts on reading (the report "
    "says so). Default: the unit a CSV's units row gives, else V.",
)
WindowOpt = typer.Option(
    None, "--window", metavar="START:STOP",
    help="Use only the samples with START <= t <= STOP [s, in the record's own time]; either side may be "
    "empty (e.g. 2:10, :5, 1.5:).",
)
DetrendOpt = typer.Option(
    Detrend.none, "--detrend",
    help="Remove from position_m [m] and voltage_V [V] of an open-loop record before use (closed-loop records are refused): none, offset (the mean, e.g. an encoder "
    "not zeroed) or linear (a least-squares straight line in time [m/s, V/s], e.g. a drift).",
)
ResampleOpt = typer.Option(
    False, "--resample",
    help="Time stamps that jitter (steps off by up to 10 % of the sample period [s]): interpolate every "
    "column linearly onto a uniform grid of the same samples and span, with a warning.",
)


CommentOpt = typer.Option(
    None, "--comment", metavar="CHAR",
    help="CSV: lines that start with this character (e.g. '#') are comments, not rows.",
)
SkipRowsOpt = typer.Option(
    0, "--skip-rows", min=0,
    help="CSV: skip this many lines before the header row (a logger's preamble), a whole number >= 0. "
    "A units row right under the header (e.g. s,V,m) is recognised on its own.",
)
SepOpt = typer.Option(
    ",", "--sep", metavar="SEP",
    help="CSV: the column separator: ',' (default), ';', tab or '|'.",
)
DecimalOpt = typer.Option(
    ".", "--decimal", metavar="MARK",
    help="CSV: the decimal mark of the numbers: '.' (default) or ',' (then the separator is not ',').",
)

#: the reading options (CONTRACT "Reading options" and the CSV dialect) as one bundle: every command that
#: reads records declares a parameter ``reading`` and gets these options in its place (``reading_options``)
_READING_PARAMETERS = (
    ("columns", Optional[str], ColumnsOpt), ("time_unit", TimeUnit, TimeUnitOpt), ("window", Optional[str], WindowOpt),
    ("detrend", Detrend, DetrendOpt), ("resample", bool, ResampleOpt), ("comment", Optional[str], CommentOpt),
    ("skip_rows", int, SkipRowsOpt), ("sep", str, SepOpt), ("decimal", str, DecimalOpt),
    ("position_unit", Optional[PositionUnit], PositionUnitOpt), ("voltage_unit", Optional[VoltageUnit], VoltageUnitOpt),
)


def reading_options(fn):
    """Decorator of a command that reads records: its parameter ``reading`` becomes the reading options
    on the command line (_READING_PARAMETERS), handed to it as one dict (JSON-serialisable: run.json
    records it) in the commands' terms (commands._common.READING_DEFAULTS)."""
    import functools
    import inspect

    sig = inspect.signature(fn)
    params = list(sig.parameters.values())
    at = [p.name for p in params].index("reading")
    added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=opt, annotation=hint)
             for name, hint, opt in _READING_PARAMETERS]
    params = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in params]

    @functools.wraps(fn)
    def wrapper(**kwargs):
        got = {name: kwargs.pop(name) for name, _, _ in _READING_PARAMETERS}
        _finite(got)
        kwargs["reading"] = {"columns": got["columns"], "time_unit": got["time_unit"].value, "window": got["window"],
                             "detrend": got["detrend"].value, "resample": bool(got["resample"]),
                             "comment": got["comment"], "skip_rows": int(got["skip_rows"]),
                             "sep": "tab" if got["sep"] == "\t" else got["sep"], "decimal": got["decimal"],
                             "position_unit": None if got["position_unit"] is None else got["position_unit"].value,
                             "voltage_unit": None if got["voltage_unit"] is None else got["voltage_unit"].value}
        return fn(**kwargs)

    del wrapper.__wrapped__  # typer reads the signature below, not the function's own
    wrapper.__signature__ = sig.replace(parameters=params[:at] + added + params[at + 1:])
    hints = {k: v for k, v in typing.get_type_hints(fn).items() if k != "reading"}
    hints.update({name: hint for name, hint, _ in _READING_PARAMETERS})
    wrapper.__annotations__ = hints
    return wrapper


class Intersample(str, Enum):
    """The values the CLI accepts for an option (Intersample); .value is the library's string."""

    zoh = "zoh"
    foh = "foh"


IntersampleOpt = typer.Option(
    Intersample.zoh, "--intersample",
    help="How the input moves between samples: zoh (held, the rig's DAC) or foh (ramped, smooth generators).",
)


def _finite(options: dict) -> None:
    """Refuse NaN and infinite values of any numeric option, naming it."""
    import math

    from nanocal.errors import InputError

    for name, value in options.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(f"--{name.replace('_', '-')} must be a finite number, got {value}")


def _console(stderr: bool = False):
    """A rich console on stdout (results) or stderr (warnings), markup off (paths print as they are).
    On a terminal: colours, tables at the terminal's width, long lines left to the terminal (soft
    wrap: a path copies as one line); to a pipe or file: plain text, no ANSI codes, nothing wrapped."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    if stream.isatty():
        return Console(file=stream, highlight=False, markup=False, emoji=False, soft_wrap=True)
    return Console(file=stream, highlight=False, markup=False, emoji=False, color_system=None,
                   force_terminal=False, soft_wrap=True, width=100_000)


def _emit(results: dict, as_json: bool, name: str) -> None:
    """Print results: the JSON object alone on stdout, or the human rendering on stdout; the
    results' warnings go to stderr either way."""
    if as_json:
        from nanocal.fileio import to_jsonable

        sys.stdout.write(json.dumps(to_jsonable(results), allow_nan=False) + "\n")
        sys.stdout.flush()
    else:
        from nanocal.cli import render

        getattr(render, f"render_{name}")(_console(), results)
    if results.get("warnings"):
        from nanocal.cli import render

        render.render_warnings(_console(stderr=True), results["warnings"])


def _argv() -> list[str]:
    return ["nanocal", *sys.argv[1:]]


def _floats(text: str | None, option: str, what: str = "numbers") -> list[float] | None:
    """A comma-separated option ("0.5,-0.5") as floats; the error names the option."""
    import math

    from nanocal.errors import InputError

    if text is None:
        return None
    items = text.split(",")
    if text.strip().endswith(","):
        items = items[:-1]  # one trailing comma is harmless
    if any(not s.strip() for s in items):
        raise InputError(f"{option} has an empty item in {text!r}: give {what} separated by single commas")
    try:
        values = [float(s) for s in items]
    except ValueError:
        raise InputError(f"{option} must be {what} separated by commas, got {text!r}") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise InputError(f"{option} must be finite {what} separated by commas, got {text!r}")
    return values
