"""The reading options (columns, time_unit, window, detrend) and ``read_record`` (nanocal.records)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nanocal.errors import InputError
from nanocal.records.checks import _build
from nanocal.records.core import DETRENDS, KINDS, MIN_ROWS, READ_EXTENSIONS, Record, TIME_UNITS, _fail, _fmt
from nanocal.records.readers import CsvDialect, _read_csv, _read_mat, _read_parquet, _stat_file

__all__ = ["read_record"]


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
