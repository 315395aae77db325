"""`nanocal check`: validate a data record against the file rules and summarise it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nanocal.commands._common import command, read_records


@command()
def run(*, file: Path, kind: str, generic: bool, mat_columns: str | None = None, progress=None) -> dict[str, Any]:
    (rec,) = read_records([file], kind, generic=generic, mat_columns=mat_columns)
    cols = {}
    for name in rec.frame.columns:
        v = rec.frame[name].to_numpy()
        cols[name] = {"min": float(v.min()), "max": float(v.max())}
    return {
        "file": str(file),
        "kind": rec.kind,
        "generic": generic,
        "n_samples": rec.n_samples,
        "sample_rate_Hz": rec.sample_rate_Hz,
        "duration_s": rec.duration_s,
        "columns": cols,
    }
