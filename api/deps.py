"""Dependency aliases: ``ManagerDep``, ``SettingsDep``, ``MetricsDep``, the token check ``Authorized``.

Authentication (only when tokens are configured): a missing, malformed or unknown token gets 401; a valid
token scoped to other sessions than the ``{session}`` of the path gets 403. :class:`api.middleware.
AuthMiddleware` decides before the body is read and records the principal in the scope's state; the
dependency hands it to routes (and checks by itself when the app runs without that middleware).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.config import Principal, Settings, TokenTable
from api.errors import Forbidden, Unauthorized
from api.metrics import Metrics
from api.middleware import bearer_token
from backend.manager import SessionManager
from backend.storage import SESSION_NAME

PRINCIPAL_STATE_KEY = "posegraphd_principal"

_bearer = HTTPBearer(auto_error=False, description="Required when the service is configured with tokens.")


async def get_manager(request: Request) -> SessionManager:
    return request.app.state.manager


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def authorize(
    request: Request, _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Principal:
    """Check the bearer token against every configured one (constant time) and the session scope."""
    known = request.scope.get("state", {}).get(PRINCIPAL_STATE_KEY)
    if known is not None:
        return known
    table: TokenTable = request.app.state.tokens
    session = request.path_params.get("session")
    outcome, principal = table.check(bearer_token(request.scope), session)
    if outcome == "unauthenticated":
        raise Unauthorized("a valid bearer token is required (Authorization: Bearer <token>)")
    if outcome == "forbidden":
        raise Forbidden(f"this token is not valid for session {session!r}", field="session")
    request.scope.setdefault("state", {})[PRINCIPAL_STATE_KEY] = principal
    return principal


ManagerDep = Annotated[SessionManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
Authorized = Annotated[Principal, Depends(authorize)]
#: The ``{session}`` path parameter of every session route.
SessionName = Annotated[str, Path(pattern=SESSION_NAME.pattern, examples=["default"],
                                  description="Session name; `default` always exists.")]
#: For ``APIRouter(dependencies=[require_auth])``.
require_auth = Depends(authorize)
