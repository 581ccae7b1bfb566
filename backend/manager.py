"""The service's sessions: one host process each (see :mod:`backend.worker`), driven from asyncio.

Writes to one session are serialised by that session's lock; different sessions run in different processes,
so they proceed in parallel. Readers never wait behind a write or an optimisation: while a session's host is
busy they get the last published trajectory (its ``version`` says how fresh it is).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import time
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass, field
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

from backend import errors
from backend.session import SessionConfig
from backend.storage import check_session_name, session_log_path, stored_sessions
from backend.worker import HostConfig, host_main

log = logging.getLogger(__name__)

DEFAULT_SESSION = "default"
#: Operations whose replies are a few kB at most (a batch's results, one pose, counts), and the largest
#: request sent without a thread: well under Linux's 64 KiB pipe buffer, so writing it never blocks the loop.
_SMALL_REPLIES = frozenset({"apply_json", "retract", "pose", "info"})
_INLINE_BYTES = 32 * 1024
_CONTEXT = None


def _context() -> multiprocessing.context.BaseContext:
    """A forkserver with the backend preloaded: hosts start in milliseconds and inherit no server threads."""
    global _CONTEXT
    if _CONTEXT is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["backend.worker"])
        _CONTEXT = ctx
    return _CONTEXT


class HostUnavailableError(errors.PosegraphError):
    """A session host died; it is being restarted from its log."""

    code = "session_unavailable"


@dataclass
class _Published:
    version: int = -1
    trajectory: dict | None = None
    trajectory_version: int = -1


@dataclass
class SessionHandle:
    name: str
    process: multiprocessing.process.BaseProcess
    conn: multiprocessing.connection.Connection
    info: dict
    status: object  # shared [version, busy], written by the host
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    published: _Published = field(default_factory=_Published)
    subscribers: set[asyncio.Queue] = field(default_factory=set)
    watcher: asyncio.Task | None = None

    @property
    def host_version(self) -> int:
        return int(self.status[0])

    @property
    def busy(self) -> bool:
        """A write in flight or the host refining: a round trip would wait."""
        return self.lock.locked() or bool(self.status[1])

    async def roundtrip_inline(self, message: bytes) -> dict:
        """Send a pickled request and await the reply on the event loop itself: the pipe's readability wakes
        the loop directly, a thread hop less per write than :meth:`roundtrip` in an executor. For requests
        that fit the pipe's buffer (so the send cannot block the loop) and whose replies are small."""
        loop = asyncio.get_running_loop()
        reply: asyncio.Future = loop.create_future()
        fd = self.conn.fileno()

        def readable() -> None:
            loop.remove_reader(fd)
            os.set_blocking(fd, True)  # uvloop made it non-blocking; recv must wait for the whole message
            try:
                reply.set_result(self.conn.recv())
            except (EOFError, OSError) as exc:
                reply.set_exception(self._unavailable(exc))

        try:
            self.conn.send_bytes(message)
        except OSError as exc:
            raise self._unavailable(exc) from None
        loop.add_reader(fd, readable)
        try:
            return await asyncio.shield(reply)
        except asyncio.CancelledError:
            # The host answers regardless; that answer must be read now, or the next request would get it.
            while not reply.done():
                try:
                    await asyncio.shield(reply)
                except asyncio.CancelledError:
                    continue
            raise

    def _unavailable(self, exc: BaseException) -> HostUnavailableError:
        return HostUnavailableError(f"the host of session {self.name!r} stopped ({exc}); "
                                    "it restarts from its log, retry the request")

    def roundtrip(self, message: dict) -> dict:
        try:
            self.conn.send(message)
            return self.conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as exc:
            raise self._unavailable(exc) from None


def _raise(error: dict) -> None:
    cls = getattr(errors, error["type"], None)
    if isinstance(cls, type) and issubclass(cls, errors.PosegraphError):
        raise cls(error["message"], field=error.get("field"))
    if error["type"] == "InputError":
        raise errors.InputError(error["message"], field=error.get("field"))
    log.error("session host failure: %s\n%s", error["message"], error.get("traceback", ""))
    raise RuntimeError(error["message"])


class SessionManager:
    """Owns every session host of one service."""

    def __init__(self, data_dir: Path | None, host: HostConfig | None = None,
                 session_config: SessionConfig | None = None) -> None:
        self.data_dir = data_dir
        self.host = host or HostConfig(durable=data_dir is not None)
        self.session_config = session_config or SessionConfig()
        self._sessions: dict[str, SessionHandle] = {}
        self._create_lock = asyncio.Lock()
        self.started_at = time.time()
        self.start_s = 0.0

    # ----------------------------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Restore every stored session (in parallel, one process each) and make sure ``default`` exists."""
        start = time.perf_counter()
        names = stored_sessions(self.data_dir) if self.data_dir is not None else []
        if DEFAULT_SESSION not in names:
            names.append(DEFAULT_SESSION)
        handles = await asyncio.gather(*(self._spawn(n, None) for n in names))
        self._sessions.update({h.name: h for h in handles})
        self.start_s = time.perf_counter() - start

    async def close(self) -> None:
        await asyncio.gather(*(self._stop(h) for h in list(self._sessions.values())))
        self._sessions.clear()

    async def _spawn(self, name: str, config: SessionConfig | None) -> SessionHandle:
        parent, child = _context().Pipe()
        status = _context().Array("q", [-1, 0], lock=False)
        process = _context().Process(
            target=host_main, name=f"posegraphd-session-{name}", daemon=True,
            args=(name, str(self.data_dir) if self.data_dir else None,
                  (config or self.session_config).model_dump(), asdict(self.host), child, status))
        process.start()
        child.close()
        try:
            reply = await asyncio.get_running_loop().run_in_executor(None, parent.recv)
        except (EOFError, OSError):
            process.join(timeout=5)
            raise HostUnavailableError(f"the host of session {name!r} died while starting "
                                       f"(exit code {process.exitcode}); see the service log") from None
        if not reply["ok"]:
            process.join(timeout=5)
            _raise(reply["error"])
        handle = SessionHandle(name, process, parent, reply["value"], status)
        handle.published.version = handle.host_version
        handle.watcher = asyncio.get_running_loop().create_task(self._watch(handle))
        return handle

    async def _stop(self, handle: SessionHandle) -> None:
        if handle.watcher is not None:
            handle.watcher.cancel()
        async with handle.lock:
            try:
                await asyncio.get_running_loop().run_in_executor(None, handle.roundtrip, {"op": "stop"})
            except HostUnavailableError:
                pass
        handle.process.join(timeout=10)
        if handle.process.is_alive():
            handle.process.kill()
        handle.conn.close()
        for queue in handle.subscribers:
            queue.put_nowait(None)

    # ------------------------------------------------------------------------------------ sessions
    def names(self) -> list[str]:
        return sorted(self._sessions)

    def handle(self, name: str) -> SessionHandle:
        handle = self._sessions.get(name)
        if handle is None:
            raise errors.NotFoundError(f"no session {name!r}; create it with POST /v1/sessions", field="session")
        return handle

    async def create(self, name: str, config: SessionConfig | None = None) -> dict:
        check_session_name(name)
        async with self._create_lock:
            if name in self._sessions:
                raise errors.ConflictError(f"session {name!r} already exists", field="name")
            handle = await self._spawn(name, config)
            self._sessions[name] = handle
        return handle.info

    async def delete(self, name: str) -> None:
        if name == DEFAULT_SESSION:
            raise errors.ConflictError("the default session always exists and cannot be deleted", field="session")
        handle = self.handle(name)
        del self._sessions[name]
        await self._stop(handle)
        if self.data_dir is not None:
            path = session_log_path(self.data_dir, name)
            for suffix in ("", "-wal", "-shm"):
                Path(f"{path}{suffix}").unlink(missing_ok=True)

    # ------------------------------------------------------------------------------------- calls
    async def call(self, name: str, op: str, **args) -> object:
        handle = self.handle(name)
        async with handle.lock:
            reply = await self._roundtrip(handle, {"op": op, "args": args})
        if not reply["ok"]:
            _raise(reply["error"])
        return reply["value"]

    async def _roundtrip(self, handle: SessionHandle, message: dict) -> dict:
        try:
            if message["op"] in _SMALL_REPLIES:
                data = ForkingPickler.dumps(message)
                if len(data) <= _INLINE_BYTES:
                    return await handle.roundtrip_inline(data)
            return await asyncio.get_running_loop().run_in_executor(None, handle.roundtrip, message)
        except HostUnavailableError:
            await self._restart(handle)
            raise

    async def _restart(self, handle: SessionHandle) -> None:
        log.error("session %s: host died; restarting it from its log", handle.name)
        handle.process.join(timeout=1)
        fresh = await self._spawn(handle.name, None)
        if handle.watcher is not None:
            handle.watcher.cancel()
        handle.process, handle.conn, handle.info, handle.status = fresh.process, fresh.conn, fresh.info, fresh.status
        handle.watcher = fresh.watcher

    async def apply_json(self, name: str, body: bytes, max_factors: int) -> dict:
        """Apply a ``{"factors": [...]}`` body as one batch; the session host parses and checks it."""
        result = await self.call(name, "apply_json", body=body, max_factors=max_factors)
        self._publish(self.handle(name), result)
        return result

    async def retract(self, name: str, factor_id: str) -> dict:
        result = await self.call(name, "retract", factor_id=factor_id)
        self._publish(self.handle(name), {"version": result["version"], "retracted": result["factor"]})
        return result

    async def refine(self, name: str) -> dict:
        result = await self.call(name, "refine")
        info = await self.call(name, "info")
        self._publish(self.handle(name), {"version": info["version"], "refined": result})
        return result

    async def trajectory(self, name: str, robot: str | None = None) -> dict:
        """The trajectory at the host's newest version, or the last published one while the host is busy
        (a write in flight or a refinement running): readers never wait behind an optimisation."""
        handle = self.handle(name)
        published = handle.published
        cached = published.trajectory
        if cached is not None and (handle.busy or published.trajectory_version == handle.host_version):
            data = cached
        else:
            known = published.trajectory_version if cached is not None else None
            data = await self.call(name, "trajectory", known_version=known)
            if data.get("unchanged"):
                data = cached
            else:
                published.trajectory, published.trajectory_version = data, data["version"]
            published.version = max(published.version, data["version"])
        if robot is None:
            return data
        if robot not in data["robots"]:
            raise errors.NotFoundError(f"session {name!r} has no robot {robot!r}", field="robot")
        view = {"version": data["version"], "robots": {robot: data["robots"][robot]}}
        if robot in data.get("imu", {}):
            view["imu"] = {robot: data["imu"][robot]}
        return view

    # ---------------------------------------------------------------------------------------- events
    async def _watch(self, handle: SessionHandle, period_s: float = 0.25) -> None:
        """Turn changes the host makes on its own (idle refinements) into events."""
        while True:
            await asyncio.sleep(period_s)
            version = handle.host_version
            if version > handle.published.version and not handle.busy:
                self._publish(handle, {"version": version, "refined": {"installed": True, "by": "idle refinement"}})

    def _publish(self, handle: SessionHandle, event: dict) -> None:
        handle.published.version = max(handle.published.version, event.get("version", -1))
        for queue in list(handle.subscribers):
            if queue.full():
                queue.get_nowait()  # a slow reader loses the oldest update, never blocks the writer
            queue.put_nowait(event)

    async def events(self, name: str, max_events: int | None = None) -> AsyncIterator[dict]:
        handle = self.handle(name)
        queue: asyncio.Queue = asyncio.Queue(maxsize=256)
        handle.subscribers.add(queue)
        try:
            sent = 0
            while max_events is None or sent < max_events:
                event = await queue.get()
                if event is None:
                    return
                yield event
                sent += 1
        finally:
            handle.subscribers.discard(queue)
