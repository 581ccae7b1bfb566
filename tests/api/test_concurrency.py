"""Readers never wait behind a writer: while a session is busy they get the last published estimate."""

from __future__ import annotations

import threading
import time

from tests.api.helpers import between, make_settings, open_client, square_loop

BASE = "/v1/sessions/default"


def test_readers_get_the_last_estimate_while_a_write_holds_the_session():
    with open_client(make_settings(None)) as client:
        assert client.post(f"{BASE}/factors", json={"factors": square_loop("r", 4)}).status_code == 200
        published = client.get(f"{BASE}/trajectory").json()
        info = client.get(BASE).json()
        handle = client.app.state.manager.handle("default")
        client.portal.call(handle.lock.acquire)  # what a long write or refinement does
        try:
            writer_done = threading.Event()

            def write() -> None:
                client.post(f"{BASE}/factors", json={"factors": [between("r/3", "r/4")]})
                writer_done.set()

            writer = threading.Thread(target=write, daemon=True)
            writer.start()
            started = time.monotonic()
            assert client.get(f"{BASE}/trajectory").json() == published
            assert client.get(f"{BASE}/trajectory", params={"format": "tum", "robot": "r"}).status_code == 200
            assert client.get(BASE).json() == info
            assert client.get("/healthz").status_code == 200
            assert time.monotonic() - started < 5.0
            assert not writer_done.is_set()  # the writer waits for the session, the readers did not
        finally:
            client.portal.call(handle.lock.release)
        writer.join(timeout=10)
        assert writer_done.is_set()
        after = client.get(f"{BASE}/trajectory").json()
        assert after["version"] > published["version"] and after["robots"]["r"]["indices"] == list(range(5))


def test_sessions_are_independent():
    with open_client(make_settings(None)) as client:
        client.post("/v1/sessions", json={"name": "other"})
        handle = client.app.state.manager.handle("default")
        client.portal.call(handle.lock.acquire)
        try:
            response = client.post("/v1/sessions/other/factors", json={"factors": square_loop("q", 3)})
            assert response.status_code == 200  # a busy session does not hold up another one
        finally:
            client.portal.call(handle.lock.release)
