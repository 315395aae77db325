"""Records from arrays or frames, and writing them: deterministic CSV or Parquet bytes, an atomic write that
never overwrites, a file's SHA-256 (nanocal.records)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from nanocal.errors import InputError
from nanocal.records.checks import _build, _check_duplicates
from nanocal.records.core import KINDS, Record, WRITE_EXTENSIONS, _fail

__all__ = ["record_from_arrays", "record_bytes", "write_record", "sha256_file"]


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
