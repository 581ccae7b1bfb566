"""The server-sent-events stream: bounded by max_events, never hangs the suite."""

from __future__ import annotations

import asyncio
import threading
import time

import orjson

from api.routes.events import sse_stream
from tests.api.helpers import between, make_settings, open_client, square_loop

BASE = "/v1/sessions/default"


def parse_sse(text: str) -> list[tuple[str, dict]]:
    events = []
    for frame in text.split("\n\n"):
        fields = dict(line.split(": ", 1) for line in frame.splitlines() if line and not line.startswith(":"))
        if "data" in fields:
            events.append((fields.get("event", "message"), orjson.loads(fields["data"])))
    return events


def wait_for_subscriber(app, session="default", timeout_s=10.0) -> None:
    handle = app.state.manager.handle(session)
    deadline = time.monotonic() + timeout_s
    while not handle.subscribers:
        assert time.monotonic() < deadline, "the event stream never subscribed"
        time.sleep(0.01)


def test_events_while_another_thread_posts():
    with open_client(make_settings(None)) as client:
        received: dict = {}

        def listen() -> None:
            response = client.get(f"{BASE}/events", params={"max_events": 2})
            received["status"] = response.status_code
            received["type"] = response.headers["content-type"]
            received["text"] = response.text

        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        wait_for_subscriber(client.app)
        assert client.post(f"{BASE}/factors", json={"factors": square_loop("r", 3)}).status_code == 200
        assert client.post(f"{BASE}/factors", json={"factors": [between("r/2", "r/3")]}).status_code == 200
        listener.join(timeout=20)
        assert not listener.is_alive(), "the stream did not end after max_events"
    assert received["status"] == 200 and received["type"].startswith("text/event-stream")
    events = parse_sse(received["text"])
    assert [name for name, _ in events] == ["estimate", "estimate"]
    first, second = events[0][1], events[1][1]
    assert first["kind"] == "batch" and first["latest"]["r"]["key"] == "r/2"
    assert second["latest"]["r"]["key"] == "r/3" and second["version"] > first["version"]
    assert received["text"].startswith(": connected")


def test_events_unknown_session_is_404():
    with open_client(make_settings(None)) as client:
        assert client.get("/v1/sessions/nosuch/events").status_code == 404
        assert client.get(f"{BASE}/events", params={"max_events": 0}).status_code == 422


def test_keepalive_comment():
    async def quiet():
        await asyncio.Event().wait()
        yield {}

    async def first_frames():
        frames = sse_stream(quiet(), "default", keepalive_s=0.01)
        try:
            return [await anext(frames), await anext(frames)]
        finally:
            await frames.aclose()

    assert asyncio.run(asyncio.wait_for(first_frames(), 5)) == [b": connected\n\n", b": keep-alive\n\n"]
