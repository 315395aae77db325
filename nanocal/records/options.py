"""The reading options (columns, time_unit, position_unit, voltage_unit, window, detrend) and ``read_record``
(nanocal.records)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nanocal.errors import InputError
from nanocal.records.checks import _build
from nanocal.records.core import (DETRENDS, KINDS, MIN_ROWS, POSITION_UNITS, READ_EXTENSIONS, Record, TIME_UNITS,
                                  VOLTAGE_UNITS, _POSITION_NAME, _VOLTAGE_NAME, _fail, _fmt, _one_line)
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


def _column_unit(value: Any, parameter: str, units: Mapping[str, float]) -> str | None:
    """``position_unit`` / ``voltage_unit`` checked: None (the file's units row, else SI) or one of ``units``."""
    if value is None:
        return None
    if not isinstance(value, str) or value not in units:
        raise InputError(f"{parameter} must be one of {', '.join(units)}, got {value!r}", parameter=parameter)
    return value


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
_POSITION_UNIT_TEXT = {"m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m", "mm": "mm", "um": "um",
                       "µm": "um", "μm": "um", "micron": "um", "microns": "um", "nm": "nm"}
_VOLTAGE_UNIT_TEXT = {"v": "V", "volt": "V", "volts": "V", "mv": "mV", "millivolt": "mV", "millivolts": "mV"}


def _signal_kind(column: str) -> str | None:
    if column == "time_s":
        return "time"
    if _POSITION_NAME.match(column):
        return "position"
    if _VOLTAGE_NAME.match(column):
        return "voltage"
    return None


def _units_row_units(source: str, names: list[str], units: list[str] | None, mapping: Mapping[str, str] | None,
                     time_unit: str, position_unit: str | None, voltage_unit: str | None,
                     generic: bool) -> dict[str, str]:
    """{record column: unit} that a CSV's units row declares for the record's time, position and voltage
    columns; a unit that contradicts the reading option given (time_unit always, position_unit and
    voltage_unit when not None) is refused naming the option to pass, and a unit nanocal cannot convert is
    refused unless ``generic`` (any units)."""
    if units is None or len(units) != len(names):
        return {}
    record_of = {name: col for col, name in (mapping or {}).items()}
    tables = {"time": (_TIME_UNIT_TEXT, time_unit, "time_unit"), "position": (_POSITION_UNIT_TEXT, position_unit,
                                                                              "position_unit"),
              "voltage": (_VOLTAGE_UNIT_TEXT, voltage_unit, "voltage_unit")}
    out: dict[str, str] = {}
    for name, cell in zip(names, units):
        column = record_of.get(name, name)
        kind = _signal_kind(column)
        said = cell.strip().strip("[]()").strip()
        if kind is None or not said or said == "-":
            continue
        table, given, parameter = tables[kind]
        unit = table.get(said if kind == "position" and said.startswith(("µ", "μ")) else said.lower())
        label = f"'{name}'" + (f" (for {column})" if column != name else "")
        if unit is None:
            if generic:
                continue  # any units: the column is read as it is
            known = ", ".join(dict.fromkeys(table.values()))
            raise _fail(source, f"the units row gives column {label} in {said!r}, which is not a {kind} unit nanocal "
                                f"converts ({known}); convert the column, or pass generic for a non-rig record",
                        parameter="generic")
        if given is not None and unit != given:
            what = "the time column" if kind == "time" else "column"
            raise _fail(source, f"the units row gives {what} {label} in {said}, but it is read in {given}; "
                                f"pass {parameter} {unit}", parameter=parameter, fix={parameter: unit})
        out[column] = unit
    return out


def _convert_units(names: list[str], arrays: list[np.ndarray], declared: Mapping[str, str],
                   position_unit: str | None, voltage_unit: str | None) -> list[str]:
    """Scale the position and voltage columns to m and V, in place (each by the unit its units row declares,
    else by ``position_unit`` / ``voltage_unit``); the notes of what was converted."""
    done: dict[tuple[str, str, str], list[str]] = {}
    for i, name in enumerate(names):
        kind = _signal_kind(name)
        if kind not in ("position", "voltage"):
            continue
        option = position_unit if kind == "position" else voltage_unit
        unit = declared.get(name) or option
        factors = POSITION_UNITS if kind == "position" else VOLTAGE_UNITS
        if unit is None or factors[unit] == 1.0:
            continue
        arrays[i] = arrays[i] * factors[unit]
        how = "the units row" if name in declared else f"{kind}_unit {unit}"
        done.setdefault((kind, unit, how), []).append(name)
    notes = []
    for (kind, unit, how), cols in done.items():
        si = "m" if kind == "position" else "V"
        factor = (POSITION_UNITS if kind == "position" else VOLTAGE_UNITS)[unit]
        notes.append(f"{how}: {', '.join(cols)} {'was' if len(cols) == 1 else 'were'} in {unit}, multiplied by "
                     f"{factor:g} to {si}")
    return notes


def _read_file(path: Path, source: str, ext: str, kind: str, mapping: Mapping[str, str] | None,
               mat_columns: Mapping[str, str] | None, dialect: CsvDialect) -> tuple:
    """(column names, float64 columns, the data rows' file lines or None, notes, the CSV's units row or None)
    of a file of any format."""
    if ext != ".csv" and not dialect.is_default:
        given = [k for k, v, d in (("comment", dialect.comment, None), ("skip_rows", dialect.skip_rows, 0),
                                   ("sep", dialect.sep, ","), ("decimal", dialect.decimal, ".")) if v != d]
        raise _fail(source, f"{', '.join(given)} appl{'ies' if len(given) == 1 else 'y'} to CSV files only",
                    parameter=tuple(given))
    _stat_file(path, source)
    if ext == ".csv":
        return _read_csv(path, source, dialect, frozenset((mapping or {}).values()))
    if ext == ".parquet":
        names, arrays = _read_parquet(path, source)
    elif mapping is not None:
        names, arrays = _read_mat(path, source, kind, mapping, "columns")
    else:
        names, arrays = _read_mat(path, source, kind, mat_columns)
    return names, arrays, None, [], None


def read_record(
    path: str | Path,
    kind: str = "open",
    *,
    generic: bool = False,
    mat_columns: Mapping[str, str] | None = None,
    columns: Mapping[str, str] | None = None,
    time_unit: str = "s",
    position_unit: str | None = None,
    voltage_unit: str | None = None,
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
    - ``position_unit``: "m", "mm", "um" or "nm": the unit of the file's position columns (position_m,
      reference_m, position_y_m, ...), converted to metres before the checks; ``voltage_unit``: "V" or "mV",
      the unit of its voltage columns (voltage_V, ...), converted to volts. None (default): the unit a CSV's
      units row declares for the column, else m and V. A units row that contradicts a unit given is refused.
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
      left out: its position and voltage units are converted (e.g. ``um``, ``mV``), a time unit that
      contradicts ``time_unit`` is refused, and so is a unit nanocal cannot convert (unless ``generic``).
      A text column that is not one of the record's signals (a status or comment column) is left out.

    What the options did is listed in ``Record.processing``. Raises InputError (one line,
    starting with the path) for a file that breaks the rules; a bad option value raises
    InputError naming the parameter (``InputError.parameter``). Problems whose remedy is certain
    (a comment line, the separator, the decimal mark, a unit of the units row) are collected: the one
    error names every one of them, each with the parameter to pass, and its ``parameter`` names them all.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    mapping = _column_mapping(columns)
    if mapping is not None and mat_columns:
        raise InputError("columns and mat_columns both given; mat_columns is the older name of columns, "
                         "give one of them", parameter="columns")
    _time_divisor(time_unit)
    position_unit = _column_unit(position_unit, "position_unit", POSITION_UNITS)
    voltage_unit = _column_unit(voltage_unit, "voltage_unit", VOLTAGE_UNITS)
    bounds = _window_bounds(window)
    detrend = _check_detrend(detrend)
    if not isinstance(resample, (bool, np.bool_)):
        raise InputError(f"resample must be True or False, got {resample!r}", parameter="resample")
    CsvDialect.checked(comment, skip_rows, sep, decimal)
    source = str(path)
    path = Path(path)
    ext = ".csv" if path.name.lower().endswith(".csv.gz") else path.suffix.lower()
    if ext not in READ_EXTENSIONS:
        shown = ext or "(none)"
        raise _fail(source, f"unknown extension '{shown}'; use .csv (also gzipped, .csv.gz), .parquet or .mat")
    if mat_columns and ext != ".mat":
        raise _fail(source, "a .mat column mapping (mat_columns) applies to .mat files only", parameter="mat_columns")
    given = dict(comment=comment, skip_rows=skip_rows, sep=sep, decimal=decimal, time_unit=time_unit,
                 position_unit=position_unit, voltage_unit=voltage_unit)
    problems: list[InputError] = []
    assumed: dict[str, Any] = {}
    rec = None
    while rec is None:
        try:
            rec = _read_checked(path, source, ext, kind, generic, mapping, mat_columns, bool(resample),
                                **{**given, **assumed})
        except InputError as exc:
            problems.append(exc)
            fix = getattr(exc, "fix", None)
            if not fix or any(k in assumed for k in fix) or len(problems) >= 8:
                break
            assumed.update(fix)  # read on as if the remedy had been given: the next problem, if any
    if problems:
        raise _all_problems(source, problems)
    if bounds is not None:
        rec = _apply_window(rec, *bounds)
    if detrend != "none":
        _apply_detrend(rec, detrend)
    return rec


def _all_problems(source: str, problems: list[InputError]) -> InputError:
    """One error for the problems one read found (the first as it is when it is the only one)."""
    if len(problems) == 1:
        return problems[0]
    prefix = f"{source}: "
    parts = [str(p)[len(prefix):] if str(p).startswith(prefix) else str(p) for p in problems]
    names: list[str] = []
    for p in problems:
        for n in p.parameter if isinstance(p.parameter, tuple) else (p.parameter,):
            if n and n not in names:
                names.append(n)
    text = "; ".join(f"({i}) {part}" for i, part in enumerate(parts, 1))
    return InputError(f"{source}: {len(parts)} problems: {_one_line(text)}", parameter=tuple(names))


def _read_checked(path: Path, source: str, ext: str, kind: str, generic: bool, mapping: Mapping[str, str] | None,
                  mat_columns: Mapping[str, str] | None, resample: bool, *, comment, skip_rows, sep, decimal,
                  time_unit: str, position_unit: str | None, voltage_unit: str | None) -> Record:
    """The file read with these options, its units converted, and checked (the Record before window and detrend)."""
    dialect = CsvDialect.checked(comment, skip_rows, sep, decimal)
    divisor = _time_divisor(time_unit)
    names, arrays, line_offset, csv_notes, units = _read_file(path, source, ext, kind, mapping, mat_columns, dialect)
    declared = _units_row_units(source, names, units, mapping, time_unit, position_unit, voltage_unit, generic)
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
    processing += _convert_units(names, arrays, declared, position_unit, voltage_unit)
    try:
        return _build(source, path, names, arrays, kind, generic, line_offset, resample=resample,
                      processing=processing)
    except InputError as exc:
        hint = _time_unit_hint(names, units, time_unit) if exc.parameter == "columns" else None
        if hint is None:
            raise
        raise InputError(f"{exc}; {hint}", parameter=("columns", "time_unit")) from None


def _time_unit_hint(names: list[str], units: list[str] | None, time_unit: str) -> str | None:
    """When the record's columns are not found: the units row's time unit of a column that is none of the
    record's, if it is not ``time_unit`` (said with the columns, not one run later)."""
    if units is None or len(units) != len(names):
        return None
    for name, cell in zip(names, units):
        unit = _TIME_UNIT_TEXT.get(cell.strip().strip("[]()").strip().lower())
        if _signal_kind(name) is None and unit is not None and unit != time_unit:
            return f"the units row gives column '{name}' in {unit}: if it is the time column, pass time_unit {unit} too"
    return None
