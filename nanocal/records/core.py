"""The Record (a validated record in memory) and the constants of the file rules (nanocal.records)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from nanocal.errors import InputError

__all__ = ["OPEN_COLUMNS", "CLOSED_COLUMNS", "KINDS", "MIN_ROWS", "POSITION_LIMIT_M", "VOLTAGE_LIMIT_V",
           "MAX_ABS_VALUE", "TIME_RTOL", "TIME_ATOL", "TIME_ROUNDING_CAP", "TIME_REPRESENTATION_ULPS",
           "RESAMPLE_MAX_JITTER", "RATE_FACTOR", "READ_EXTENSIONS", "TIME_UNITS", "POSITION_UNITS", "VOLTAGE_UNITS",
           "DETRENDS", "WRITE_EXTENSIONS",
           "required_columns", "Record"]


OPEN_COLUMNS = ("time_s", "voltage_V", "position_m")
CLOSED_COLUMNS = ("time_s", "reference_m", "position_m", "voltage_V")
KINDS = ("open", "closed", "auto")

#: fewest samples a record may have
MIN_ROWS = 10
#: |position| above this (in metres) is taken for a unit slip (micrometres or millimetres)
POSITION_LIMIT_M = 0.01
#: |voltage| above this is refused: the rig's DAC spans -10 V .. +10 V
VOLTAGE_LIMIT_V = 10.5
#: |value| above this is refused in every column, even with the `generic` option: the largest magnitude
#: of a model's numbers (nanocal.model.MAGNITUDE_RANGE), and the diagnosis's force terms (cubes of
#: position and velocity, squared in its fits) of such a record stay within double precision
MAX_ABS_VALUE = 1e30
#: uniform-sampling tolerance on each time step: TIME_RTOL * period + TIME_ATOL (+ rounding)
TIME_RTOL = 1e-6
TIME_ATOL = 1e-9
#: the allowance for time stamps rounded to a decimal resolution is capped at this fraction of
#: the sampling period (coarser time columns are refused)
TIME_ROUNDING_CAP = 0.01
#: float64 representation error allowed on each step, in units in the last place of max |t|: a
#: step is the difference of two stored time stamps, each within half a unit of the decimal text
#: (e.g. epoch time stamps near 1.7e9 s are stored to within 1.2e-7 s), and so is the median step
TIME_REPRESENTATION_ULPS = 4.0
#: jitter (|step - median step|) up to this fraction of the period can be resampled (``resample``)
RESAMPLE_MAX_JITTER = 0.10
#: a record's rate must be at least this multiple of the model's lowest natural frequency
RATE_FACTOR = 5.0

READ_EXTENSIONS = (".csv", ".parquet", ".mat")
#: the ``time_unit`` a record's time column may be in, and the divisor that makes it seconds
TIME_UNITS = {"s": 1.0, "ms": 1e3, "us": 1e6}
#: the ``position_unit`` a record's position columns (position_m, reference_m, position_y_m, ...) may be in,
#: and the factor that makes them metres
POSITION_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "nm": 1e-9}
#: the ``voltage_unit`` a record's voltage columns (voltage_V, ...) may be in, and the factor that makes them volts
VOLTAGE_UNITS = {"V": 1.0, "mV": 1e-3}
#: the ``detrend`` modes: nothing, the mean, or a least-squares straight line against time
DETRENDS = ("none", "offset", "linear")
WRITE_EXTENSIONS = (".csv", ".parquet")

_NAN_TEXT = {"nan", "+nan", "-nan"}
# Columns that hold positions in metres and so get the unit-slip check (the contract names
# position_m and reference_m; second-axis variants such as position_y_m are checked as well).
_POSITION_NAME = re.compile(r"^(position|reference)(_[A-Za-z0-9]+)*_m$")
# Columns that hold voltages in volts (voltage_V and variants such as voltage_y_V): converted by voltage_unit.
_VOLTAGE_NAME = re.compile(r"^voltage(_[A-Za-z0-9]+)*_V$")
_MAT_REFUSED_CLASSES = {"cell", "struct", "object", "opaque", "function_handle"}


def required_columns(kind: str) -> tuple[str, ...]:
    """The columns a record of ``kind`` ("open" or "closed") must have."""
    if kind == "open":
        return OPEN_COLUMNS
    if kind == "closed":
        return CLOSED_COLUMNS
    raise ValueError(f"kind must be 'open' or 'closed', not {kind!r}")


def _kind_label(kind: str) -> str:
    return "open-loop" if kind == "open" else "closed-loop"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class _Fixable(InputError):
    """A reading problem whose remedy is known (``fix``: {parameter: value}): read_record assumes the remedy
    and reads on, so that one message names every problem of the file (not one per run)."""

    def __init__(self, message: str, *, parameter=None, fix: dict | None = None) -> None:
        super().__init__(message, parameter=parameter)
        self.fix = dict(fix or {})


def _fail(source: str, message: str, parameter=None, fix: dict | None = None) -> InputError:
    """An error about ``source`` (the file); ``parameter`` names the option (or options) its hint mentions;
    ``fix`` ({parameter: value}) is the remedy the hint gives, when it is certain (see _Fixable)."""
    if fix:
        return _Fixable(f"{source}: {_one_line(message)}", parameter=parameter, fix=fix)
    return InputError(f"{source}: {_one_line(message)}", parameter=parameter)


def _where(index: int, line_offset) -> str:
    """'row N' (1-based data row), plus the file line when the data row maps onto one: ``line_offset``
    is the lines before the first data row, or an array of each data row's file line (a CSV read with
    comment lines or skipped rows)."""
    row = index + 1
    if line_offset is None:
        return f"row {row}"
    if isinstance(line_offset, np.ndarray):
        return f"row {row} (line {int(line_offset[index])})" if index < line_offset.size else f"row {row}"
    return f"row {row} (line {row + line_offset})"


def _fmt(value: float) -> str:
    return f"{value:.6g}"


# --------------------------------------------------------------------------------------------
# The record
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Record:
    """A validated record.

    ``frame`` holds every column of the file as float64, in file order, with a RangeIndex.
    The signal properties return fresh (writable) float64 copies.
    ``sample_rate_Hz`` is (n - 1) / (t[-1] - t[0]): the mean rate, which equals 1 / median step
    for exact time stamps and is more accurate when the time column was rounded on writing.
    ``processing`` says, one line each, what the reading options did to the file's data (column
    mapping, time unit, resampling, window, detrend), in the order done; empty when the data are as
    stored. ``warnings`` holds those of them a user must hear about (the interpolation of
    ``resample``), for the command to show and put in its report.
    """

    path: Path | None
    frame: pd.DataFrame = field(repr=False)
    kind: str
    sample_rate_Hz: float
    generic: bool = False
    source: str = "<memory>"
    processing: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.source == "<memory>" and self.path is not None:
            self.source = str(self.path)

    # ---- columns --------------------------------------------------------------------------
    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(str(c) for c in self.frame.columns)

    def has_column(self, name: str) -> bool:
        return name in self.frame.columns

    def column(self, name: str) -> np.ndarray:
        """The column ``name`` as a float64 array; InputError naming the file and column if absent."""
        if name not in self.frame.columns:
            have = ", ".join(self.columns)
            raise _fail(self.source, f"column '{name}' is missing (this file has {have})")
        return self.frame[name].to_numpy(dtype=np.float64, copy=True)

    @property
    def time_s(self) -> np.ndarray:
        return self.column("time_s")

    @property
    def voltage_V(self) -> np.ndarray:
        return self.column("voltage_V")

    @property
    def position_m(self) -> np.ndarray:
        return self.column("position_m")

    @property
    def reference_m(self) -> np.ndarray:
        if "reference_m" not in self.frame.columns:
            raise _fail(
                self.source,
                "column 'reference_m' is missing: this is an open-loop record "
                f"(closed-loop records need {', '.join(CLOSED_COLUMNS)})",
            )
        return self.column("reference_m")

    # ---- size -----------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        return int(len(self.frame))

    @property
    def sample_time_s(self) -> float:
        return 1.0 / self.sample_rate_Hz

    @property
    def duration_s(self) -> float:
        """Span of the time column, t[-1] - t[0] (not n / rate)."""
        t = self.frame["time_s"].to_numpy()
        return float(t[-1] - t[0])

    def __repr__(self) -> str:
        return (
            f"Record(source={self.source!r}, kind={self.kind!r}, n_samples={self.n_samples}, "
            f"sample_rate_Hz={self.sample_rate_Hz!r}, generic={self.generic}, "
            f"columns={list(self.columns)}"
            + (f", processing={self.processing!r})" if self.processing else ")")
        )
