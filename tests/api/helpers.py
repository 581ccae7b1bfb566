"""Helpers of the API tests: factor builders, test settings, a live uvicorn server."""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path

import uvicorn

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's "use httpx2 with the TestClient" notice
    from fastapi.testclient import TestClient

from api.config import Settings
from api.main import create_app

IDENTITY = {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}
ODOM_SIGMAS = [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]


def prior(key: str = "r/0", id: str | None = "p0", **extra) -> dict:
    factor = {"type": "prior", "key": key, "pose": IDENTITY, "sigmas": [1e-3] * 6, **extra}
    if id is not None:
        factor["id"] = id
    return factor


def between(a: str, b: str, dx: float = 1.0, id: str | None = None, **extra) -> dict:
    factor = {"type": "between", "from": a, "to": b,
              "measured": {"t": [dx, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": ODOM_SIGMAS, **extra}
    if id is not None:
        factor["id"] = id
    return factor


def loop_closure(a: str, b: str, dx: float, id: str | None = None, **extra) -> dict:
    factor = {"type": "loop_closure", "from": a, "to": b,
              "measured": {"t": [dx, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}, "sigmas": ODOM_SIGMAS,
              "source": "test", "score": 0.9, **extra}
    if id is not None:
        factor["id"] = id
    return factor


def square_loop(robot: str = "r", n: int = 5) -> list[dict]:
    """A prior, n-1 odometry steps of 1 m along x (with stamps) and a loop closure from the last to the first."""
    factors = [prior(f"{robot}/0", id=f"{robot}-p0", stamp=0.0)]
    for i in range(1, n):
        factors.append(between(f"{robot}/{i - 1}", f"{robot}/{i}", id=f"{robot}-o{i}", to_stamp=0.5 * i))
    factors.append(loop_closure(f"{robot}/{n - 1}", f"{robot}/0", -(n - 1.0), id=f"{robot}-lc"))
    return factors


def make_settings(tmp_path: Path | None, **overrides) -> Settings:
    """Fast test settings: no idle refinement (deterministic estimates), a data dir unless in memory."""
    values = {"idle_refine_s": 0.0}
    if tmp_path is None:
        values["in_memory"] = True
    else:
        values["data_dir"] = tmp_path
    values.update(overrides)
    return Settings(**values)


def open_client(settings: Settings) -> TestClient:
    """A TestClient of a new app (use it as a context manager, so that the lifespan runs)."""
    return TestClient(create_app(settings))


class LiveServer:
    """The app served by uvicorn on 127.0.0.1 (a free port) in a background thread."""

    def __init__(self, settings: Settings) -> None:
        self.app = create_app(settings)
        config = uvicorn.Config(self.app, host="127.0.0.1", port=0, log_level="warning", access_log=False,
                                timeout_graceful_shutdown=2, lifespan="on")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn-test", daemon=True)
        self.url = ""

    def start(self, timeout_s: float = 30.0) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the test server did not start")
            time.sleep(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        return self

    def stop(self, timeout_s: float = 20.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout_s)
        if self.thread.is_alive():  # pragma: no cover - a hung shutdown must not hang the suite
            self.server.force_exit = True
            self.thread.join(5)
