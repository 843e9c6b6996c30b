"""Where the server's state survives a restart: a narrow, swappable store.

:class:`StateStore` is the whole interface, on purpose the shape of a key-value bucket
and an object store (what a message bus such as NATS JetStream offers, so that a cluster
can put the same calls on a bus):

* **records**: small JSON objects by ``(kind, key)``: ``put`` (create or replace),
  ``delete``, ``records(kind)``. A ``put`` or ``delete`` is durable when it returns: the
  service calls it before it acknowledges the change.
* **blobs**: byte strings by name (an engine snapshot, a finished recording's take):
  ``put_blob`` replaces atomically (a reader sees the old one or the new one, never a
  mix), ``get_blob``, ``delete_blob``.

The kinds the service keeps (``service.durable``): ``character`` (id -> spec: profile,
emotion, position, heading, level of detail, seed, name, creation), ``point`` (scene
points), ``vmc`` (VMC targets), ``recording`` (metadata; the take is blob
``recording/<id>``), ``block`` (BML blocks accepted and not yet ended) and ``meta``.

:class:`SqliteStore` keeps records in an SQLite database (WAL journal, synchronous
NORMAL: a committed transaction survives the process being killed, ``kill -9`` or a
crash; after a power loss the last transactions may be lost) and blobs as files written
beside it then renamed into place. :class:`MemoryStore` keeps them in dicts
(``--no-state``: nothing survives the process; also for tests).
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class StateStore(Protocol):
    """Records and blobs that outlive the process (see the module docstring)."""

    #: Whether anything put here survives the process (False: ``--no-state``).
    durable: bool

    def put(self, kind: str, key: str, value: Mapping[str, Any]) -> None:
        """Create or replace record ``(kind, key)``; durable when it returns."""

    def delete(self, kind: str, key: str) -> None:
        """Remove record ``(kind, key)`` (nothing if there is none); durable on return."""

    def records(self, kind: str) -> dict[str, dict[str, Any]]:
        """Every record of ``kind``, by key."""
        ...

    def put_blob(self, name: str, data: bytes) -> None:
        """Create or replace blob ``name`` atomically; durable when it returns."""

    def get_blob(self, name: str) -> bytes | None:
        """Blob ``name``, or None."""
        ...

    def delete_blob(self, name: str) -> None:
        """Remove blob ``name`` (nothing if there is none)."""

    def close(self) -> None:
        """Release the store (later calls are errors)."""


class StoreError(RuntimeError):
    """The store cannot be opened or written (the message says where and why)."""


def default_state_dir() -> Path:
    """``$XDG_DATA_HOME/posecast/state`` (default ``~/.local/share/posecast/state``)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "posecast" / "state"


class MemoryStore:
    """Records and blobs in dicts: nothing survives the process."""

    durable = False

    def __init__(self) -> None:
        self._records: dict[str, dict[str, dict[str, Any]]] = {}
        self._blobs: dict[str, bytes] = {}

    def put(self, kind: str, key: str, value: Mapping[str, Any]) -> None:
        self._records.setdefault(kind, {})[key] = json.loads(_dump(value))

    def delete(self, kind: str, key: str) -> None:
        self._records.get(kind, {}).pop(key, None)

    def records(self, kind: str) -> dict[str, dict[str, Any]]:
        return {k: dict(v) for k, v in self._records.get(kind, {}).items()}

    def put_blob(self, name: str, data: bytes) -> None:
        self._blobs[_check_name(name)] = bytes(data)

    def get_blob(self, name: str) -> bytes | None:
        return self._blobs.get(name)

    def delete_blob(self, name: str) -> None:
        self._blobs.pop(name, None)

    def close(self) -> None:
        pass


def _dump(value: Mapping[str, Any]) -> str:
    return json.dumps(value, allow_nan=False, separators=(",", ":"), sort_keys=True)


def _check_name(name: str) -> str:
    parts = name.split("/")
    if not name or any(p in ("", ".", "..") or not all(c.isalnum() or c in "-_.:" for c in p)
                       for p in parts):  # fmt: skip
        raise ValueError(f"a blob name is /-separated words of letters, digits, -_.: ({name!r})")
    return name


class SqliteStore:
    """Records in ``DIR/state.sqlite3``, blobs as files under ``DIR/blobs/``.

    One process at a time: the directory is locked (``DIR/lock``, ``flock``) while the
    store is open, so two servers never share one state. Safe to call from several
    threads (one connection, serialized by a lock).

    Raises:
        StoreError: the directory cannot be created or locked, or the database opened.
    """

    durable = True

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory).expanduser()
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            (self.dir / "blobs").mkdir(exist_ok=True)
        except OSError as e:
            raise StoreError(f"state directory {self.dir}: {e.strerror or e}") from None
        self._lock_file = self._lock()
        for tmp in (self.dir / "blobs").rglob(".*.tmp"):  # a blob being written at a crash
            tmp.unlink(missing_ok=True)
        self._mutex = threading.Lock()
        try:
            self._db = sqlite3.connect(
                self.dir / "state.sqlite3", check_same_thread=False, isolation_level=None
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS records (kind TEXT NOT NULL, key TEXT NOT NULL, "
                "value TEXT NOT NULL, PRIMARY KEY (kind, key))"
            )
        except sqlite3.Error as e:
            self._lock_file.close()
            raise StoreError(f"state database in {self.dir}: {e}") from None

    def _lock(self) -> Any:
        import fcntl

        f = open(self.dir / "lock", "a+")  # held open (and locked) while the store is
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            raise StoreError(
                f"state directory {self.dir} is in use by another posecast server (give "
                "each server its own --state-dir)"
            ) from None
        return f

    def put(self, kind: str, key: str, value: Mapping[str, Any]) -> None:
        text = _dump(value)
        with self._mutex:
            # an upsert keeps the row (and its rowid: records come back in creation order)
            self._db.execute(
                "INSERT INTO records (kind, key, value) VALUES (?, ?, ?) "
                "ON CONFLICT (kind, key) DO UPDATE SET value = excluded.value",
                (kind, key, text),
            )

    def delete(self, kind: str, key: str) -> None:
        with self._mutex:
            self._db.execute("DELETE FROM records WHERE kind = ? AND key = ?", (kind, key))

    def records(self, kind: str) -> dict[str, dict[str, Any]]:
        with self._mutex:
            rows = self._db.execute(
                "SELECT key, value FROM records WHERE kind = ? ORDER BY rowid", (kind,)
            ).fetchall()
        return {k: json.loads(v) for k, v in rows}

    def _blob_path(self, name: str) -> Path:
        return self.dir / "blobs" / _check_name(name)

    def put_blob(self, name: str, data: bytes) -> None:
        path = self._blob_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def get_blob(self, name: str) -> bytes | None:
        try:
            return self._blob_path(name).read_bytes()
        except FileNotFoundError:
            return None

    def delete_blob(self, name: str) -> None:
        try:
            self._blob_path(name).unlink()
        except FileNotFoundError:
            pass

    def close(self) -> None:
        with self._mutex:
            self._db.close()
        self._lock_file.close()


def open_store(state_dir: str | Path | None, enabled: bool = True) -> StateStore:
    """The store a server uses: SQLite in ``state_dir`` (default
    :func:`default_state_dir`), or a :class:`MemoryStore` when ``enabled`` is False."""
    if not enabled:
        return MemoryStore()
    return SqliteStore(state_dir if state_dir is not None else default_state_dir())
