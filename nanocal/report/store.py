"""The batch store (CONTRACT rev. 4, `nanocal batch`'s store): an SQLite database (stdlib ``sqlite3``) with one
row per finished item, keyed by the item, its inputs' SHA-256, the task's options and nanocal's version, each
row written in a transaction of its own as the item finishes (a crashed run loses only the items in flight).

``BatchStore(path)`` opens (or creates) it; ``get(key)`` returns a stored result or None; ``put(key, result)``
stores one. A file that is not such a database is refused (InputError), never overwritten.
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from nanocal.errors import InputError

__all__ = ["BatchStore", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1
_TABLE = """CREATE TABLE IF NOT EXISTS items (
    item TEXT NOT NULL, sha256 TEXT NOT NULL, options TEXT NOT NULL, version TEXT NOT NULL,
    result TEXT NOT NULL, finished_utc TEXT NOT NULL,
    PRIMARY KEY (item, sha256, options, version))"""


class BatchStore:
    """One batch's store (see the module docstring); a context manager that closes it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_file():
            raise InputError(f"store {self.path}: is not a file", parameter="store")
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, "rb") as fh:
                if fh.read(16) != b"SQLite format 3\x00":
                    raise InputError(f"store {self.path}: exists and is not an SQLite database (nanocal never "
                                     "overwrites a file; give another store)", parameter="store")
        if not self.path.parent.is_dir():
            raise InputError(f"store {self.path}: its folder {self.path.parent} does not exist", parameter="store")
        try:
            self._db = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(_TABLE)
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            got = self._db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            raise InputError(f"store {self.path}: cannot be used as a batch store ({exc})", parameter="store") from None
        if got != str(SCHEMA_VERSION):
            raise InputError(f"store {self.path}: a store of schema {got}, this nanocal writes {SCHEMA_VERSION}",
                             parameter="store")

    def get(self, key: tuple[str, str, str, str]) -> dict | None:
        row = self._db.execute("SELECT result FROM items WHERE item = ? AND sha256 = ? AND options = ? AND version = ?",
                               key).fetchone()
        if row is None:
            return None
        try:
            return json.loads(row[0])
        except ValueError:  # a damaged row is computed again
            return None

    def put(self, key: tuple[str, str, str, str], result: dict) -> None:
        from nanocal.fileio import to_jsonable

        text = json.dumps(to_jsonable(result), allow_nan=False)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        with self._db:  # one transaction per finished item
            self._db.execute("BEGIN")
            self._db.execute("INSERT OR REPLACE INTO items VALUES (?, ?, ?, ?, ?, ?)", (*key, text, stamp))

    def count(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM items").fetchone()[0])

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "BatchStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
