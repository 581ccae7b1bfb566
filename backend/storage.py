"""The durable factor log: one SQLite file per session, WAL mode, ``synchronous=FULL``.

The log is the session's history, replayable verbatim: ``batch`` entries (the factors as the client sent
them), ``retract`` entries (a factor id), ``review`` entries (a read ran a verifier review's changes before the
next batch could take them, see :meth:`backend.session.Session.flush_review`) and ``checkpoint`` entries (the
session's state right after re-seeding iSAM2, see :meth:`backend.session.Session.export_state`). Replaying the
entries after the last checkpoint onto that checkpoint yields a bit-identical session, so a restart reaches the
same estimate, and restart time is bounded by the distance to the last checkpoint, not by the map's age.

A batch's commit (the fsync that makes it durable, 0.4-2.5 ms here) runs on the log's committer thread while
the session applies the batch: sqlite releases the GIL for the whole commit, so the two overlap even though
GTSAM holds the GIL. The batch is acknowledged only after both finished; a batch the session then refuses is
deleted again (and if the process dies before that, replay refuses it the same way and skips it).
"""

from __future__ import annotations

import json
import pickle
import queue
import re
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import orjson

from backend.errors import InputError, StorageError

SESSION_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
SUFFIX = ".sqlite3"
FORMAT_VERSION = 1


def check_session_name(name: str) -> str:
    if not isinstance(name, str) or not SESSION_NAME.match(name):
        raise InputError(
            "session names match [A-Za-z0-9_][A-Za-z0-9_.-]{0,63} (letters, digits, _ . -, not starting with . "
            f"or -), got {name!r}", field="name")
    return name


@dataclass(frozen=True)
class LogEntry:
    seq: int
    kind: str  # batch | retract | review | checkpoint
    payload: object


class FactorLog:
    """Append-only log of one session. Every append is committed (fsync'd) before it returns."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS log (seq INTEGER PRIMARY KEY AUTOINCREMENT, kind TEXT NOT NULL, "
                "payload BLOB NOT NULL, wall_time REAL NOT NULL)")
        except sqlite3.Error as exc:
            raise StorageError(f"cannot open the factor log {path}: {exc}") from exc
        self._commit_thread: _Committer | None = None

    # ------------------------------------------------------------------------------------------ meta
    def set_meta(self, **items: object) -> None:
        with self._transaction():
            for key, value in items.items():
                self._db.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, json.dumps(value)))

    def meta(self) -> dict:
        return {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM meta")}

    # --------------------------------------------------------------------------------------- appends
    def begin_batch(self, factors: list[dict]) -> PendingCommit:
        """Insert a batch and start committing it in the background; :meth:`PendingCommit.wait` returns its
        sequence number once it is durable. Nothing else may touch the log until then. (orjson: ~10x faster
        than json on IMU sample arrays.)"""
        try:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                seq = self._insert("batch", orjson.dumps(factors))
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        except sqlite3.Error as exc:
            raise StorageError(f"could not write to the factor log {self.path}: {exc}") from exc
        return self._committer().commit(seq)

    def delete(self, seq: int) -> None:
        """Remove an entry the session refused after it was committed."""
        try:
            with self._transaction():
                self._db.execute("DELETE FROM log WHERE seq = ?", (seq,))
        except sqlite3.Error as exc:
            raise StorageError(f"could not delete entry {seq} from the factor log {self.path}: {exc}") from exc

    def _committer(self) -> _Committer:
        if self._commit_thread is None:
            self._commit_thread = _Committer(self)
        return self._commit_thread

    def append_retract(self, factor_id: str) -> int:
        return self._append("retract", factor_id.encode())

    def append_review(self) -> int:
        return self._append("review", b"")

    def append_checkpoint(self, state: dict) -> int:
        seq = self._append("checkpoint", pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
        # Older checkpoints are dead weight once a newer one is durable.
        with self._transaction():
            self._db.execute("UPDATE log SET payload = X'' WHERE kind = 'checkpoint' AND seq < ?", (seq,))
        return seq

    def _append(self, kind: str, payload: bytes) -> int:
        try:
            with self._transaction():
                return self._insert(kind, payload)
        except sqlite3.Error as exc:
            raise StorageError(f"could not commit to the factor log {self.path}: {exc}") from exc

    def _insert(self, kind: str, payload: bytes) -> int:
        """One log row, inside the caller's transaction; its sequence number."""
        return int(self._db.execute("INSERT INTO log (kind, payload, wall_time) VALUES (?, ?, ?)",
                                    (kind, payload, time.time())).lastrowid)

    def _transaction(self):
        return _Transaction(self._db)

    # ----------------------------------------------------------------------------------------- reads
    def replay_plan(self) -> tuple[LogEntry | None, Iterator[LogEntry]]:
        """The last checkpoint (or None) and the entries after it, oldest first."""
        row = self._db.execute(
            "SELECT seq, payload FROM log WHERE kind = 'checkpoint' ORDER BY seq DESC LIMIT 1").fetchone()
        checkpoint = None
        after = 0
        if row is not None:
            checkpoint = LogEntry(row[0], "checkpoint", pickle.loads(row[1]))
            after = row[0]
        return checkpoint, self._entries_after(after)

    def _entries_after(self, seq: int) -> Iterator[LogEntry]:
        cursor = self._db.execute(
            "SELECT seq, kind, payload FROM log WHERE seq > ? AND kind != 'checkpoint' ORDER BY seq", (seq,))
        for seq_, kind, payload in cursor:
            if kind == "batch":
                yield LogEntry(seq_, kind, orjson.loads(payload))
            else:
                yield LogEntry(seq_, kind, payload.decode())

    def count(self, kind: str | None = None) -> int:
        if kind is None:
            return int(self._db.execute("SELECT COUNT(*) FROM log").fetchone()[0])
        return int(self._db.execute("SELECT COUNT(*) FROM log WHERE kind = ?", (kind,)).fetchone()[0])

    def close(self) -> None:
        if self._commit_thread is not None:
            self._commit_thread.stop()
        self._db.close()


class PendingCommit:
    """A batch whose commit is under way on the committer thread."""

    def __init__(self, log: FactorLog, seq: int) -> None:
        self.log = log
        self.seq = seq
        self.started = threading.Event()
        self.done = threading.Event()
        self.error: sqlite3.Error | None = None

    def wait(self) -> int:
        """The entry's sequence number once it is durable; :class:`StorageError` if the commit failed."""
        self.done.wait()
        if self.error is not None:
            raise StorageError(f"could not commit to the factor log {self.log.path}: {self.error}")
        return self.seq


class _Committer:
    """One daemon thread per log that runs COMMIT on request."""

    def __init__(self, log: FactorLog) -> None:
        self.log = log
        self._jobs: queue.SimpleQueue[PendingCommit | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"commit-{log.path.name}", daemon=True)
        self._thread.start()

    def commit(self, seq: int) -> PendingCommit:
        job = PendingCommit(self.log, seq)
        self._jobs.put(job)
        # Waiting until the thread is inside sqlite (GIL released) is what makes the overlap real: once the
        # caller enters a GTSAM call, a thread that has not started yet could not start until it returned.
        job.started.wait()
        return job

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            job.started.set()
            try:
                self.log._db.execute("COMMIT")
            except sqlite3.Error as exc:
                job.error = exc
                try:
                    self.log._db.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
            job.done.set()

    def stop(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=10)


class _Transaction:
    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> None:
        self.db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb) -> None:
        self.db.execute("ROLLBACK" if exc_type else "COMMIT")


def session_log_path(data_dir: Path, name: str) -> Path:
    return data_dir / "sessions" / f"{check_session_name(name)}{SUFFIX}"


def stored_sessions(data_dir: Path) -> list[str]:
    folder = data_dir / "sessions"
    if not folder.is_dir():
        return []
    names = (p.name[: -len(SUFFIX)] for p in folder.glob(f"*{SUFFIX}"))
    return sorted(n for n in names if SESSION_NAME.match(n))
