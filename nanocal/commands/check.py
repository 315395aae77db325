"""`nanocal check`: validate a data record against the file rules and summarise it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nanocal.commands._common import command, lowest_natural_frequency_Hz, model_input, read_records

__all__ = ["run"]


@command()
def run(*, file: Path, kind: str, generic: bool, mat_columns: str | None = None, model_file: Path | None = None,
        reading: dict | None = None, progress=None) -> dict[str, Any]:
    """Read ``file`` with the reading options ``reading`` and summarise it. Unless ``generic``, its
    rate is checked against the lowest natural frequency of the model of ``model_file`` (default:
    the thesis rig; the results say which)."""
    from nanocal.records import RATE_FACTOR

    model, _ = model_input(model_file)
    name = "the default model (the thesis rig)" if model_file is None else f"the model {model_file}"
    (rec,) = read_records([file], kind, generic=generic, mat_columns=mat_columns, reading=reading, model=model,
                          model_name=name)
    cols = {}
    for col in rec.frame.columns:
        v = rec.frame[col].to_numpy()
        cols[col] = {"min": float(v.min()), "max": float(v.max())}
    f0 = lowest_natural_frequency_Hz(model)
    return {
        "file": str(file),
        "kind": rec.kind,
        "generic": generic,
        "n_samples": rec.n_samples,
        "sample_rate_Hz": rec.sample_rate_Hz,
        "duration_s": rec.duration_s,
        "columns": cols,
        "rate_check": None if generic else {
            "model": "default (thesis rig)" if model_file is None else str(model_file),
            "lowest_natural_frequency_Hz": f0, "minimum_rate_Hz": None if f0 is None else RATE_FACTOR * f0,
        },
        "reading": [{"file": rec.source, "processing": list(rec.processing)}],
        "warnings": [f"{rec.source}: {w}" for w in rec.warnings] + _fit_warnings(rec, model, model_file, generic),
    }


def _fit_warnings(rec, model, model_file: Path | None, generic: bool) -> list[str]:
    """What identify and diagnose would refuse the record for: an offset or drift of the position that the
    input does not have, and (with --model) a model that explains far less than nothing of it."""
    from nanocal.analysis.response import offset_drift_hint

    if rec.voltage_V is None or rec.position_m is None:
        return []
    out = []
    hint = offset_drift_hint(rec.voltage_V, rec.position_m)
    if hint:
        out.append(f"{rec.source}: " + hint.replace("use detrend ", "use --detrend "))
    if model_file is not None:
        from nanocal.analysis.diagnose import model_fit_percent
        from nanocal.analysis.diagnose.search import MIN_START_FIT
        from nanocal.errors import NanocalError

        try:
            fit = model_fit_percent(model, [rec])
        except (NanocalError, ValueError) as exc:  # a summary, not a run: say what could not be simulated
            return out + [f"{rec.source}: the model {model_file} could not be simulated on it ({exc})"]
        if fit < MIN_START_FIT:
            out.append(f"{rec.source}: the model {model_file} explains {fit:.4g} % of position_m (below "
                       f"{MIN_START_FIT:g} %): diagnose refuses such a record or model")
    return out
