"""The readers of each file format: CSV (UTF-8, with its dialect: comment lines, a preamble, a units row,
separator and decimal mark), Parquet and MATLAB .mat (nanocal.records)."""

from __future__ import annotations

import csv
import io
import numbers
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from nanocal.errors import InputError
from nanocal.records.checks import _check_duplicates
from nanocal.records.core import (_MAT_REFUSED_CLASSES, _NAN_TEXT, _POSITION_NAME, _fail, _kind_label, _one_line,
    _where, required_columns)

__all__ = ["MAX_GZIP_TEXT_BYTES", "SEPARATORS", "DECIMALS", "CsvDialect", "SIGNAL_COLUMNS"]


# --------------------------------------------------------------------------------------------
# Readers
# --------------------------------------------------------------------------------------------


def _stat_file(path: Path, source: str) -> None:
    from nanocal.fileio import not_a_regular_file

    why = not_a_regular_file(path)
    if why is not None and not path.is_dir():
        raise _fail(source, f"{why}; a record is a file (.csv, .csv.gz, .parquet or .mat)")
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


#: the most text a CSV (also a gzipped one, unpacked) may hold [bytes]: 5 M samples (nanocal.signals.MAX_SAMPLES)
#: of lines up to 200 characters long
MAX_GZIP_TEXT_BYTES = 1 << 30
#: lines a CSV may hold beyond its samples (a header, a units row, comment lines, a preamble of skip_rows)
EXTRA_LINES = 100_000
_CHUNK_BYTES = 1 << 24


def _max_lines(skip_rows: int = 0) -> int:
    from nanocal.signals import MAX_SAMPLES

    return MAX_SAMPLES + EXTRA_LINES + int(skip_rows)


def _read_bytes(path: Path, source: str, skip_rows: int = 0) -> bytes:
    """The file's bytes (a .gz unpacked), read in pieces and refused as soon as it holds more lines than a
    record of the sample limit can need, or more than MAX_GZIP_TEXT_BYTES: memory stays bounded."""
    import gzip
    import zlib

    from nanocal.signals import MAX_SAMPLES

    cap = _max_lines(skip_rows)
    chunks: list[bytes] = []
    size = lines = 0
    try:
        opener = gzip.open if path.name.lower().endswith(".gz") else open
        with opener(path, "rb") as f:
            while True:
                block = f.read(_CHUNK_BYTES)
                if not block:
                    break
                size += len(block)
                lines += block.count(b"\n")
                if lines > cap:
                    raise _fail(source, f"holds more than {cap} lines: a record may have at most {MAX_SAMPLES} "
                                        "samples (one a line); cut the file into shorter records")
                if size > MAX_GZIP_TEXT_BYTES:
                    what = "unpacks to" if opener is not open else "holds"
                    raise _fail(source, f"{what} more than {MAX_GZIP_TEXT_BYTES >> 20} MiB of text, more than a "
                                        f"record of at most {MAX_SAMPLES} samples needs; cut it into shorter records")
                chunks.append(block)
    except (gzip.BadGzipFile, EOFError, zlib.error) as exc:
        raise _fail(source, f"is not a readable gzip file ({exc})") from None
    except OSError as exc:
        raise _fail(source, f"cannot read the file ({exc.strerror or exc})") from None
    return b"".join(chunks)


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


def _csv_text(path: Path, source: str, skip_rows: int = 0) -> str:
    """The file as text: UTF-8 (a BOM is dropped), LF or CRLF line endings; else refused."""
    data = _read_bytes(path, source, skip_rows)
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
    if not dialect.skip_rows and dialect.comment is None:  # nothing left out: no copy of the text
        return text, np.arange(1, text.count("\n") + 2), []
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
                            f"(to leave out comment lines, pass comment {c!r}; for a preamble of N lines, pass "
                            "skip_rows N)", parameter=("comment", "skip_rows"), fix={"comment": c})
    try:
        names = [n.strip() for n in next(csv.reader([header], delimiter=dialect.sep))]
    except (csv.Error, StopIteration) as exc:
        raise _fail(source, f"cannot read the header row ({exc})") from None
    if len(names) == 1:
        for sep in (";", "\t", "|", ","):
            if sep != dialect.sep and sep in header:
                raise _fail(source, f"columns must be separated by {_SEP_LABEL[dialect.sep]}; this file uses "
                                    f"{_SEP_LABEL[sep]} (pass sep {_SEP_HINT[sep]})", parameter="sep",
                            fix={"sep": "tab" if sep == "\t" else sep})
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
    # the next line numeric in this decimal mark or the other (a wrong decimal mark is said by the parse)
    if not second or not all(_is_number(c.strip().replace(dialect.decimal, ".").replace(",", "."))
                             for c in second if c.strip()):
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
        hint, param, fix = _sep_hint(first, dialect, len(names))
        raise _fail(source, f"line {line} has {len(first_fields)} fields but the header has {_columns(len(names))}{hint}",
                    parameter=param, fix=fix)


def _sep_hint(line: str, dialect: CsvDialect, n_names: int = 0) -> tuple[str, Any, dict | None]:
    """(the hint for a row with more fields than the header, the parameters it names, their values when certain)."""
    if dialect.sep == "," and ";" in line:
        return ("; with ';' between columns and ',' as the decimal mark, pass sep ';' and decimal ','", ("sep", "decimal"),
                {"sep": ";", "decimal": ","})
    if n_names == 1:
        return ("; is the header a logger's preamble line? pass skip_rows N to skip N lines before the header",
                "skip_rows", None)
    return "", None, None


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
            hint, param, fix = _sep_hint(text_line, dialect, len(names))
            shown = int(lines[line - 1]) if lines is not None and 0 < line <= lines.size else line
            raise _fail(
                source,
                f"line {shown} has {m.group(3)} fields but the header has {_columns(len(names))}{hint}",
                parameter=param, fix=fix,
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
    text = _csv_text(path, source, dialect.skip_rows)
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
        hint, param, fix = "", None, None
        if dialect.sep == "," and ";" in cell:
            hint, param, fix = "; columns must be separated by commas; this line uses ';' (pass sep ';')", "sep", {"sep": ";"}
        elif dialect.decimal == "." and re.fullmatch(r"[+-]?\d+,\d+([eE][+-]?\d+)?", cell.strip()):
            hint, param = "; a decimal comma? pass decimal ','", "decimal"
            fix = {"decimal": ","} if dialect.sep != "," else None
        raise _fail(source, f"column '{name}' has text {shown!r} at {where}, not a number{hint}", parameter=param,
                    fix=fix)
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
