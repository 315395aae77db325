"""Reading, validating and writing data records (CSV, Parquet, MATLAB ``.mat``).

A *record* is a table of uniformly sampled signals with a ``time_s`` column (contract, section
"Data files"):

* open-loop records: ``time_s, voltage_V, position_m``;
* closed-loop records: ``time_s, reference_m, position_m, voltage_V``;
* extra numeric columns (``position_y_m``, ``force_N``, ...) are kept and ignored.

Every rule below is enforced with :class:`~nanocal.errors.InputError` (exit code 2) whose message
is one line that starts with the file path (or the ``source`` name for in-memory data) and says
what is wrong and, where it helps, what to do:

* the file exists, is readable, not empty, not binary, UTF-8 text (a BOM is accepted; CRLF line
  endings are accepted, lone CRs mixed with LF are not; ``;``- or tab-separated files are refused
  with a hint);
* one header row with unique, non-empty names; the required columns of the kind are present;
* every cell is a finite number (empty cells, NaN, +/-inf and text are refused, naming the
  column and the first bad row: data rows count from 1, and for CSV the file line is given too),
  within ±:data:`MAX_ABS_VALUE` (also with ``generic``);
* at least :data:`MIN_ROWS` samples;
* time strictly increasing and uniformly sampled (see :func:`_check_time` for the tolerance);
* unit slips (unless ``generic``): ``|position_m|`` or ``|reference_m|`` above
  :data:`POSITION_LIMIT_M` and ``|voltage_V|`` above :data:`VOLTAGE_LIMIT_V`.

Where a message's hint names an option of :func:`read_record` (``generic``, ``mat_columns``,
``columns``, ``window``, ``resample``, ``time_unit``), the InputError carries it in ``parameter`` so
that the command layer can reword it with the CLI's option. :func:`read_record`'s reading options
(``columns``, ``time_unit``, ``resample``, ``window``, ``detrend``) are applied around these checks
as its docstring says, and listed in ``Record.processing``. :func:`check_sample_rate` refuses a
rate implausible for the model the record goes with (the caller knows the model).

Writing (:func:`write_record`) is deterministic: the same data give byte-identical CSV (shortest
round-trip float text, ``\\n`` line endings) or Parquet files, written atomically and never over an
existing file unless asked.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from nanocal.errors import InputError

__all__ = [
    "OPEN_COLUMNS",
    "CLOSED_COLUMNS",
    "MIN_ROWS",
    "POSITION_LIMIT_M",
    "VOLTAGE_LIMIT_V",
    "MAX_ABS_VALUE",
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "Record",
    "read_record",
    "record_from_arrays",
    "write_record",
    "sha256_file",
    "required_columns",
    "check_sample_rate",
    "lowest_natural_frequency_Hz",
]

OPEN_COLUMNS = ("time_s", "voltage_V", "position_m")
CLOSED_COLUMNS = ("time_s", "reference_m", "position_m", "voltage_V")
KINDS = ("open", "closed", "auto")

#: fewest samples a record may have
MIN_ROWS = 10
#: |position| above this (in metres) is taken for a unit slip (micrometres or millimetres)
POSITION_LIMIT_M = 0.01
#: |voltage| above this is refused: the rig's DAC spans -10 V .. +10 V
VOLTAGE_LIMIT_V = 10.5
#: |value| above this is refused in every column, even with the `generic` option (squares would overflow)
MAX_ABS_VALUE = 1e100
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
#: the ``detrend`` modes: nothing, the mean, or a least-squares straight line against time
DETRENDS = ("none", "offset", "linear")
WRITE_EXTENSIONS = (".csv", ".parquet")

_NAN_TEXT = {"nan", "+nan", "-nan"}
# Columns that hold positions in metres and so get the unit-slip check (the contract names
# position_m and reference_m; second-axis variants such as position_y_m are checked as well).
_POSITION_NAME = re.compile(r"^(position|reference)(_[A-Za-z0-9]+)*_m$")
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


def _fail(source: str, message: str, parameter: str | None = None) -> InputError:
    """An error about ``source`` (the file); ``parameter`` names the option its hint mentions."""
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


# --------------------------------------------------------------------------------------------
# Shared validation
# --------------------------------------------------------------------------------------------


def _resolve_kind(kind: str, names: list[str]) -> str:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    if kind == "auto":
        return "closed" if "reference_m" in names else "open"
    return kind


def _check_required(source: str, names: list[str], kind: str) -> None:
    need = required_columns(kind)
    missing = [c for c in need if c not in names]
    if not missing:
        return
    quoted = ", ".join(f"'{c}'" for c in missing)
    what = f"column {quoted} is missing" if len(missing) == 1 else f"columns {quoted} are missing"
    msg = f"{what} ({_kind_label(kind)} records need {', '.join(need)})"
    lower = {n.lower(): n for n in names}
    near = [lower[c.lower()] for c in missing if c.lower() in lower]
    if near:
        msg += "; found " + ", ".join(f"'{n}'" for n in near) + " (names are case-sensitive)"
    example = ",".join(f"{c}=NAME" for c in missing)
    msg += f"; if the file names them otherwise, map them with columns (e.g. {example})"
    raise _fail(source, msg, parameter="columns")


def _check_duplicates(source: str, names: list[str]) -> None:
    seen: dict[str, int] = {}
    for j, name in enumerate(names):
        if name in seen:
            raise _fail(
                source,
                f"duplicate column name '{name}' (columns {seen[name] + 1} and {j + 1}); "
                "every column needs its own name",
            )
        seen[name] = j


def _check_finite(source: str, name: str, a: np.ndarray, line_offset: int | None) -> None:
    bad = ~np.isfinite(a)
    if not bad.any():
        return
    i = int(np.argmax(bad))
    if np.isnan(a[i]):
        raise _fail(source, f"column '{name}' has NaN at {_where(i, line_offset)}; every cell must be a finite number")
    raise _fail(
        source,
        f"column '{name}' has an infinite value ({a[i]}) at {_where(i, line_offset)}; "
        "every cell must be a finite number",
    )


def _check_magnitude(source: str, name: str, a: np.ndarray, line_offset: int | None) -> None:
    """Refuse values beyond MAX_ABS_VALUE, also with the `generic` option: no unit makes them meaningful and
    the sums of their squares (fits, norms, spectra) overflow double precision."""
    over = np.abs(a) > MAX_ABS_VALUE
    if not over.any():
        return
    i = int(np.argmax(over))
    raise _fail(
        source,
        f"column '{name}' reaches {_fmt(a[i])} at {_where(i, line_offset)}; values beyond ±{MAX_ABS_VALUE:g} are "
        "refused, whatever the units (their squares overflow double precision): rescale the column",
    )


def _decimal_quantum(t: np.ndarray) -> float:
    """The coarsest decimal step 10**-d (d = 0..12) on which every time stamp lies, else 0.

    Time stamps written with a fixed number of decimals (e.g. ``%.6f``) lie on such a grid; the
    steps between them then differ from the true period by up to one grid step.
    """
    scale = float(max(abs(t[0]), abs(t[-1])))  # t is increasing: the extremes are at the ends
    head = t[:4096]
    for d in range(13):
        m = 10.0**d
        if scale * m >= 1e12:  # beyond this the float products are too coarse to tell
            break
        s = head * m
        if np.max(np.abs(s - np.rint(s))) > 1e-3:
            continue
        s = t * m
        if np.max(np.abs(s - np.rint(s))) <= 1e-3:
            return 10.0**-d
    return 0.0


def _time_steps(source: str, t: np.ndarray, line_offset: int | None) -> np.ndarray:
    """The steps of the time column; refused unless time increases strictly."""
    d = np.diff(t)
    nonpos = d <= 0
    if nonpos.any():
        i = int(np.argmax(nonpos)) + 1  # index of the offending sample
        if d[i - 1] == 0:
            raise _fail(
                source,
                f"duplicate time stamp at {_where(i, line_offset)}: time_s = {float(t[i])!r} s "
                "repeats the previous row; time must increase strictly",
            )
        raise _fail(
            source,
            f"time decreases at {_where(i, line_offset)}: time_s = {float(t[i])!r} s after {float(t[i - 1])!r} s; "
            "time must increase strictly",
        )
    return d


def _step_tolerance(t: np.ndarray, h: float) -> tuple[float, float, float]:
    """(tolerance on |step - h|, the decimal resolution q of the time column, the part of q allowed)."""
    q = _decimal_quantum(t)
    allowance = min(q, TIME_ROUNDING_CAP * h)
    ulp = float(np.spacing(max(abs(float(t[0])), abs(float(t[-1])))))  # t increases: extremes at the ends
    return TIME_RTOL * h + TIME_ATOL + TIME_REPRESENTATION_ULPS * ulp + allowance, q, allowance


def _check_time(source: str, t: np.ndarray, line_offset: int | None) -> float:
    """Check strict increase and uniform sampling; return the sample rate in Hz.

    Tolerance on each step ``dt_k`` against the median step ``h``::

        |dt_k - h| <= 1e-6 * h + 1e-9 s + 4 ulp(max |t|) + min(q, 0.01 * h)

    where ``q`` is the decimal resolution the time column was written with (0 for binary or
    shortest-repr floats). The first three terms absorb floating-point error of exact time stamps
    (the third the float64 representation of large ones: epoch times near 1.7e9 s are stored to
    within 1.2e-7 s); the last accepts time stamps rounded to ``q`` (e.g. 6 decimals at 610 Hz
    give steps of 0.001639 s and 0.001640 s), as long as that rounding is below 1 % of the
    period. Jitter up to 10 % of the period is refused with a hint to ``resample``; a dropped or
    repeated sample, or larger jitter, is refused.
    """
    d = _time_steps(source, t, line_offset)
    h = float(np.median(d))
    tol, q, allowance = _step_tolerance(t, h)
    dev = np.abs(d - h)
    worst = float(dev.max())
    if worst > tol:
        i = int(np.argmax(dev > tol)) + 1
        msg = (
            f"time is not uniformly sampled: the step from row {i} to {_where(i, line_offset)} is "
            f"{_fmt(d[i - 1])} s, the median step is {_fmt(h)} s (tolerance {tol:.2g} s)"
        )
        if allowance < q < h * (1 - 1e-6) and worst <= q * (1 + 1e-6) + tol - allowance:  # q >= h: stamps exact
            msg += (
                f"; the time column is written with only {q:g} s resolution, too coarse for a "
                f"{_fmt(h)} s sample period: write the times with more digits"
            )
            raise _fail(source, msg)
        if worst <= RESAMPLE_MAX_JITTER * h:
            msg += (
                f"; the time stamps jitter by up to {worst:.3g} s ({100 * worst / h:.3g} % of the period): pass "
                "resample to interpolate the record onto a uniform time grid"
            )
            raise _fail(source, msg, parameter="resample")
        msg += (
            f"; a step differs from the median by {100 * worst / h:.3g} % of the period (a gap, a dropped or "
            f"repeated sample, or jitter beyond the {RESAMPLE_MAX_JITTER:.0%} that resample interpolates): "
            "cut the record at the gap (window) or fix its time column"
        )
        raise _fail(source, msg, parameter=("resample", "window"))
    return float((len(t) - 1) / (t[-1] - t[0]))


def _resample(source: str, names: list[str], arrays: list[np.ndarray],
              line_offset: int | None) -> tuple[list[np.ndarray], str | None]:
    """Jittered time stamps (up to RESAMPLE_MAX_JITTER of the period) replaced by a uniform grid of
    the same n samples and span, every other column linearly interpolated onto it: (arrays, what was
    done or None). Uniform time stamps are kept; larger jitter is left for :func:`_check_time` to refuse."""
    j = names.index("time_s")
    t = arrays[j]
    d = _time_steps(source, t, line_offset)
    h = float(np.median(d))
    tol, _q, _allowance = _step_tolerance(t, h)
    worst = float(np.abs(d - h).max())
    if worst <= tol:
        return arrays, "resample: the time stamps are uniform already; nothing interpolated"
    if worst > RESAMPLE_MAX_JITTER * h:
        return arrays, None
    n = t.size
    grid = t[0] + (t[-1] - t[0]) * (np.arange(n) / (n - 1))
    grid[-1] = t[-1]
    off = float(np.sqrt(np.mean((t - grid) ** 2)))
    out = [grid if k == j else np.interp(grid, t, a) for k, a in enumerate(arrays)]
    period = (t[-1] - t[0]) / (n - 1)
    return out, (f"resample: the time stamps jittered (steps up to {worst:.3g} s, {100 * worst / h:.3g} % of the "
                 f"period, off a uniform grid by {off:.3g} s rms); every column was linearly interpolated onto a "
                 f"uniform grid of the same {n} samples and span (period {_fmt(period)} s)")


def _check_units(source: str, names: list[str], arrays: list[np.ndarray], line_offset: int | None) -> None:
    for name, a in zip(names, arrays):
        if name == "voltage_V":
            over = np.abs(a) > VOLTAGE_LIMIT_V
            if over.any():
                i = int(np.argmax(over))
                raise _fail(
                    source,
                    f"column 'voltage_V' reaches {_fmt(a[i])} V at {_where(i, line_offset)}; the rig's "
                    f"DAC spans -10 V to +10 V (limit {VOLTAGE_LIMIT_V} V): check the column's units, "
                    "or pass generic for a non-rig record",
                    parameter="generic",
                )
        elif _POSITION_NAME.match(name):
            over = np.abs(a) > POSITION_LIMIT_M
            if over.any():
                i = int(np.argmax(over))
                raise _fail(
                    source,
                    f"column '{name}' reaches {_fmt(a[i])} at {_where(i, line_offset)} (limit "
                    f"{POSITION_LIMIT_M} m); positions must be in metres; this looks like micrometres "
                    "or millimetres; convert, or pass generic for a non-rig record",
                    parameter="generic",
                )


def _build(
    source: str,
    path: Path | None,
    names: list[str],
    arrays: list[np.ndarray],
    kind: str,
    generic: bool,
    line_offset: int | None,
    *,
    resample: bool = False,
    processing: list[str] | None = None,
) -> Record:
    """Validate float64 columns and build the Record (the checks shared by every format).

    ``resample``: interpolate jittered time stamps onto a uniform grid (:func:`_resample`) before
    the time check; ``processing``: what was done to the data before (the Record's first lines)."""
    _check_duplicates(source, names)
    kind = _resolve_kind(kind, names)
    _check_required(source, names, kind)
    n = len(arrays[0])
    if n == 0:
        raise _fail(source, "the record has no data rows")
    if n < MIN_ROWS:
        raise _fail(source, f"only {n} data row{'s' if n != 1 else ''}; a record needs at least {MIN_ROWS} samples")
    for name, a in zip(names, arrays):
        _check_finite(source, name, a, line_offset)
        _check_magnitude(source, name, a, line_offset)
    processing = list(processing or [])
    warned = []
    if resample:
        arrays, note = _resample(source, names, arrays, line_offset)
        if note is not None:
            processing.append(note)
            if not note.endswith("nothing interpolated"):
                warned.append(note)
    rate = _check_time(source, arrays[names.index("time_s")], line_offset)
    if not generic:
        _check_units(source, names, arrays, line_offset)
    frame = pd.DataFrame(dict(zip(names, arrays)), copy=False)
    return Record(path=path, frame=frame, kind=kind, sample_rate_Hz=rate, generic=bool(generic), source=source,
                  processing=processing, warnings=warned)


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------


def _stat_file(path: Path, source: str) -> None:
    try:
        st = path.stat()
    except FileNotFoundError:
        raise _fail(source, "file not found") from None
    except OSError as exc:
        raise _fail(source, f"cannot read the file ({exc.strerror or exc})") from None
    if path.is_dir():
        raise _fail(source, "is a folder, not a data file")
    if st.st_size == 0:
        raise _fail(source, "the file is empty")


#: the most text a gzipped CSV may unpack to [bytes] (a record of 10^6 samples is about 100 MB)
MAX_GZIP_TEXT_BYTES = 1 << 30


def _read_bytes(path: Path, source: str) -> bytes:
    try:
        if path.name.lower().endswith(".gz"):
            return _gunzip(path, source)
        return path.read_bytes()
    except OSError as exc:
        raise _fail(source, f"cannot read the file ({exc.strerror or exc})") from None


def _gunzip(path: Path, source: str) -> bytes:
    """The text of a gzipped CSV (.csv.gz), refused beyond MAX_GZIP_TEXT_BYTES or when not gzip."""
    import gzip
    import zlib

    try:
        with gzip.open(path, "rb") as f:
            data = f.read(MAX_GZIP_TEXT_BYTES + 1)
    except (gzip.BadGzipFile, EOFError, zlib.error) as exc:
        raise _fail(source, f"is not a readable gzip file ({exc})") from None
    if len(data) > MAX_GZIP_TEXT_BYTES:
        raise _fail(source, f"unpacks to more than {MAX_GZIP_TEXT_BYTES >> 20} MiB of text; unpack it and read the CSV")
    return data


def _looks_binary(data: bytes) -> bool:
    if b"\x00" in data:
        return True
    head = data[:4096]
    controls = sum(1 for b in head if (b < 32 and b not in (9, 10, 13)) or b == 127)
    return controls > 0.05 * max(len(head), 1)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _csv_text(path: Path, source: str) -> str:
    """The file as text: UTF-8 (a BOM is dropped), LF or CRLF line endings; else refused."""
    data = _read_bytes(path, source)
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    elif data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise _fail(source, "is UTF-16 text; save it as UTF-8 (comma-separated)")
    if not data.strip():
        raise _fail(source, "the file is empty")
    if _looks_binary(data):
        raise _fail(source, "holds binary data, not comma-separated text; is it the right file?")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise _fail(
            source,
            f"is not UTF-8 text (byte 0x{data[exc.start]:02x} on line {line}); save the file as UTF-8",
        ) from None
    if "\n" not in text and "\r" in text.rstrip("\r"):
        raise _fail(source, "uses CR-only line endings; save it with LF or CRLF line endings")
    lone_cr = re.search(r"\r(?!\n)", text)
    if lone_cr:  # LF and CR-only line endings mixed: refuse rather than guess where lines end
        line = text.count("\n", 0, lone_cr.start()) + 1
        raise _fail(
            source,
            f"line {line} holds a lone CR (an old Mac line ending) while other lines end with LF; "
            "save it with LF or CRLF line endings",
        )
    return text


#: the separators a CSV may use (``sep``): comma, semicolon, tab, bar; "tab" names the tab
SEPARATORS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "|": "|"}
DECIMALS = (".", ",")
_SEP_LABEL = {",": "commas", ";": "';'", "\t": "tabs", "|": "'|'"}
_SEP_HINT = {";": "';'", "\t": "tab", "|": "'|'", ",": "','"}
#: what a logger's comment line starts with, for the hint (comment lines are read only when asked)
_COMMENT_STARTS = ("#", "%", "//", ";")


@dataclass
class CsvDialect:
    """How a CSV file is written (read_record's ``comment``, ``skip_rows``, ``sep``, ``decimal``):
    lines starting with ``comment`` (after blanks) are not rows, ``skip_rows`` lines before the header
    are skipped (a logger's preamble), cells are separated by ``sep`` and use ``decimal`` as the
    decimal mark."""

    comment: str | None = None
    skip_rows: int = 0
    sep: str = ","
    decimal: str = "."

    @classmethod
    def checked(cls, comment: Any = None, skip_rows: Any = 0, sep: Any = ",", decimal: Any = ".") -> "CsvDialect":
        if comment is not None and (not isinstance(comment, str) or len(comment) != 1 or comment.isspace()
                                    or comment.isalnum() or comment in "-+.\"'"):
            raise InputError(f"comment must be one character that starts a comment line (e.g. '#'), got {comment!r}",
                             parameter="comment")
        if isinstance(skip_rows, bool) or not isinstance(skip_rows, numbers.Integral) or skip_rows < 0:
            raise InputError(f"skip_rows must be a whole number >= 0 (lines before the header), got {skip_rows!r}",
                             parameter="skip_rows")
        if not isinstance(sep, str) or sep not in SEPARATORS:
            raise InputError(f"sep must be one of ',', ';', 'tab', '|', got {sep!r}", parameter="sep")
        if not isinstance(decimal, str) or decimal not in DECIMALS:
            raise InputError(f"decimal must be '.' or ',', got {decimal!r}", parameter="decimal")
        sep = SEPARATORS[sep]
        if sep == decimal:
            raise InputError(f"sep and decimal are both {decimal!r}; a decimal comma needs another separator "
                             "(e.g. sep ';')", parameter=("sep", "decimal"))
        return cls(comment, int(skip_rows), sep, decimal)

    @property
    def is_default(self) -> bool:
        return self == CsvDialect()

    def notes(self) -> list[str]:
        out = []
        if self.skip_rows:
            out.append(f"skip_rows {self.skip_rows}: the first {self.skip_rows} line(s) of the file were skipped")
        if self.sep != ",":
            out.append(f"sep {_SEP_HINT[self.sep]}: cells separated by {_SEP_LABEL[self.sep]}")
        if self.decimal != ".":
            out.append(f"decimal {self.decimal!r}: numbers with a decimal comma")
        return out


def _csv_lines(text: str, source: str, dialect: CsvDialect) -> tuple[str, np.ndarray, list[str]]:
    """(the text from the header on, without comment lines; each remaining line's number in the file;
    notes of what was left out)."""
    lines = text.split("\n")
    numbers_ = np.arange(1, len(lines) + 1)
    notes = []
    if dialect.skip_rows:
        if dialect.skip_rows >= len(lines):
            raise _fail(source, f"skip_rows {dialect.skip_rows}: the file has only {len(lines)} lines",
                        parameter="skip_rows")
        lines, numbers_ = lines[dialect.skip_rows:], numbers_[dialect.skip_rows:]
    if dialect.comment is not None:
        keep = np.array([not ln.lstrip().startswith(dialect.comment) for ln in lines], dtype=bool)
        dropped = int((~keep).sum())
        if dropped:
            notes.append(f"comment {dialect.comment!r}: {dropped} comment line(s) left out")
        lines = [ln for ln, k in zip(lines, keep) if k]
        numbers_ = numbers_[keep]
        if not "".join(lines).strip():
            raise _fail(source, f"holds only comment lines (starting with {dialect.comment!r})")
    return "\n".join(lines), numbers_, notes


def _csv_header(text: str, source: str, dialect: CsvDialect = CsvDialect(), line: int = 1) -> tuple[list[str], str]:
    """(the column names of the header line, the text after it); refused unless a valid header row.
    ``line`` is the header's line in the file (for the messages)."""
    nl = text.find("\n")
    header = (text if nl < 0 else text[:nl]).rstrip("\r")
    if not header.strip():
        raise _fail(source, f"line {line} is empty; the first line must be the header row (e.g. time_s,voltage_V,position_m)")
    start = header.lstrip()
    if dialect.comment is None and start[:1] in "#%/" and any(start.startswith(c) for c in _COMMENT_STARTS):
        c = start[0]
        raise _fail(source, f"line {line} starts with {c!r}, a comment; the first line must be the header row "
                            f"(to leave out comment lines, pass comment {c!r}; a preamble of N lines: skip_rows N)",
                    parameter="comment")
    try:
        names = [n.strip() for n in next(csv.reader([header], delimiter=dialect.sep))]
    except (csv.Error, StopIteration) as exc:
        raise _fail(source, f"cannot read the header row ({exc})") from None
    if len(names) == 1:
        for sep in (";", "\t", "|", ","):
            if sep != dialect.sep and sep in header:
                raise _fail(source, f"columns must be separated by {_SEP_LABEL[dialect.sep]}; this file uses "
                                    f"{_SEP_LABEL[sep]} (pass sep {_SEP_HINT[sep]})", parameter="sep")
    if any(names) and all(_is_number(n.replace(dialect.decimal, ".")) for n in names if n):
        raise _fail(
            source,
            f"line {line} holds numbers, not column names; the first line must be the header row "
            "(e.g. time_s,voltage_V,position_m)",
        )
    for j, name in enumerate(names):
        if not name:
            hint = f" (a trailing {'comma' if dialect.sep == ',' else 'separator'}?)" if j == len(names) - 1 else ""
            raise _fail(source, f"column {j + 1} of the header has no name{hint}")
    _check_duplicates(source, names)

    body = "" if nl < 0 else text[nl + 1 :]
    if not body.strip():
        raise _fail(source, "has a header but no data rows")
    return names, body


def _columns(n: int) -> str:
    return f"{n} column" if n == 1 else f"{n} columns"


def _fields(line: str, sep: str) -> list[str]:
    try:
        return next(csv.reader([line.rstrip("\r")], delimiter=sep), [])
    except csv.Error:
        return []


def _units_row(body: str, names: list[str], dialect: CsvDialect) -> list[str] | None:
    """The first data line's cells when it is a units row (every cell text, none a number, as many as
    the header's, and the next line numeric); else None."""
    rows = body.split("\n", 2)
    if len(rows) < 2:
        return None
    first, second = _fields(rows[0], dialect.sep), _fields(rows[1], dialect.sep)
    if len(first) != len(names) or not any(c.strip() for c in first):
        return None
    if any(_is_number(c.strip().replace(dialect.decimal, ".")) for c in first if c.strip()):
        return None
    if not second or not all(_is_number(c.strip().replace(dialect.decimal, ".")) for c in second if c.strip()):
        return None
    return [c.strip() for c in first]


def _check_first_row(body: str, names: list[str], source: str, dialect: CsvDialect = CsvDialect(),
                     line: int = 2) -> None:
    """Refuse a first data row with more fields than the header (pandas would misread it)."""
    # pandas takes a first data row with more fields than the header for an implicit index (or,
    # with index_col=False, drops the extra fields), so that row is checked here; later rows with
    # too many fields raise a ParserError below.
    nl2 = body.find("\n")
    first = (body if nl2 < 0 else body[:nl2]).rstrip("\r")
    first_fields = _fields(first, dialect.sep)
    if len(first_fields) > len(names):
        hint, param = _sep_hint(first, dialect, len(names))
        raise _fail(source, f"line {line} has {len(first_fields)} fields but the header has {_columns(len(names))}{hint}",
                    parameter=param)


def _sep_hint(line: str, dialect: CsvDialect, n_names: int = 0) -> tuple[str, Any]:
    """(the hint for a row with more fields than the header, the parameters it names)."""
    if dialect.sep == "," and ";" in line:
        return "; with ';' between columns and ',' as the decimal mark, pass sep ';' and decimal ','", ("sep", "decimal")
    if n_names == 1:
        return "; is the header a logger's preamble line? pass skip_rows N to skip N lines before the header", "skip_rows"
    return "", None


def _parse_csv(text: str, names: list[str], source: str, dialect: CsvDialect = CsvDialect(),
               lines: np.ndarray | None = None) -> pd.DataFrame:
    """The parsed table (cells as pandas reads them); a ragged or unparsable file is refused.
    ``lines``: each line of ``text``'s file line number (default: line i is line i)."""
    text = text.rstrip() + "\n"  # trailing blank lines are not rows
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            frame = pd.read_csv(
                io.StringIO(text),
                sep=dialect.sep,
                decimal=dialect.decimal,
                header=0,
                engine="c",
                keep_default_na=False,
                na_values=[],
                skip_blank_lines=False,
                low_memory=False,
                index_col=False,
            )
    except pd.errors.ParserError as exc:
        msg = str(exc)
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", msg)
        if m:
            line = int(m.group(2))
            text_line = text.split("\n", line)[line - 1] if line > 0 else ""
            hint, param = _sep_hint(text_line, dialect, len(names))
            shown = int(lines[line - 1]) if lines is not None and 0 < line <= lines.size else line
            raise _fail(
                source,
                f"line {shown} has {m.group(3)} fields but the header has {_columns(len(names))}{hint}",
                parameter=param,
            ) from None
        raise _fail(source, f"cannot be parsed as CSV ({msg})") from None
    except (ValueError, UnicodeError) as exc:
        raise _fail(source, f"cannot be parsed as CSV ({exc})") from None
    if frame.shape[1] != len(names):
        raise _fail(source, f"the header has {len(names)} columns but the rows have {frame.shape[1]}")
    return frame


#: the columns a record is made of (a text cell in any of them is an error; other text columns are left out)
SIGNAL_COLUMNS = ("time_s", "voltage_V", "position_m", "reference_m")


def _read_csv(path: Path, source: str, dialect: CsvDialect = CsvDialect(),
              needed: frozenset = frozenset()) -> tuple[list[str], list[np.ndarray], Any, list[str], list[str] | None]:
    """(column names, float64 columns, each data row's file line, notes, the units row or None).

    A column that holds text and is not one the record is made of (SIGNAL_COLUMNS, the names in
    ``needed``, a position column) is left out with a note rather than refused."""
    text = _csv_text(path, source)
    body_text, lines, notes = _csv_lines(text, source, dialect)
    notes = dialect.notes() + notes
    names, body = _csv_header(body_text, source, dialect, int(lines[0]))
    units = _units_row(body, names, dialect)
    if units is not None:  # a units row under the header: not data
        nl = body_text.find("\n")
        nl2 = body_text.find("\n", nl + 1)
        body_text = body_text[: nl + 1] + body_text[nl2 + 1:]
        units_line = int(lines[1])
        lines = np.delete(lines, 1)
        body = body[body.find("\n") + 1:]
        notes.append(f"line {units_line} read as a units row ({', '.join(f'{n}: {u}' for n, u in zip(names, units))}), "
                     "not data")
    _check_first_row(body, names, source, dialect, int(lines[1]) if lines.size > 1 else 2)
    frame = _parse_csv(body_text, names, source, dialect, lines)
    row_lines = lines[1:]
    out_names, arrays = [], []
    for j, name in enumerate(names):
        col = frame.iloc[:, j]
        keep_strict = name in SIGNAL_COLUMNS or name in needed or bool(_POSITION_NAME.match(name))
        if not keep_strict and col.dtype.kind not in "fiu" and _text_column(col, dialect):
            notes.append(f"column '{name}' holds text, not numbers: left out")
            continue
        out_names.append(name)
        arrays.append(_csv_column(source, name, col, row_lines, dialect))
    return out_names, arrays, row_lines, notes, units


def _text_column(col: pd.Series, dialect: CsvDialect) -> bool:
    """Whether a column is text (most of its cells are not numbers), not a numeric column with a bad cell."""
    raw = col.astype(str).str.strip()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ok = pd.to_numeric(raw, errors="coerce").notna()
    return bool(ok.mean() < 0.5)


def _csv_column(source: str, name: str, col: pd.Series, lines: Any = 1,
                dialect: CsvDialect = CsvDialect()) -> np.ndarray:
    """Convert one parsed CSV column to float64, or refuse it naming the first bad cell (``lines``: the
    data rows' file lines, or the lines before the first)."""
    if col.dtype.kind in "fiu":
        return col.to_numpy(dtype=np.float64)
    raw = col.astype(str)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    bad = np.isnan(values)
    if col.dtype.kind == "b":  # True/False parsed as booleans: every cell is text
        bad[:] = True
    if bad.any():
        i = int(np.argmax(bad))
        cell = str(raw.iloc[i])
        where = _where(i, lines)
        if not cell.strip():
            raise _fail(source, f"column '{name}' has an empty cell at {where}; every cell must be a finite number")
        if cell.strip().lower() in _NAN_TEXT:
            raise _fail(source, f"column '{name}' has NaN at {where}; every cell must be a finite number")
        shown = cell if len(cell) <= 40 else cell[:37] + "..."
        hint, param = "", None
        if dialect.sep == "," and ";" in cell:
            hint, param = "; columns must be separated by commas; this line uses ';' (pass sep ';')", "sep"
        elif dialect.decimal == "." and re.fullmatch(r"[+-]?\d+,\d+([eE][+-]?\d+)?", cell.strip()):
            hint, param = "; a decimal comma? pass decimal ','", "decimal"
        raise _fail(source, f"column '{name}' has text {shown!r} at {where}, not a number{hint}", parameter=param)
    return values


def _read_parquet(path: Path, source: str) -> tuple[list[str], list[np.ndarray]]:
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    try:
        with pq.ParquetFile(path) as pf:
            table = pf.read()
    except (pa.ArrowException, OSError, ValueError) as exc:
        detail = re.sub(r"^Could not open Parquet input source '.*?':\s*", "", _one_line(str(exc)))
        raise _fail(source, f"is not a readable Parquet file (truncated or corrupt: {detail})") from None
    names = [str(n) for n in table.schema.names]
    try:
        meta = table.schema.pandas_metadata or {}
    except Exception:  # malformed pandas metadata: treat as none
        meta = {}
    index_columns = {c for c in meta.get("index_columns", []) if isinstance(c, str)}
    keep = [j for j, n in enumerate(names) if n not in index_columns]
    names = [names[j] for j in keep]
    _check_duplicates(source, names)
    if table.num_rows == 0:
        raise _fail(source, "has columns but no data rows")
    arrays = []
    for j, name in zip(keep, names):
        col = table.column(j)
        typ = col.type
        if not (pa.types.is_floating(typ) or pa.types.is_integer(typ)):
            raise _fail(source, f"column '{name}' holds {typ} values, not numbers")
        if col.null_count:
            i = int(np.argmax(pc.is_null(col).to_numpy(zero_copy_only=False)))
            raise _fail(source, f"column '{name}' has an empty cell (null) at {_where(i, None)}; every cell must be a finite number")
        arrays.append(np.asarray(col.to_numpy(), dtype=np.float64))
    return names, arrays


def _mat_vector(source: str, var: str, value: Any, column: str) -> np.ndarray:
    label = f"variable '{var}'" + (f" (for column '{column}')" if var != column else "")
    if not isinstance(value, np.ndarray) or value.ndim == 0:
        raise _fail(source, f"{label} is a scalar or text, not a numeric vector")
    if value.dtype.hasobject or value.dtype.kind not in "fiub":
        if value.dtype.kind == "c":
            raise _fail(source, f"{label} is complex; only real numeric vectors are read")
        raise _fail(source, f"{label} is not numeric (dtype {value.dtype}); only numeric vectors are read")
    if value.ndim != 1:
        raise _fail(source, f"{label} has shape {value.shape}; expected a vector")
    return np.asarray(value, dtype=np.float64)


def _load_mat(path: Path, source: str) -> tuple[dict[str, Any], list[str]]:
    """(the .mat file's content, its variable names in file order); cells, structs etc. refused."""
    import scipy.io as sio

    try:
        info = sio.whosmat(str(path), appendmat=False)
    except NotImplementedError:
        raise _fail(
            source,
            "is a MATLAB v7.3 (HDF5) file, which is not supported; save it with save(..., '-v7')",
        ) from None
    except Exception as exc:  # scipy raises many kinds (ValueError, OSError, IndexError, ...)
        raise _fail(source, f"is not a readable MATLAB .mat file ({type(exc).__name__}: {exc})") from None
    classes = {name: cls for name, _shape, cls in info}
    for name, _shape, cls in info:
        if cls in _MAT_REFUSED_CLASSES:
            raise _fail(
                source,
                f"variable '{name}' is a MATLAB {cls} array (it would load as Python objects); "
                ".mat records must hold plain numeric vectors only",
            )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            content = sio.loadmat(
                str(path),
                appendmat=False,
                squeeze_me=True,
                chars_as_strings=True,
                struct_as_record=True,
                mat_dtype=False,
            )
    except Exception as exc:
        raise _fail(source, f"is not a readable MATLAB .mat file ({type(exc).__name__}: {exc})") from None
    variables = [k for k in content if not k.startswith("__")]
    for var in variables:
        value = content[var]
        if isinstance(value, np.ndarray) and value.dtype.hasobject:
            raise _fail(
                source,
                f"variable '{var}' is an object array (MATLAB {classes.get(var, 'cell/struct')}); "
                ".mat records must hold plain numeric vectors only",
            )
    return content, variables


def _read_mat(
    path: Path, source: str, kind: str, mat_columns: Mapping[str, str] | None, option: str = "mat_columns"
) -> tuple[list[str], list[np.ndarray]]:
    """The record's columns from a .mat file; ``mat_columns`` ({column: variable}) is the mapping
    the caller passed as ``option`` (the name its errors give)."""
    mapping = dict(mat_columns or {})
    for col, var in mapping.items():
        if not isinstance(col, str) or not isinstance(var, str) or not col or not var:
            raise _fail(source, f"{option} must map column names to variable names, got {col!r}: {var!r}",
                        parameter=option)
    content, variables = _load_mat(path, source)

    def source_of(column: str) -> str:
        return mapping.get(column, column)

    if kind == "auto":
        kind = "closed" if source_of("reference_m") in variables else "open"
    need = list(required_columns(kind))
    wanted = need + [c for c in mapping if c not in need]
    missing = [c for c in wanted if source_of(c) not in variables]
    if missing:
        parts = [
            f"'{source_of(c)}'" + (f" (for column '{c}')" if source_of(c) != c else "") for c in missing
        ]
        what = "variable " + parts[0] + " is missing" if len(parts) == 1 else "variables " + ", ".join(parts) + " are missing"
        have = ", ".join(variables) if variables else "no variables"
        raise _fail(
            source,
            f"{what} ({_kind_label(kind)} records need {', '.join(need)}; "
            f"the file has {have}; map other names with {option} (column -> variable))",
            parameter=option,
        )

    used = {source_of(c): c for c in wanted}
    time_var = source_of("time_s")
    n = len(_mat_vector(source, time_var, content[time_var], "time_s"))
    names: list[str] = []
    arrays: list[np.ndarray] = []
    for var in variables:  # file order
        if var in used:
            column = used[var]
            a = _mat_vector(source, var, content[var], column)
            if len(a) != n:
                raise _fail(source, f"variable '{var}' has {len(a)} samples but '{time_var}' has {n}")
        else:
            value = content[var]
            if var in mapping or not (
                isinstance(value, np.ndarray)
                and value.ndim == 1
                and not value.dtype.hasobject
                and value.dtype.kind in "fiub"
                and len(value) == n
            ):
                continue  # scalars, text, matrices, other lengths: not columns of the record
            column, a = var, np.asarray(value, dtype=np.float64)
        names.append(column)
        arrays.append(a)
    return names, arrays


# --------------------------------------------------------------------------------------------
# Reading options (columns, time_unit, window, detrend; resample is in _build)
# --------------------------------------------------------------------------------------------


def _column_mapping(columns: Any) -> dict[str, str] | None:
    """``columns`` checked: None, or {record column: file column or .mat variable}, one-to-one."""
    if columns is None:
        return None
    if not isinstance(columns, Mapping):
        raise InputError(
            f"columns must map record columns to file columns, e.g. {{'time_s': 't'}}, got {columns!r}",
            parameter="columns",
        )
    mapping: dict[str, str] = {}
    for col, name in columns.items():
        if not isinstance(col, str) or not isinstance(name, str) or not col.strip() or not name.strip():
            raise InputError(
                f"columns must map column names to column (or .mat variable) names, got {col!r}: {name!r}",
                parameter="columns",
            )
        mapping[col.strip()] = name.strip()
    seen: dict[str, str] = {}
    for col, name in mapping.items():
        if name in seen:
            raise InputError(f"columns maps both '{seen[name]}' and '{col}' to '{name}'", parameter="columns")
        seen[name] = col
    return mapping


def _time_divisor(time_unit: Any) -> float:
    if not isinstance(time_unit, str) or time_unit not in TIME_UNITS:
        raise InputError(f"time_unit must be one of {', '.join(TIME_UNITS)}, got {time_unit!r}",
                         parameter="time_unit")
    return TIME_UNITS[time_unit]


def _window_bounds(window: Any) -> tuple[float | None, float | None] | None:
    """``window`` checked: None, or (start_s, stop_s) with either None, start < stop."""
    if window is None:
        return None
    shape = "window must be (start_s, stop_s) in seconds of the record's time, either may be None"
    if isinstance(window, (str, bytes)) or not hasattr(window, "__len__") or len(window) != 2:
        raise InputError(f"{shape}; got {window!r}", parameter="window")
    bounds = []
    for v in window:
        if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v)):
            raise InputError(f"{shape}; got {window!r}", parameter="window")
        bounds.append(None if v is None else float(v))
    start, stop = bounds
    if start is not None and stop is not None and not start < stop:
        raise InputError(f"window must start before it stops, got ({start:g}, {stop:g}) s", parameter="window")
    return start, stop


def _check_detrend(detrend: Any) -> str:
    if not isinstance(detrend, str) or detrend not in DETRENDS:
        raise InputError(f"detrend must be one of {', '.join(DETRENDS)}, got {detrend!r}", parameter="detrend")
    return detrend


def _map_columns(
    source: str, names: list[str], arrays: list[np.ndarray], mapping: Mapping[str, str]
) -> tuple[list[str], list[np.ndarray]]:
    """Rename file columns to record columns ({record column: file column}); a file column that
    has a mapped record column's name but is not itself mapped is dropped (the mapping wins)."""
    missing = [(col, name) for col, name in mapping.items() if name not in names]
    if missing:
        parts = ", ".join(f"'{name}' (for '{col}')" for col, name in missing)
        verb = "is" if len(missing) == 1 else "are"
        raise _fail(source, f"{parts} named in columns {verb} not in the file (it has {', '.join(names)})",
                    parameter="columns")
    record_name = {name: col for col, name in mapping.items()}
    out_names: list[str] = []
    out_arrays: list[np.ndarray] = []
    for name, a in zip(names, arrays):
        if name in record_name:
            out_names.append(record_name[name])
        elif name in mapping:
            continue  # shadowed by a mapped column of the same name
        else:
            out_names.append(name)
        out_arrays.append(a)
    return out_names, out_arrays


def _mapping_note(mapping: Mapping[str, str]) -> str | None:
    moved = [f"{col} from '{name}'" for col, name in mapping.items() if col != name]
    return "columns: " + ", ".join(moved) if moved else None


def _apply_window(rec: Record, start: float | None, stop: float | None) -> Record:
    """The samples with start <= t <= stop (the record's own time, s), as a new Record."""
    t = rec.frame["time_s"].to_numpy()
    keep = np.ones(t.size, dtype=bool)
    if start is not None:
        keep &= t >= start
    if stop is not None:
        keep &= t <= stop
    idx = np.flatnonzero(keep)
    shown = f"[{'' if start is None else f'{start:g}'}, {'' if stop is None else f'{stop:g}'}] s"
    if idx.size < MIN_ROWS:
        raise _fail(
            rec.source,
            f"the window {shown} keeps {idx.size} of the record's {t.size} samples "
            f"({_fmt(t[0])} s to {_fmt(t[-1])} s); a record needs at least {MIN_ROWS}",
            parameter="window",
        )
    i0, i1 = int(idx[0]), int(idx[-1]) + 1  # t increases: the kept samples are contiguous
    frame = rec.frame.iloc[i0:i1].reset_index(drop=True).copy()
    tw = frame["time_s"].to_numpy()
    rate = float((len(tw) - 1) / (tw[-1] - tw[0]))
    note = f"window {shown}: samples {i0 + 1} to {i1} of {t.size} kept ({_fmt(tw[0])} s to {_fmt(tw[-1])} s)"
    return Record(path=rec.path, frame=frame, kind=rec.kind, sample_rate_Hz=rate, generic=rec.generic,
                  source=rec.source, processing=[*rec.processing, note], warnings=list(rec.warnings))


def _apply_detrend(rec: Record, mode: str) -> None:
    """Remove the mean ("offset") or the least-squares line in time ("linear") from position_m
    and voltage_V, in place, and say so in ``rec.processing``.

    Closed-loop records are refused: there the reference is in the encoder's frame (an offset of
    the encoder is the controller's, not the record's) and the voltage holds the stage against
    the flexure, so neither may be detrended."""
    if rec.kind == "closed":
        raise InputError(
            f"{rec.source}: detrend applies to open-loop records only; in a closed-loop record the reference_m "
            "is in the encoder's own frame and voltage_V holds the stage against the flexure, so removing a "
            "mean or a line from them would change the physics (read it with detrend none)",
            parameter="detrend")
    t = rec.frame["time_s"].to_numpy(dtype=np.float64)
    tc = t - t.mean()
    parts = []
    for name, unit in (("position_m", "m"), ("voltage_V", "V")):
        x = rec.frame[name].to_numpy(dtype=np.float64)
        mean = float(x.mean())
        y = x - mean
        if mode == "linear":
            slope = float(tc @ y / (tc @ tc))
            y = y - slope * tc
            parts.append(f"{name} (mean {_fmt(mean)} {unit}, slope {_fmt(slope)} {unit}/s)")
        else:
            parts.append(f"{name} (mean {_fmt(mean)} {unit})")
        rec.frame[name] = y
    what = "the mean" if mode == "offset" else "a straight line (least squares against time_s)"
    rec.processing.append(f"detrend {mode}: removed {what} from " + " and ".join(parts))


_TIME_UNIT_TEXT = {"s": "s", "sec": "s", "seconds": "s", "ms": "ms", "msec": "ms", "us": "us", "µs": "us",
                   "μs": "us", "usec": "us"}


def _check_units_row(source: str, names: list[str], units: list[str], mapping: Mapping[str, str] | None,
                     time_unit: str) -> None:
    """Refuse a units row whose time unit contradicts ``time_unit`` (it was read as s but says ms)."""
    time_col = (mapping or {}).get("time_s", "time_s")
    cells = dict(zip(names, units)) if len(units) == len(names) else {}
    said = cells.get(time_col, "").strip().strip("[]()").strip().lower()
    unit = _TIME_UNIT_TEXT.get(said)
    if unit is not None and unit != time_unit:
        raise _fail(source, f"the units row gives the time column '{time_col}' in {said}, but it is read in {time_unit}; "
                            f"pass time_unit {unit}", parameter="time_unit")


def _read_file(path: Path, source: str, ext: str, kind: str, mapping: Mapping[str, str] | None,
               mat_columns: Mapping[str, str] | None, dialect: CsvDialect, time_unit: str) -> tuple:
    """(column names, float64 columns, the data rows' file lines or None, notes) of a file of any format."""
    if ext != ".csv" and not dialect.is_default:
        given = [k for k, v, d in (("comment", dialect.comment, None), ("skip_rows", dialect.skip_rows, 0),
                                   ("sep", dialect.sep, ","), ("decimal", dialect.decimal, ".")) if v != d]
        raise _fail(source, f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to CSV files only",
                    parameter=tuple(given))
    _stat_file(path, source)
    if ext == ".csv":
        names, arrays, lines, notes, units = _read_csv(path, source, dialect, frozenset((mapping or {}).values()))
        if units is not None:
            _check_units_row(source, names, units, mapping, time_unit)
        return names, arrays, lines, notes
    if ext == ".parquet":
        names, arrays = _read_parquet(path, source)
    elif mapping is not None:
        names, arrays = _read_mat(path, source, kind, mapping, "columns")
    else:
        names, arrays = _read_mat(path, source, kind, mat_columns)
    return names, arrays, None, []


def read_record(
    path: str | Path,
    kind: str = "open",
    *,
    generic: bool = False,
    mat_columns: Mapping[str, str] | None = None,
    columns: Mapping[str, str] | None = None,
    time_unit: str = "s",
    window: tuple[float | None, float | None] | None = None,
    detrend: str = "none",
    resample: bool = False,
    comment: str | None = None,
    skip_rows: int = 0,
    sep: str = ",",
    decimal: str = ".",
) -> Record:
    """Read and validate a record from ``.csv``, ``.parquet`` or ``.mat``.

    ``kind`` is "open", "closed" or "auto" (closed when a ``reference_m`` column is present).
    ``generic`` accepts any scale (no unit-slip checks).

    Reading options (CONTRACT.md, "Reading options"):

    - ``columns``: {record column: name in the file}, e.g. ``{"time_s": "t", "voltage_V": "u",
      "position_m": "y"}``: which CSV or Parquet column, or which ``.mat`` variable, holds each
      signal; unmapped columns use their own name. ``mat_columns`` is the older spelling, for
      ``.mat`` files only; give one or the other.
    - ``time_unit``: "s" (default), "ms" or "us": the unit of the file's time column; it is
      converted to seconds before the checks (``time_s`` of the record is always in s).
    - ``window``: (start_s, stop_s): keep the samples with start_s <= t <= stop_s, in seconds of
      the record's own time; either may be None (no bound). The whole file is checked first.
    - ``resample``: time stamps that jitter by up to 10 % of the period (:data:`RESAMPLE_MAX_JITTER`)
      are replaced by a uniform grid of the same number of samples and span, and every other column
      is linearly interpolated onto it (listed in ``Record.warnings`` too). Without it such a record
      is refused with a message that names ``resample``; larger jitter is refused either way.
    - ``detrend``: "none" (default), "offset" (remove the mean) or "linear" (remove the
      least-squares straight line in time) from ``position_m`` and ``voltage_V``, over the window.
    - CSV only: ``comment`` (one character: lines starting with it are left out), ``skip_rows`` (lines
      before the header, a logger's preamble), ``sep`` (",", ";", "tab" or "|") and ``decimal`` ("." or
      ","). A units row right under the header (every cell text, e.g. ``s,V,m``) is read as such and
      left out; a time unit it names that contradicts ``time_unit`` is refused. A text column that is
      not one of the record's signals (a status or comment column) is left out.

    What the options did is listed in ``Record.processing``. Raises InputError (one line,
    starting with the path) for a file that breaks the rules; a bad option value raises
    InputError naming the parameter (``InputError.parameter``).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    mapping = _column_mapping(columns)
    if mapping is not None and mat_columns:
        raise InputError("columns and mat_columns both given; mat_columns is the older name of columns, "
                         "give one of them", parameter="columns")
    divisor = _time_divisor(time_unit)
    bounds = _window_bounds(window)
    detrend = _check_detrend(detrend)
    if not isinstance(resample, (bool, np.bool_)):
        raise InputError(f"resample must be True or False, got {resample!r}", parameter="resample")
    dialect = CsvDialect.checked(comment, skip_rows, sep, decimal)
    source = str(path)
    path = Path(path)
    ext = ".csv" if path.name.lower().endswith(".csv.gz") else path.suffix.lower()
    if ext not in READ_EXTENSIONS:
        shown = ext or "(none)"
        raise _fail(source, f"unknown extension '{shown}'; use .csv (also gzipped, .csv.gz), .parquet or .mat")
    if mat_columns and ext != ".mat":
        raise _fail(source, "a .mat column mapping (mat_columns) applies to .mat files only", parameter="mat_columns")
    names, arrays, line_offset, csv_notes = _read_file(path, source, ext, kind, mapping, mat_columns, dialect, time_unit)
    if not names:
        raise _fail(source, "has no columns")
    if mapping is not None and ext != ".mat":
        names, arrays = _map_columns(source, names, arrays, mapping)
    processing = list(csv_notes)
    note = _mapping_note(mapping if mapping is not None else (mat_columns or {}))
    if note:
        processing.append(note)
    if divisor != 1.0 and "time_s" in names:
        i = names.index("time_s")
        arrays[i] = arrays[i] / divisor
        processing.append(f"time_unit {time_unit}: the time column was in {time_unit}, divided by {divisor:g} to s")
    rec = _build(source, path, names, arrays, kind, generic, line_offset, resample=bool(resample),
                 processing=processing)
    if bounds is not None:
        rec = _apply_window(rec, *bounds)
    if detrend != "none":
        _apply_detrend(rec, detrend)
    return rec


def record_from_arrays(
    columns: Mapping[str, Any],
    *,
    kind: str,
    generic: bool = False,
    source: str = "<memory>",
) -> Record:
    """Build a Record from in-memory 1-D arrays, with the same validation as :func:`read_record`.

    ``source`` names the data in error messages (e.g. "virtual rig" or an output file name).
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    names: list[str] = []
    arrays: list[np.ndarray] = []
    for name, value in columns.items():
        name = str(name)
        a = np.asarray(value)
        if a.dtype.hasobject or a.dtype.kind not in "fiub":
            raise _fail(source, f"column '{name}' is not numeric (dtype {a.dtype})")
        if a.ndim != 1:
            raise _fail(source, f"column '{name}' has shape {a.shape}; expected a 1-D array")
        names.append(name)
        arrays.append(np.array(a, dtype=np.float64, copy=True))
    lengths = {len(a) for a in arrays}
    if len(lengths) > 1:
        desc = ", ".join(f"{n}: {len(a)}" for n, a in zip(names, arrays))
        raise _fail(source, f"columns differ in length ({desc})")
    return _build(source, None, names, arrays, kind, generic, None)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _frame_columns(source: str, obj: Any) -> tuple[list[str], list[np.ndarray]]:
    if isinstance(obj, Record):
        frame = obj.frame
    elif isinstance(obj, pd.DataFrame):
        frame = obj
    elif isinstance(obj, Mapping):
        frame = pd.DataFrame({str(k): np.asarray(v) for k, v in obj.items()})
    else:
        raise TypeError(f"write_record expects a Record, a DataFrame or a mapping of arrays, not {type(obj).__name__}")
    names = [str(c) for c in frame.columns]
    for name in names:
        if not name or "\n" in name or "\r" in name:
            raise ValueError(f"{source}: column name {name!r} cannot be written")
    _check_duplicates(source, names)
    arrays = []
    for j, name in enumerate(names):
        col = frame.iloc[:, j]
        if col.dtype.kind not in "fiub":
            raise TypeError(f"{source}: column '{name}' is not numeric (dtype {col.dtype})")
        arrays.append(col.to_numpy(dtype=np.float64))
    return names, arrays


def record_bytes(obj: Any, ext: str, *, source: str = "<memory>") -> bytes:
    """The exact bytes :func:`write_record` writes for ``obj`` as ``ext`` (".csv" or ".parquet")."""
    names, arrays = _frame_columns(source, obj)
    if ext == ".csv":
        frame = pd.DataFrame(dict(zip(names, arrays)), copy=False)
        text = frame.to_csv(index=False, lineterminator="\n", float_format=None, na_rep="NaN")
        return text.encode("utf-8")
    if ext == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_arrays([pa.array(a, type=pa.float64()) for a in arrays], names=names)
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf, compression="snappy")
        return buf.getvalue().to_pybytes()
    raise ValueError(f"cannot encode records as {ext!r}")


def write_record(path: str | Path, record_or_frame: Any, *, overwrite: bool = False) -> Path:
    """Write a Record (or DataFrame / mapping of arrays) as ``.csv`` or ``.parquet``.

    CSV: one header row, shortest round-trip float text, ``\\n`` line endings, no index.
    Parquet: float64 columns, no pandas metadata, snappy. Both are deterministic (the same data
    give byte-identical files) and read back exactly. The file is written atomically; an existing
    file is refused with InputError unless ``overwrite``. Returns the path.
    """
    from nanocal.fileio import atomic_write_bytes

    source = str(path)
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in WRITE_EXTENSIONS:
        shown = ext or "(none)"
        raise _fail(source, f"unknown extension '{shown}'; records are written as .csv or .parquet")
    data = record_bytes(record_or_frame, ext, source=source)
    return atomic_write_bytes(path, data, overwrite=overwrite)


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (InputError naming the file if it cannot be read)."""
    from nanocal.fileio import sha256_file as _sha256

    try:
        return _sha256(path)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the file ({exc.strerror or exc})") from None


def read(path: str | Path, columns: Mapping[str, str] | None = None, time_unit: str = "s",
         window: tuple[float | None, float | None] | None = None, detrend: str = "none", *, kind: str = "auto",
         generic: bool = False, resample: bool = False, comment: str | None = None, skip_rows: int = 0,
         sep: str = ",", decimal: str = ".") -> Record:
    """The public API's reader (``nanocal.read_record``): :func:`read_record` with the contract's
    argument order and ``kind="auto"`` (a ``reference_m`` column makes it a closed-loop record); the CSV
    dialect options as read_record's."""
    return read_record(path, kind, generic=generic, columns=columns, time_unit=time_unit, window=window,
                       detrend=detrend, resample=resample, comment=comment, skip_rows=skip_rows, sep=sep,
                       decimal=decimal)


def as_record(record: Any, parameter: str = "record", *, kind: str = "auto", generic: bool = False) -> Record:
    """``record`` as a Record: a Record as it is, a record file's path read (``kind``, ``generic``); anything
    else is a TypeError that says what to pass."""
    if isinstance(record, Record):
        return record
    if isinstance(record, (str, Path)):
        return read_record(record, kind, generic=generic)
    raise TypeError(f"{parameter} must be a nanocal Record (nanocal.read_record(path)) or the path of a record file, "
                    f"not {type(record).__name__}")


def as_records(records: Any, parameter: str = "records", *, kind: str = "auto", generic: bool = False) -> list[Record]:
    """A Record, a path or a sequence of them, as a list of Records (see as_record)."""
    if isinstance(records, (Record, str, Path)):
        return [as_record(records, parameter, kind=kind, generic=generic)]
    if not isinstance(records, (list, tuple)):
        raise TypeError(f"{parameter} must be a list of nanocal Records or record file paths, not "
                        f"{type(records).__name__}")
    return [as_record(r, f"{parameter}[{i}]", kind=kind, generic=generic) for i, r in enumerate(records)]


def lowest_natural_frequency_Hz(model: Any) -> float | None:
    """The lowest natural frequency of a StageModel [Hz]: its linear part's sqrt(k/m) / 2 pi
    (eq. 3.4) and every extra ``resonance`` mode's frequency_hz; None when it has neither."""
    lin = model.linear
    freqs = []
    if lin.mass_kg > 0 and lin.stiffness_N_per_m > 0:
        freqs.append(math.sqrt(lin.stiffness_N_per_m / lin.mass_kg) / (2 * math.pi))
    for e in model.effects:
        f = e.params.get("frequency_hz")  # an extra mode's frequency (resonance)
        if isinstance(f, float) and math.isfinite(f) and f > 0:
            freqs.append(float(f))
    return min(freqs) if freqs else None


def check_sample_rate(rec: Record, natural_frequency_Hz: float | None, *, time_unit: str = "s",
                      what: str = "the model") -> None:
    """Refuse a record whose sample rate is below :data:`RATE_FACTOR` times ``natural_frequency_Hz``
    (the lowest natural frequency of the model it will be compared with): such a rate is a unit
    slip of the time column (milliseconds read as seconds make a 1 kHz record "1 Hz") far more
    often than a real record. ``time_unit`` is the unit the time column was read in (the hint
    names the unit that would make the rate plausible); ``what`` names the model in the message.
    Records read with ``generic`` are exempt (any system, any rate); so is a model without a
    natural frequency (None, 0 or not finite)."""
    f = natural_frequency_Hz
    if rec.generic or f is None or not math.isfinite(f) or f <= 0:
        return
    rate = rec.sample_rate_Hz
    if rate >= RATE_FACTOR * f:
        return
    base = TIME_UNITS.get(time_unit, 1.0)
    fits = [u for u, div in TIME_UNITS.items() if div > base and rate * div / base >= RATE_FACTOR * f]
    hint = (f"if the time column is in {fits[0]}, pass time_unit {fits[0]}" if fits else
            "check the time column's unit (time_unit)")
    raise _fail(
        rec.source,
        f"the sample rate {rate:.4g} Hz (from time_s read in {time_unit}) is below {RATE_FACTOR:g} times the lowest "
        f"natural frequency of {what}, {f:.4g} Hz; too slow to identify or compare anything: {hint}; "
        "or, for a record of another system, pass generic",
        parameter=("time_unit", "generic"),
    )
