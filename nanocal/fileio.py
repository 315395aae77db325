"""Safe file writing, hashing and JSON conversion (no nanocal imports).

``atomic_write_bytes`` / ``atomic_write_text`` never leave a half-written file and, unless
asked, never replace an existing one (the check and the publication are one atomic step).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import errno
import hashlib
import json
import math
import os
import secrets
import sys
from pathlib import Path, PurePath
from typing import Any, Iterable

from nanocal.errors import InputError

# Packages whose versions every run.json records.
PACKAGES = ("numpy", "scipy", "control", "numba", "pandas", "matplotlib", "typer")


# ---- atomic file writing ---------------------------------------------------------------------


def _exists_message(path: Path) -> str:
    return f"{path}: already exists; nanocal never overwrites files — choose another name or remove it"


def _fsync_dir(folder: Path) -> None:
    """Make a rename/link in ``folder`` durable (best effort; not possible on Windows)."""
    if not hasattr(os, "O_DIRECTORY"):
        return
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _open_temp(folder: Path, name: str) -> tuple[int, Path]:
    """Create a new, empty temporary file ``.<name>.<random>.tmp`` in ``folder``.

    Opened with mode 0o666 so that the published file gets the usual umask permissions.
    """
    for _ in range(100):
        tmp = folder / f".{name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        return fd, tmp
    raise FileExistsError(errno.EEXIST, "could not find a free temporary file name", str(folder))


def _publish_no_replace(tmp: Path, path: Path) -> None:
    """Give ``tmp`` the name ``path`` without ever replacing an existing ``path``."""
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise InputError(_exists_message(path)) from None
    except (OSError, NotImplementedError, AttributeError):
        # Hard links unsupported here (FAT, some network file systems, ...): check, then move.
        # Not race-free, but the best the file system allows.
        if os.path.lexists(path):
            raise InputError(_exists_message(path)) from None
        os.replace(tmp, path)
        return
    # Linked: the file now has both names; drop the temporary one.
    try:
        os.unlink(tmp)
    except OSError:
        pass


def atomic_write_bytes(path: str | Path, data: bytes, *, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically and return ``path``.

    The bytes go to a temporary file in the same folder (flushed and fsynced) that is then
    published under its final name. With ``overwrite=False`` (the default) an existing ``path``
    is never touched and InputError is raised; with ``overwrite=True`` it is replaced atomically.
    Parent folders are created. On any failure the temporary file is removed.
    """
    path = Path(path)
    if not overwrite and os.path.lexists(path):  # early, friendly refusal; the publish re-checks
        raise InputError(_exists_message(path))
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot create the folder {folder} ({exc.strerror or exc})") from None
    try:
        fd, tmp = _open_temp(folder, path.name)
    except OSError as exc:
        raise InputError(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            _publish_no_replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(folder)
    return path


def atomic_write_text(path: str | Path, text: str, *, overwrite: bool = False) -> Path:
    """``atomic_write_bytes`` for text, encoded as UTF-8 (newlines are written as given)."""
    return atomic_write_bytes(path, text.encode("utf-8"), overwrite=overwrite)


# ---- JSON and hashing ------------------------------------------------------------------------


def _float(value: float) -> float | None:
    return value if math.isfinite(value) else None


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` recursively into plain JSON types (dict, list, str, int, float, bool, None).

    numpy scalars and arrays, pandas Series, Paths, dataclasses (objects with ``to_dict()`` use
    it), tuples and sets, enums, dates and complex numbers are converted; NaN and +-inf become
    None so that the result passes ``json.dumps(..., allow_nan=False)``. Anything else raises
    TypeError naming the type.
    """
    if obj is None or isinstance(obj, bool):
        return obj
    if isinstance(obj, str):
        return str(obj)  # plain str, also for str-based enums
    if isinstance(obj, int):
        return int(obj)  # also turns IntEnum/bool-like subclasses into plain int
    if isinstance(obj, float):
        return _float(float(obj))
    if isinstance(obj, complex):
        return {"real": _float(obj.real), "imag": _float(obj.imag)}
    if isinstance(obj, dict):
        return {_json_key(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        items = [to_jsonable(v) for v in obj]
        try:
            return sorted(items)
        except TypeError:
            return items
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
        return obj.isoformat()
    if isinstance(obj, (bytes, bytearray)):
        return obj.hex()

    np = sys.modules.get("numpy")  # if numpy was never imported, obj cannot be a numpy object
    if np is not None:
        if isinstance(obj, np.ndarray):
            return [to_jsonable(v) for v in obj.tolist()] if obj.ndim else to_jsonable(obj.item())
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            return _float(float(obj))
        if isinstance(obj, np.complexfloating):
            return to_jsonable(complex(obj))
        if isinstance(obj, (np.datetime64, np.timedelta64)):
            return str(obj)
        if isinstance(obj, np.generic):
            return to_jsonable(obj.item())

    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict) and not isinstance(obj, type):
        if type(obj).__module__.startswith("pandas"):
            if hasattr(obj, "columns"):  # DataFrame: a list of row records
                return to_jsonable(obj.to_dict(orient="records"))
            return to_jsonable(obj.tolist())  # Series, Index
        return to_jsonable(to_dict())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return to_jsonable(tolist())
    raise TypeError(f"to_jsonable: cannot convert an object of type {type(obj).__qualname__} to JSON")


def _json_key(key: Any) -> str:
    if isinstance(key, str):
        return key
    value = to_jsonable(key)
    return value if isinstance(value, str) else json.dumps(value)


def sha256_file(path: str | Path, *, chunk_size: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes as 64 hex digits, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk_size)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def package_versions(names: Iterable[str] = PACKAGES) -> dict[str, str | None]:
    """Installed versions of ``names`` (None for a package that is not installed)."""
    from importlib import metadata

    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out
