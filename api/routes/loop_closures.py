"""The loop-closure decision log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from starlette.responses import Response

from api.deps import ManagerDep, SessionName, require_auth
from api.responses import json_response
from api.schemas import ERROR_RESPONSES, DecisionsPublic

router = APIRouter(prefix="/v1/sessions/{session}", tags=["estimates"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)


@router.get("/loop-closures", response_model=DecisionsPublic)
async def get_loop_closures(
    manager: ManagerDep, session: SessionName,
    since: Annotated[int, Query(ge=0, le=2**53, description="Skip the first `since` decisions.")] = 0,
) -> Response:
    """Every loop-closure decision in order (accepted, rejected, pending, later re-decided or retracted), each
    with its reason. Poll with `since` = the previous reply's `next` to get only new ones."""
    result = await manager.call(session, "decisions", since=since)
    result["decisions"] = [{("from" if k == "from_" else k): v for k, v in decision.items()}
                           for decision in result["decisions"]]
    return json_response(result)
