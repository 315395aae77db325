"""The public API's reader (``nanocal.read_record``), paths where a record is meant (as_record, as_records)
and the sample-rate plausibility check against a model (nanocal.records)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nanocal.records.core import RATE_FACTOR, Record, TIME_UNITS, _fail
from nanocal.records.options import read_record

__all__ = ["read", "as_record", "as_records", "lowest_natural_frequency_Hz", "check_sample_rate"]


def read(path: str | Path, columns: Mapping[str, str] | None = None, time_unit: str = "s",
         window: tuple[float | None, float | None] | None = None, detrend: str = "none", *, kind: str = "auto",
         generic: bool = False, resample: bool = False, comment: str | None = None, skip_rows: int = 0,
         sep: str = ",", decimal: str = ".", position_unit: str | None = None,
         voltage_unit: str | None = None) -> Record:
    """The public API's reader (``nanocal.read_record``): :func:`read_record` with the contract's
    argument order and ``kind="auto"`` (a ``reference_m`` column makes it a closed-loop record); the CSV
    dialect options and the column units (``position_unit`` "m", "mm", "um", "nm"; ``voltage_unit`` "V", "mV";
    converted to SI on reading) as read_record's."""
    return read_record(path, kind, generic=generic, columns=columns, time_unit=time_unit, window=window,
                       detrend=detrend, resample=resample, comment=comment, skip_rows=skip_rows, sep=sep,
                       decimal=decimal, position_unit=position_unit, voltage_unit=voltage_unit)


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
