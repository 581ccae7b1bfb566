"""A server-sent-events stream of estimate updates."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Query
from starlette.responses import StreamingResponse

from api.deps import ManagerDep, SessionName, require_auth
from api.responses import dumps
from api.schemas import ERROR_RESPONSES

router = APIRouter(prefix="/v1/sessions/{session}", tags=["estimates"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)

KEEPALIVE_S = 15.0


def estimate_event(session: str, event: dict) -> dict:
    """The ``data`` of one ``estimate`` event (see :class:`api.schemas.EstimateEvent`)."""
    if "retracted" in event:
        return {"session": session, "version": event["version"], "kind": "retract", "latest": None,
                "detail": {"factor": event["retracted"]}}
    if "refined" in event:
        return {"session": session, "version": event["version"], "kind": "refine", "latest": None,
                "detail": event["refined"]}
    factors = event.get("factors", [])
    decisions = [{**f, "decision": f["status"]} for f in factors
                 if f.get("type") == "loop_closure" and not f.get("duplicate")]
    return {"session": session, "version": event.get("version"), "kind": "batch",
            "latest": event.get("latest"), "detail": {"batch": event.get("batch"), "factors": len(factors),
                       "created": len(event.get("created", [])), "loop_closures": decisions}}


async def sse_stream(updates: AsyncIterator[dict], session: str, keepalive_s: float = KEEPALIVE_S
                     ) -> AsyncIterator[bytes]:
    """SSE frames: ``event: estimate`` / ``id: <version>`` / ``data: <json>``, and a ``: keep-alive`` comment
    whenever ``keepalive_s`` pass without an update. Ends when ``updates`` does (max_events, shutdown)."""
    pending = asyncio.ensure_future(anext(updates))
    try:
        await asyncio.sleep(0)  # let the subscription register before the client hears it is connected
        yield b": connected\n\n"
        while True:
            done, _ = await asyncio.wait({pending}, timeout=keepalive_s)
            if not done:
                yield b": keep-alive\n\n"
                continue
            try:
                event = pending.result()
            except StopAsyncIteration:
                return
            data = estimate_event(session, event)
            yield b"event: estimate\nid: %d\ndata: %s\n\n" % (data["version"] or 0, dumps(data))
            pending = asyncio.ensure_future(anext(updates))
    finally:
        pending.cancel()
        with contextlib.suppress(BaseException):
            await pending
        with contextlib.suppress(BaseException):
            await updates.aclose()


@router.get(
    "/events",
    responses={200: {"content": {"text/event-stream": {"schema": {"type": "string"}}},
                     "description": "`event: estimate` frames, `data` an EstimateEvent object."}},
)
async def get_events(
    manager: ManagerDep, session: SessionName,
    max_events: Annotated[int | None, Query(ge=1, le=1_000_000, description="Close after this many.")] = None,
) -> StreamingResponse:
    """Server-sent events, one `event: estimate` per change of the estimate (batch, retraction,
    refinement), `data` = `{session, version, kind, latest, detail}`. A `: keep-alive` comment comes every
    15 s of silence. The stream ends after `max_events` events when given. A slow reader loses the oldest
    updates rather than slowing writers."""
    manager.handle(session)  # 404 before the stream starts
    updates = manager.events(session, max_events=max_events)
    return StreamingResponse(sse_stream(updates, session), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
