"""The checks every record format shares: required and duplicate columns, finiteness, magnitude, uniform
time, the units slip, the optional resampling; ``_build`` makes the Record (nanocal.records)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from nanocal.records.core import (KINDS, MAX_ABS_VALUE, MIN_ROWS, POSITION_LIMIT_M, RESAMPLE_MAX_JITTER, Record,
    TIME_ATOL, TIME_REPRESENTATION_ULPS, TIME_ROUNDING_CAP, TIME_RTOL, VOLTAGE_LIMIT_V, _POSITION_NAME, _fail, _fmt,
    _kind_label, _where, required_columns)

__all__ = []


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
    """Refuse values beyond MAX_ABS_VALUE, also with the `generic` option: a model's numbers go no further,
    and the diagnosis's force terms (cubes, squared in its fits) of larger values overflow double precision."""
    over = np.abs(a) > MAX_ABS_VALUE
    if not over.any():
        return
    i = int(np.argmax(over))
    raise _fail(
        source,
        f"column '{name}' reaches {_fmt(a[i])} at {_where(i, line_offset)}; values beyond ±{MAX_ABS_VALUE:g} are "
        "refused, whatever the units (nanocal computes with magnitudes up to that): rescale the column",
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
                    f"DAC spans -10 V to +10 V (limit {VOLTAGE_LIMIT_V} V): check the column's units "
                    "(a column in millivolts: pass voltage_unit mV), or pass generic for a non-rig record",
                    parameter=("voltage_unit", "generic"),
                )
        elif _POSITION_NAME.match(name):
            over = np.abs(a) > POSITION_LIMIT_M
            if over.any():
                i = int(np.argmax(over))
                raise _fail(
                    source,
                    f"column '{name}' reaches {_fmt(a[i])} at {_where(i, line_offset)} (limit "
                    f"{POSITION_LIMIT_M} m); positions must be in metres; this looks like micrometres "
                    "or millimetres: pass position_unit um (or mm, nm) to convert on reading, or pass generic "
                    "for a non-rig record",
                    parameter=("position_unit", "generic"),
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
