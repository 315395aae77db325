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
import re
import secrets
import sys
from pathlib import Path, PurePath
from typing import Any, Iterable

from nanocal.errors import InputError

__all__ = ["PACKAGES", "owner_tag", "owner_alive", "OWNER_FILE", "remove_stale", "atomic_write_bytes", "displayable",
           "atomic_write_text", "to_jsonable", "sha256_file", "not_a_regular_file", "package_versions"]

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


# ---- who owns a temporary file or a work folder ------------------------------------------------


def _process_start(pid: int) -> int:
    """The start time of process ``pid`` in clock ticks since boot (Linux /proc), 0 where unknown.

    With the pid it names one process: a pid is reused only by a process started later."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
        return int(stat.rsplit(")", 1)[1].split()[19])  # field 22, after the (command name)
    except (OSError, ValueError, IndexError):
        return 0


_OWNER: str | None = None


def owner_tag() -> str:
    """``p<pid>-<start>``: this process, as temporary names and work folders record their owner."""
    global _OWNER
    if _OWNER is None or not _OWNER.startswith(f"p{os.getpid()}-"):  # (a forked child is another owner)
        _OWNER = f"p{os.getpid()}-{_process_start(os.getpid())}"
    return _OWNER


_TAG = re.compile(r"p(\d+)-(\d+)")


def owner_alive(tag: str) -> bool:
    """Whether the process of an owner tag (``owner_tag()``) still runs; True when it cannot be told
    (another user's process, an unreadable tag): only a certainly dead owner's files are removed."""
    m = _TAG.fullmatch(tag.strip())
    if not m:
        return True
    pid, start = int(m.group(1)), int(m.group(2))
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    now = _process_start(pid)
    return not (start and now and now != start)  # the pid was reused by a later process: the owner is gone


_STALE_TMP = re.compile(r"^\..+\.[0-9a-f]+\.(p\d+-\d+)\.tmp$")
#: the file inside a work folder (``.<name>.partial``) that names the run's process
OWNER_FILE = "OWNER"


def remove_stale(folder: str | Path) -> list[str]:
    """Remove, directly in ``folder``, the temporary files (``.<name>.<random>.p<pid>-<start>.tmp``)
    and the unfinished work folders (``.<name>.partial`` with an OWNER file and no run.json) whose
    process is dead: what a killed run (SIGKILL, a power cut) leaves. A live run's files, a work folder
    holding finished results (run.json: its publication was refused) and files of unknown owner stay.
    Returns the names removed."""
    import shutil

    folder = Path(folder)
    removed: list[str] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for e in entries:
        name = e.name
        if not name.startswith("."):
            continue
        try:
            m = _STALE_TMP.match(name)
            if m and e.is_file(follow_symlinks=False) and not owner_alive(m.group(1)):
                os.unlink(e.path)
                removed.append(name)
            elif name.endswith(".partial") and e.is_dir(follow_symlinks=False):
                owner = Path(e.path) / OWNER_FILE
                if (Path(e.path) / "run.json").exists() or not owner.is_file():
                    continue
                if not owner_alive(owner.read_text("ascii", "replace")):
                    shutil.rmtree(e.path)
                    removed.append(name)
        except OSError:  # another run removed it first, or it is not ours to remove
            continue
    return removed


def temp_name(name: str) -> str:
    """A hidden temporary name for a file to be published as ``name``: ``.<name>.<random>.<owner>.tmp``, a long
    ``name`` cut to its first 120 bytes so that the temporary name stays within a file system's 255."""
    raw = os.fsencode(name)
    short = raw[:120].decode("utf-8", "ignore") if len(raw) > 120 else name
    return f".{short}.{secrets.token_hex(4)}.{owner_tag()}.tmp"


def _open_temp(folder: Path, name: str) -> tuple[int, Path]:
    """Create a new, empty temporary file ``.<name>.<random>.<owner>.tmp`` in ``folder`` (owner:
    ``owner_tag()``, so that a later run can tell a dead process's leftover from a live run's file).

    Opened with mode 0o666 so that the published file gets the usual umask permissions.
    """
    for _ in range(100):
        tmp = folder / temp_name(name)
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


def displayable(text: str) -> str:
    """``text`` with the undecodable bytes of file names (lone surrogates from os.fsdecode's
    surrogateescape, e.g. a name with the byte 0xff) shown as U+FFFD, so that it encodes as UTF-8."""
    if not any("\ud800" <= ch <= "\udfff" for ch in text):
        return text
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "replace")
    except UnicodeEncodeError:  # a surrogate that no file name gave: shown as "?"
        return text.encode("utf-8", "replace").decode("utf-8")


def atomic_write_text(path: str | Path, text: str, *, overwrite: bool = False) -> Path:
    """``atomic_write_bytes`` for text, encoded as UTF-8 (newlines are written as given); the bytes
    of a non-UTF-8 file name in the text are written as U+FFFD (see ``displayable``)."""
    return atomic_write_bytes(path, displayable(text).encode("utf-8"), overwrite=overwrite)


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


def not_a_regular_file(path: str | Path) -> str | None:
    """Why ``path`` is not a regular file that can be read to its end (a FIFO would block, /dev/zero never
    ends, a folder is not a file), or None when it is one. Follows symbolic links; a missing path is None
    (the caller's open says so)."""
    import stat

    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISDIR(mode):
        return "is a folder, not a file"
    if stat.S_ISFIFO(mode):
        return "is a named pipe (FIFO), not a regular file: reading it would wait for a writer"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "is a device, not a regular file"
    return "is not a regular file"


def sha256_file(path: str | Path, *, chunk_size: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes as 64 hex digits, read in chunks; a path that is not a regular file (a FIFO,
    a device such as /dev/zero) raises OSError rather than blocking or reading forever."""
    why = not_a_regular_file(path)
    if why is not None:
        raise OSError(errno.EINVAL, why)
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
