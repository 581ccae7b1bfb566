"""Sessions (one map each): create, list, inspect, delete, refine now."""

from __future__ import annotations

from fastapi import APIRouter, Request, status
from starlette.responses import Response

from api.deps import Authorized, ManagerDep, SessionName, SettingsDep, require_auth
from api.errors import Forbidden
from api.responses import json_response
from api.schemas import ERROR_RESPONSES, RefinePublic, SessionCreate, SessionListPublic, SessionPublic
from backend.errors import ConflictError

router = APIRouter(prefix="/v1/sessions", tags=["sessions"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SessionPublic,
             responses={409: {"description": "The name is taken, or max_sessions is reached."}})
async def create_session(body: SessionCreate, manager: ManagerDep, settings: SettingsDep,
                         principal: Authorized) -> Response:
    """Create an empty session (a map) with its own host process and, unless in-memory, its own log."""
    if not principal.allows(body.name):
        raise Forbidden(f"this token is not valid for session {body.name!r}", field="name")
    if len(manager.names()) >= settings.max_sessions and body.name not in manager.names():
        raise ConflictError(f"the service holds its maximum of {settings.max_sessions} sessions "
                            "(max_sessions); delete one first", field="name")
    info = await manager.create(body.name, body.config)
    return json_response(info, status_code=status.HTTP_201_CREATED)


@router.get("", response_model=SessionListPublic)
async def list_sessions(manager: ManagerDep, principal: Authorized) -> Response:
    """The sessions this token may see (all of them when tokens are off or the token is not scoped)."""
    names = [n for n in manager.names() if principal.allows(n)]
    return json_response({"sessions": [{"name": n} for n in names]})


@router.get("/{session}", response_model=SessionPublic)
async def get_session(request: Request, manager: ManagerDep, session: SessionName) -> Response:
    """Counts, version and configuration of a session.

    While the session is busy (a write or a refinement), the last figures read are returned at once."""
    handle = manager.handle(session)
    cache: dict = request.app.state.info_cache
    cached = cache.get(session)
    if handle.lock.locked():
        info = cached[1] if cached is not None and cached[0] is handle else handle.info
    else:
        info = await manager.call(session, "info")
        cache[session] = (handle, info)
    return json_response(info)


@router.delete("/{session}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={409: {"description": "The default session cannot be deleted."}})
async def delete_session(manager: ManagerDep, session: SessionName) -> Response:
    """Stop a session's host and delete its log. `default` cannot be deleted."""
    await manager.delete(session)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{session}/refine", response_model=RefinePublic)
async def refine_session(manager: ManagerDep, session: SessionName) -> Response:
    """Solve the whole graph in batch now (Levenberg-Marquardt) and install it if it lowers the error.

    Writers to this session wait for it; readers keep getting the last published estimate meanwhile."""
    return json_response(await manager.refine(session))
