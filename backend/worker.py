"""The session host: one process per session, owning its :class:`Session` and :class:`FactorLog`.

GTSAM's Python bindings hold the GIL for the whole of every call (measured: a second thread advanced twice
during a 0.28 s solve), so threads cannot keep readers or other sessions moving while a session optimises.
Each session therefore lives in a process of its own; the service talks to it over a pipe. Requests are
served one at a time, in order; when no request has arrived for ``idle_refine_s`` the host refines the map
(Levenberg-Marquardt, abandoned between iterations as soon as a request arrives) and checkpoints the result.
"""

from __future__ import annotations

import logging
import multiprocessing.connection
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from backend.conventions import PoseKey, pose_to_t_q
from backend.errors import InputError, PosegraphError, StorageError
from backend.session import BatchResult, Session, SessionConfig
from backend.storage import FactorLog, session_log_path
from backend.validation import as_posegraph_error, batch_from_json, parse_factors

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HostConfig:
    """How a session host behaves between requests."""

    idle_refine_s: float = 0.5  # refine once no request arrived for this long (0 disables)
    checkpoint_every: int = 2000  # re-seed and checkpoint after this many logged batches without one
    durable: bool = True


def error_payload(exc: BaseException) -> dict:
    if isinstance(exc, PosegraphError):
        return {"type": type(exc).__name__, "code": exc.code, "message": exc.message, "field": exc.field}
    if isinstance(exc, ValidationError):
        return error_payload(as_posegraph_error(exc.errors()))
    return {"type": "InternalError", "code": "internal_error", "message": f"{type(exc).__name__}: {exc}",
            "field": None, "traceback": traceback.format_exc()}


def pose_payload(key: PoseKey, pose, stamp: float | None) -> dict:
    t, q = pose_to_t_q(pose)
    return {"key": str(key), "t": t, "q_wxyz": q, "stamp": stamp}


class SessionHost:
    """The request handlers of one session; :func:`host_main` runs them in a loop."""

    def __init__(self, name: str, data_dir: Path | None, config: SessionConfig | None, host: HostConfig) -> None:
        self.name = name
        self.host = host
        self.log: FactorLog | None = None
        self._applying = False  # inside Session.apply, whose batch entry is being committed
        self._flushed_in_batch = False
        self.batches_since_checkpoint = 0
        self.refined_version = -1
        self.restore_s = 0.0
        start = time.perf_counter()
        if data_dir is not None and host.durable:
            path = session_log_path(data_dir, name)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.log = FactorLog(path)
            meta = self.log.meta()
            if "config" in meta:
                config = SessionConfig(**meta["config"])
            else:
                config = config or SessionConfig()
                self.log.set_meta(name=name, config=config.model_dump(), created=time.time(), format=1)
        self.session = self._restore(config or SessionConfig())
        if self.log is not None and self.batches_since_checkpoint >= host.checkpoint_every:
            # The last run stopped between a batch and the checkpoint it made due: take it now, at the same
            # place in the history, so the restored smoother matches an uninterrupted one.
            self._checkpoint()
        self.restore_s = time.perf_counter() - start

    def _restore(self, config: SessionConfig) -> Session:
        if self.log is None:
            return Session(self.name, config)
        checkpoint, entries = self.log.replay_plan()
        session = Session.from_state(checkpoint.payload) if checkpoint else Session(self.name, config)
        replayed = 0
        for entry in entries:
            try:
                if entry.kind == "review":
                    session.flush_review()
                    continue
                if entry.kind == "batch":
                    session.apply(parse_factors(entry.payload))
                else:
                    session.retract(entry.payload)
                replayed += 1
            except PosegraphError as exc:  # only acknowledged (hence valid) entries are logged
                log.error("session %s: log entry %d no longer applies (%s); skipped", self.name, entry.seq, exc)
        self.batches_since_checkpoint = replayed
        self.refined_version = session.version if checkpoint and not replayed else -1
        session.on_flush = self._flushed
        return session

    def _flushed(self) -> None:
        """The session ran a review's changes before a batch could take them: log where, unless a logged batch
        reproduces it (one that is being applied; a batch the log drops again logs it after, see :meth:`apply`)."""
        if self._applying:
            self._flushed_in_batch = True
        else:
            self._durably(self.log.append_review)

    # ------------------------------------------------------------------------------------- handlers
    def apply(self, factors: list[dict]) -> dict:
        specs = parse_factors(factors)
        if self.log is None:
            return self._batch_payload(self.session.apply(specs))
        pending = self.log.begin_batch(factors)  # the commit overlaps the update (see backend.storage)
        self._applying, self._flushed_in_batch = True, False
        try:
            result = self.session.apply(specs)
        except BaseException:
            self._drop(pending, flushed=self._flushed_in_batch)
            raise
        finally:
            self._applying = False
        self._durably(pending.wait)
        if all(f.duplicate for f in result.factors):
            self._drop(pending, flushed=self._flushed_in_batch)  # a retry of logged factors: the log has them
        else:
            self.batches_since_checkpoint += 1
            if self.batches_since_checkpoint >= self.host.checkpoint_every:
                self._checkpoint()
        return self._batch_payload(result)

    def apply_json(self, body: bytes, max_factors: int) -> dict:
        """:meth:`apply` to a POST body as it came (the service does not parse it: one JSON parse in all, and
        bytes cross the pipe instead of a pickled tree of Python objects)."""
        return self.apply(batch_from_json(body, max_factors))

    def _drop(self, pending, flushed: bool) -> None:
        """Take back a committed batch the session refused (or that only repeated logged factors); if the session
        ran a waiting review's changes meanwhile (``flushed``), log that in its place."""
        try:
            self.log.delete(pending.wait())
        except StorageError as exc:  # replay refuses it again, so a leftover entry is harmless
            log.warning("session %s: %s", self.name, exc)
        if flushed:
            self._durably(self.log.append_review)

    def retract(self, factor_id: str) -> dict:
        result = self.session.retract(factor_id)
        if self.log is not None and not result.duplicate:
            self._durably(lambda: self.log.append_retract(factor_id))
            self.batches_since_checkpoint += 1
        return {"factor": asdict(result), "version": self.session.version}

    def _durably(self, append) -> None:
        """Commit to the log; if that fails, the session goes back to what the log says (nothing unacked)."""
        try:
            append()
        except StorageError:
            self.session = self._restore(self.session.config)
            raise

    def _checkpoint(self) -> None:
        self.session.checkpoint(on_installed=self._write_checkpoint)

    def _write_checkpoint(self) -> None:
        if self.log is not None:
            self._durably(lambda: self.log.append_checkpoint(self.session.export_state()))
        self.batches_since_checkpoint = 0

    def _batch_payload(self, result: BatchResult) -> dict:
        return {
            "batch": result.batch,
            "version": self.session.version,
            "factors": [f.as_dict() for f in result.factors],
            "latest": {robot: pose_payload(key, pose, self.session.stamp(key))
                       for robot, (key, pose) in result.latest.items()},
            "created": [str(k) for k in result.created],
            "update_ms": result.update_s * 1e3,
        }

    def trajectory(self, robot: str | None = None, known_version: int | None = None) -> dict:
        """Per-robot arrays of the estimate; just ``{"version", "unchanged": True}`` if the caller already holds
        ``known_version``."""
        if known_version is not None and known_version == self.session.version:
            return {"version": known_version, "unchanged": True}
        arrays = self.session.trajectory_arrays()
        imu_arrays = self.session.imu_arrays()
        if robot is not None:
            if robot not in arrays:
                self.session.latest_pose(robot)  # raises NotFoundError naming the robot
            arrays = {robot: arrays[robot]}
            imu_arrays = {robot: imu_arrays[robot]} if robot in imu_arrays else {}
        payload = {"version": self.session.version, "robots": arrays}
        if imu_arrays:  # per robot with IMU states: (velocities (N,3), biases (N,6)), NaN where absent
            payload["imu"] = imu_arrays
        return payload

    def pose(self, key: str) -> dict:
        pose_key = PoseKey.parse(key, "key")
        pose = self.session.pose(pose_key)
        payload = pose_payload(pose_key, pose, self.session.stamp(pose_key))
        payload["covariance"] = np.asarray(self.session.marginal_covariance(pose_key)).tolist()
        payload["version"] = self.session.version
        return payload

    def decisions(self, since: int = 0) -> dict:
        events = self.session.decisions[since:]
        return {"next": since + len(events), "decisions": [asdict(e) for e in events]}

    def info(self) -> dict:
        s = self.session
        return {
            "name": s.name, "robots": s.robots, "poses": s.num_poses, "factors": s.num_factors,
            "batches": s._batches, "version": s.version, "factorization": s.factorization,
            "verifier": s.verifier.name, "restore_s": self.restore_s, "durable": self.log is not None,
            "log_entries": self.log.count() if self.log is not None else 0, "config": s.config.model_dump(),
            "error": s.error() if s.num_poses else 0.0,
        }

    def refine(self, should_stop=None) -> dict:
        job = self.session.begin_refine()
        job.run(should_stop)
        if job.result is None:
            return {"installed": False, "reason": "interrupted by a write"}
        result = self.session.finish_refine(job, on_installed=self._write_checkpoint)
        self.refined_version = self.session.version
        return asdict(result)

    def export_graph(self) -> dict:
        """The active factors as specs, for ``posegraphd export --format g2o``."""
        return {"factors": [r.spec.model_dump(mode="json", by_alias=True, exclude_none=True)
                            for r in self.session.records if r.active]}

    def wants_refine(self) -> bool:
        return self.host.idle_refine_s > 0 and self.refined_version != self.session.version

    def idle(self, should_stop) -> None:
        """Refine now; ``should_stop`` (polled between iterations) abandons the solve for a waiting write."""
        if not self.wants_refine():
            return
        if self.session.num_poses < 2:
            self.refined_version = self.session.version
            return
        outcome = self.refine(should_stop=should_stop)
        if outcome.get("installed") is False and outcome.get("reason") != "interrupted by a write":
            self.refined_version = self.session.version  # nothing to gain until the graph changes

    def close(self) -> None:
        if self.log is not None:
            self.log.close()


HANDLERS = ("apply", "apply_json", "retract", "trajectory", "pose", "decisions", "info", "refine", "export_graph")
#: Seconds without a request after which the host prepares the trajectory arrays (10k poses: ~60 ms of work that
#: a write arriving meanwhile would wait behind): longer than the gap between posts of a robot streaming at 10 Hz.
PREPARE_AFTER_S = 0.15
#: Requests that leave the session as it is: served even in the middle of a refinement.
READS = frozenset({"trajectory", "pose", "decisions", "info", "export_graph"})


def host_main(name: str, data_dir: str | None, config: dict | None, host: dict,
              conn: multiprocessing.connection.Connection, status=None) -> None:
    """Process entry point: restore the session, report readiness, then serve requests until ``stop``.

    ``status`` is a shared ``[version, busy]`` array the service reads without a round trip: the estimate's
    version after every change (idle refinements included) and whether the host is refining right now."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        session_host = SessionHost(name, Path(data_dir) if data_dir else None,
                                   SessionConfig(**config) if config else None, HostConfig(**host))
    except BaseException as exc:  # noqa: BLE001 - report any start-up failure to the parent
        conn.send({"ok": False, "error": error_payload(exc)})
        return
    _HostLoop(session_host, conn, status).run()
    session_host.close()


class _HostLoop:
    """Serves requests in order; refines once no write has come for ``idle_refine_s``. During a refinement,
    reads are answered between iterations (the session is untouched until the solve is installed) and a
    write abandons the solve."""

    def __init__(self, session_host: SessionHost, conn: multiprocessing.connection.Connection, status) -> None:
        self.host = session_host
        self.conn = conn
        self.status = status
        self.pending: dict | None = None
        self.last_write = time.monotonic()

    def publish(self, busy: int) -> None:
        if self.status is not None:
            self.status[0], self.status[1] = self.host.session.version, busy

    def run(self) -> None:
        self.publish(0)
        self.conn.send({"ok": True, "value": self.host.info()})
        while True:
            # Taken before idle work runs: a write that interrupts a refinement is parked in ``pending`` by
            # _interrupted and must survive until the next turn (clearing it after _next_request lost it).
            request, self.pending = self.pending, None
            if request is None:
                request = self._next_request()
            if request is None:
                continue
            if request.get("op") == "stop":
                self.conn.send({"ok": True, "value": None})
                return
            if request.get("op") not in READS:
                self.last_write = time.monotonic()
            self.conn.send(self.serve(request))

    def _next_request(self) -> dict | None:
        """The next request, or None after idle work ran instead. Both kinds of idle work count time since the
        last *write* (reads change nothing), so a reader polling often never starves them: after
        ``PREPARE_AFTER_S`` the trajectory the next reader will want is built, after ``idle_refine_s`` the map
        is refined."""
        session = self.host.session
        since_write = time.monotonic() - self.last_write
        if session.arrays_stale() and since_write >= PREPARE_AFTER_S and not self.conn.poll(0):
            session.trajectory_arrays()
        waits = []
        if session.arrays_stale():
            waits.append(PREPARE_AFTER_S - since_write)
        if self.host.wants_refine():
            waits.append(self.host.host.idle_refine_s - since_write)
        timeout = max(0.0, min(waits)) if waits else None
        try:
            if self.conn.poll(timeout):
                return self.conn.recv()
        except EOFError:
            return {"op": "stop"}
        if self.host.wants_refine() and time.monotonic() - self.last_write >= self.host.host.idle_refine_s:
            self.publish(1)
            self.host.idle(self._interrupted)
            self.publish(0)
        return None

    def _interrupted(self) -> bool:
        """Polled between refinement iterations: answer reads, stop for a write."""
        while self.conn.poll():
            request = self.conn.recv()
            if request.get("op") in READS:
                self.conn.send(self.serve(request))
            else:
                self.pending = request
                return True
        return False

    def serve(self, request: dict) -> dict:
        op = request.get("op")
        try:
            if op not in HANDLERS:
                raise InputError(f"unknown operation {op!r}")
            value = getattr(self.host, op)(**request.get("args", {}))
            reply = {"ok": True, "value": value}
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the caller, the host lives on
            reply = {"ok": False, "error": error_payload(exc)}
        self.publish(0)
        return reply
