"""A typed, synchronous client for the posegraphd HTTP API (what front-ends and ``replay --server`` use).

The transport is urllib3's connection pool: a request costs about a third of what it costs with httpx here
(0.2 vs 0.5 ms on loopback), which is most of the client's share of a small batch's round trip.

Retries are safe by construction: :meth:`PosegraphClient.post_factors` gives every factor without an ``id``
a unique one *before* the first attempt, and the server treats a re-sent id as a no-op that returns the
original result. Connection failures, timeouts and 502/503/504 replies are retried with exponential backoff;
4xx replies never are (they raise :class:`ClientError` at once).

Example::

    with PosegraphClient("http://127.0.0.1:8000", token=None) as client:
        with FactorBatcher(client, "default", max_factors=500) as batcher:
            for factor in factors:
                batcher.add(factor)
        traj = client.trajectory("default", robot="r", format="tum")
"""

from __future__ import annotations

import logging
import random
import time
from collections.abc import Iterable, Iterator
from itertools import count
from typing import Any, Literal, NotRequired, TypedDict
from urllib.parse import quote, urlencode
from uuid import uuid4

import orjson
import urllib3
from urllib3.exceptions import NewConnectionError, ProtocolError
from urllib3.exceptions import TimeoutError as _Timeout

from backend.errors import InputError, PosegraphError

log = logging.getLogger(__name__)

TrajectoryFormat = Literal["json", "tum", "kitti", "g2o"]
RETRY_STATUSES = frozenset({502, 503, 504})
_RETRY_EXCEPTIONS = (_Timeout, ProtocolError, NewConnectionError, OSError)
_MAX_DELAY_S = 30.0


class ClientError(PosegraphError):
    """An error reply of the service (``status`` >= 400) or, with ``status`` 0, no reply after all retries.

    ``code``, ``message`` and ``field`` are the server's ``{"error": {...}}`` when it sent one.
    """

    def __init__(self, status: int, code: str, message: str, field: str | None = None) -> None:
        super().__init__(f"{message} (HTTP {status}, {code})" if status else message, field=field)
        self.status = status
        self.code = code
        self.message = message


# ------------------------------------------------------------------------------------- reply shapes
class Pose(TypedDict, total=False):
    """``T_world_body``: ``t`` in metres, ``q_wxyz`` a unit quaternion; ``stamp`` in seconds or None."""

    key: str
    index: int
    t: list[float]
    q_wxyz: list[float]
    stamp: float | None
    covariance: list[list[float]]  # 6x6, GTSAM order [rx, ry, rz, tx, ty, tz] (pose() only)
    covariance_ros: list[list[float]]  # 6x6, ROS order [x, y, z, roll, pitch, yaw] (pose() only)
    version: int


class FactorResult(TypedDict):
    index: int
    id: str | None
    type: str
    status: str  # applied | accepted | rejected | pending | retracted
    reason: str
    duplicate: bool
    decision: NotRequired[str]  # loop closures only: accepted | rejected | pending


class BatchResult(TypedDict):
    batch: int
    version: int
    factors: list[FactorResult]
    latest: dict[str, Pose]
    created: list[str]
    update_ms: float


class Trajectory(TypedDict):
    session: str
    version: int
    robots: dict[str, list[Pose]]


class Decisions(TypedDict):
    next: int
    decisions: list[dict[str, Any]]


class PosegraphClient:
    """Talks to one posegraphd service.

    ``timeout``: seconds for connecting and for each read/write. ``retries``: how many times a failed
    attempt is repeated (so ``retries + 1`` attempts at most). ``backoff_s``: the first wait, doubled after
    each further failure (a ``Retry-After`` header from the server is honoured, capped at 30 s).
    """

    def __init__(self, base_url: str, token: str | None = None, timeout: float = 30.0, retries: int = 3,
                 backoff_s: float = 0.2, *, pool: urllib3.connectionpool.HTTPConnectionPool | None = None) -> None:
        headers = {"accept": "application/json", "user-agent": "posegraphd-client/1"}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self.base_url = base_url.rstrip("/")
        self.timeout = timeout
        self.retries = max(0, int(retries))
        self.backoff_s = backoff_s
        self._ids = count()
        self._id_prefix = uuid4().hex[:12]
        # Retries are ours (they must reuse the factor ids), so urllib3's own are off.
        self._http = pool or urllib3.connection_from_url(self.base_url, maxsize=4, block=False, retries=False)
        self._headers = headers
        self._timeout = urllib3.Timeout(connect=timeout, read=timeout)

    # ----------------------------------------------------------------------------------- plumbing
    def _request(self, method: str, path: str, *, json: Any = None, params: dict | None = None,
                 ok_after_retry: tuple[int, ...] = ()) -> urllib3.BaseHTTPResponse:
        content = None if json is None else orjson.dumps(json)
        headers = self._headers if content is None else {**self._headers, "content-type": "application/json"}
        if params:
            path = f"{path}?{urlencode(params)}"
        attempt = 0
        while True:
            try:
                response = self._http.urlopen(method, path, body=content, headers=headers, timeout=self._timeout,
                                              retries=False, redirect=False)
            except _RETRY_EXCEPTIONS as exc:
                if attempt >= self.retries:
                    raise ClientError(0, "unreachable", f"{method} {path} failed after {attempt + 1} "
                                      f"attempt(s): {type(exc).__name__}: {exc}") from exc
                self._sleep(attempt, None)
                attempt += 1
                continue
            if response.status in RETRY_STATUSES and attempt < self.retries:
                self._sleep(attempt, response.headers.get("retry-after"))
                attempt += 1
                continue
            if attempt > 0 and response.status in ok_after_retry:
                return response  # an earlier attempt succeeded but its reply was lost
            if response.status >= 400:
                raise _error_of(response)
            return response

    def _sleep(self, attempt: int, retry_after: str | None) -> None:
        delay = self.backoff_s * (2**attempt) * (1.0 + 0.1 * random.random())
        if retry_after is not None:
            try:
                delay = max(delay, float(retry_after))
            except ValueError:
                pass
        time.sleep(min(delay, _MAX_DELAY_S))

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return orjson.loads(self._request(method, path, **kwargs).data)

    @staticmethod
    def _session(name: str) -> str:
        return f"/v1/sessions/{quote(name, safe='')}"

    def new_factor_id(self) -> str:
        """A factor id unique to this client: ``<12 hex of a uuid4>-<n>``."""
        return f"{self._id_prefix}-{next(self._ids)}"

    # ------------------------------------------------------------------------------------ service
    def health(self) -> dict[str, Any]:
        """``{"status": "ok", "sessions", "uptime_s", "start_s", "version"}``."""
        return self._json("GET", "/healthz")

    def wait_ready(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """Poll ``/healthz`` until the service answers (or raise ClientError after ``timeout_s`` seconds)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.health()
            except ClientError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.1)

    # ----------------------------------------------------------------------------------- sessions
    def create_session(self, name: str, config: dict[str, Any] | None = None,
                       exist_ok: bool = False) -> dict[str, Any]:
        """Create a session; with ``exist_ok``, an existing one is returned instead of raising (409).

        A 409 on a *retry* (the first attempt created it but its reply was lost) counts as success."""
        body: dict[str, Any] = {"name": name}
        if config is not None:
            body["config"] = config
        try:
            response = self._request("POST", "/v1/sessions", json=body, ok_after_retry=(409,))
            if response.status == 409:
                return self.session(name)
            return orjson.loads(response.data)
        except ClientError as exc:
            if exist_ok and exc.status == 409 and exc.field == "name":
                return self.session(name)
            raise

    def list_sessions(self) -> list[str]:
        return [s["name"] for s in self._json("GET", "/v1/sessions")["sessions"]]

    def session(self, name: str) -> dict[str, Any]:
        """Counts (robots, poses, factors, batches), version and config of a session."""
        return self._json("GET", self._session(name))

    def delete_session(self, name: str) -> None:
        self._request("DELETE", self._session(name), ok_after_retry=(404,))

    def refine(self, session: str) -> dict[str, Any]:
        """Batch-solve the session's graph now; ``installed`` says whether the solution replaced iSAM2's."""
        return self._json("POST", f"{self._session(session)}/refine")

    # ------------------------------------------------------------------------------------ factors
    def post_factors(self, session: str, factors: list[dict[str, Any]]) -> BatchResult:
        """Apply ``factors`` (wire-format dicts) as one atomic batch.

        Each factor without an ``id`` gets one (see :meth:`new_factor_id`) in a copy, before the first
        attempt, so a retry after a lost reply is answered with the original result (``duplicate``)."""
        batch = [f if f.get("id") is not None else {**f, "id": self.new_factor_id()} for f in factors]
        return self._json("POST", f"{self._session(session)}/factors", json={"factors": batch})

    def retract(self, session: str, factor_id: str) -> dict[str, Any]:
        """Remove a factor by id; ``{"factor": {... "status": "retracted"}, "version"}``."""
        return self._json("DELETE", f"{self._session(session)}/factors/{quote(factor_id, safe='')}")

    # ---------------------------------------------------------------------------------- estimates
    def trajectory(self, session: str, robot: str | None = None,
                   format: TrajectoryFormat = "json") -> Trajectory | str:  # noqa: A002 - the API's name
        """The estimate: a dict for ``json``, the file text for ``tum``, ``kitti`` and ``g2o``."""
        params: dict[str, str] = {"format": format}
        if robot is not None:
            params["robot"] = robot
        response = self._request("GET", f"{self._session(session)}/trajectory", params=params)
        return orjson.loads(response.data) if format == "json" else response.data.decode()

    def pose(self, session: str, key: str) -> Pose:
        """One pose ``"<robot>/<index>"`` with its 6x6 marginal covariance (GTSAM and ROS order)."""
        robot, sep, index = key.rpartition("/")
        if not sep or not robot or not index.isdigit():
            raise ClientError(0, "invalid_input", f"pose keys look like '<robot>/<index>', got {key!r}",
                              field="key")
        return self._json("GET", f"{self._session(session)}/poses/{quote(robot, safe='')}/{index}")

    def loop_closures(self, session: str, since: int = 0) -> Decisions:
        """Loop-closure decisions from number ``since`` on; pass the reply's ``next`` to poll for new ones."""
        return self._json("GET", f"{self._session(session)}/loop-closures", params={"since": since})

    def events(self, session: str, max_events: int | None = None) -> Iterator[dict[str, Any]]:
        """Estimate updates as they happen (server-sent events); blocks between them. Not retried."""
        path = f"{self._session(session)}/events"
        if max_events is not None:
            path += f"?{urlencode({'max_events': max_events})}"
        try:
            response = self._http.urlopen("GET", path, headers=self._headers, preload_content=False, retries=False,
                                          timeout=urllib3.Timeout(connect=self.timeout, read=None))
        except _RETRY_EXCEPTIONS as exc:
            raise ClientError(0, "unreachable", f"GET {path} failed: {type(exc).__name__}: {exc}") from exc
        try:
            if response.status >= 400:
                response.read()
                raise _error_of(response)
            data: list[str] = []
            for line in _lines(response):
                if line.startswith("data:"):
                    data.append(line[5:].lstrip())
                elif not line and data:
                    yield orjson.loads("\n".join(data))
                    data = []
        finally:
            response.release_conn()

    # ---------------------------------------------------------------------------------- lifecycle
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PosegraphClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _lines(response: urllib3.BaseHTTPResponse) -> Iterator[str]:
    """The body's lines as they arrive (each server-sent event is flushed as one chunk)."""
    chunks = response.read_chunked() if response.chunked else response.stream(1)
    tail = b""
    for chunk in chunks:
        *complete, tail = (tail + chunk).split(b"\n")
        for line in complete:
            yield line.rstrip(b"\r").decode()
    if tail:
        yield tail.rstrip(b"\r").decode()


def _error_of(response: urllib3.BaseHTTPResponse) -> ClientError:
    try:
        error = orjson.loads(response.data)["error"]
        return ClientError(response.status, str(error.get("code", "error")),
                           str(error.get("message", "")), error.get("field"))
    except (orjson.JSONDecodeError, KeyError, TypeError, AttributeError):
        text = response.data[:200].decode(errors="replace") if response.data else response.reason
        return ClientError(response.status, "http_error", text or f"HTTP {response.status}")


class FactorBatcher:
    """Collects factors and posts them ``max_factors`` at a time (each post one atomic batch).

    Leaving the ``with`` block normally flushes what is left; ``results`` keeps every batch reply and
    ``latest`` the newest pose seen per robot.
    """

    def __init__(self, client: PosegraphClient, session: str, max_factors: int = 500) -> None:
        if max_factors < 1:
            raise InputError(f"max_factors must be >= 1, got {max_factors}", field="max_factors")
        self.client = client
        self.session = session
        self.max_factors = max_factors
        self.pending: list[dict[str, Any]] = []
        self.results: list[BatchResult] = []
        self.latest: dict[str, Pose] = {}
        self.sent = 0

    def add(self, factor: dict[str, Any]) -> BatchResult | None:
        """Queue one factor (given an id now if it has none, so a failed flush can be retried safely);
        returns the batch reply when this filled a batch and it was posted."""
        if factor.get("id") is None:
            factor = {**factor, "id": self.client.new_factor_id()}
        self.pending.append(factor)
        if len(self.pending) >= self.max_factors:
            return self.flush()
        return None

    def extend(self, factors: Iterable[dict[str, Any]]) -> None:
        for factor in factors:
            self.add(factor)

    def flush(self) -> BatchResult | None:
        """Post what is queued (nothing happens when the queue is empty). If the post fails, the factors
        stay queued with their ids: flushing again is safe."""
        if not self.pending:
            return None
        result = self.client.post_factors(self.session, self.pending)
        self.sent += len(self.pending)
        self.pending = []
        self.results.append(result)
        self.latest.update(result.get("latest", {}))
        return result

    def __enter__(self) -> FactorBatcher:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.flush()
