"""The FastAPI application: ``create_app(settings)``; ``app_factory()`` for ``uvicorn --factory``.

Nothing is created at import time. Serve with uvicorn's own access log off (:func:`uvicorn_options`): the
app logs authorised requests itself (logger ``api.access``) so that rejected ones leave no trace.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from functools import partial
from typing import Any

from fastapi import FastAPI
from pydantic import TypeAdapter

from api import errors
from api.config import Settings, require_token_for_host
from api.deps import PRINCIPAL_STATE_KEY
from api.metrics import Metrics
from api.middleware import AccessMiddleware, AuthMiddleware, BodyLimitMiddleware
from api.responses import ORJSONResponse
from api.routes import api_router
from api.schemas import FactorBatchCreate
from backend.manager import SessionManager
from backend.worker import HostConfig

_BATCH_SCHEMA = TypeAdapter(FactorBatchCreate)
log = logging.getLogger(__name__)

DESCRIPTION = """
A pose-graph back-end: robots POST factors (odometry, loop closures, priors, GPS, IMU), the service keeps
an iSAM2 estimate per session and serves trajectories, poses with covariances and the loop-closure log.

Conventions: poses are `T_world_body` as `{"t": [x, y, z], "q_wxyz": [w, x, y, z]}` (metres, unit
quaternion); covariances are 6x6 row-major in GTSAM order `[rx, ry, rz, tx, ty, tz]` (or `covariance_ros`,
`sigmas`, `information`); keys are `"<robot>/<index>"`. Errors are `{"error": {"code", "message", "field"}}`.

Authentication: when the service has tokens, send `Authorization: Bearer <token>`; missing or invalid
tokens get 401, a token scoped to other sessions gets 403. `/healthz` and the docs need no token.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app for ``settings`` (from the environment when None). Its lifespan starts the session hosts."""
    settings = settings or Settings()
    require_token_for_host(settings)
    tokens = settings.token_table()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        data_dir = None if settings.in_memory else settings.data_dir
        host = HostConfig(idle_refine_s=settings.idle_refine_s, checkpoint_every=settings.checkpoint_every,
                          durable=not settings.in_memory)
        manager = SessionManager(data_dir, host)
        await manager.start()
        app.state.manager = manager
        log.info("posegraphd: %d session(s) ready in %.2f s (%s)", len(manager.names()), manager.start_s,
                 "in memory" if data_dir is None else data_dir)
        try:
            yield
        finally:
            await manager.close()

    app = FastAPI(
        title="posegraphd", version="1", description=DESCRIPTION, lifespan=lifespan,
        default_response_class=ORJSONResponse,
    )
    app.state.settings = settings
    app.state.tokens = tokens
    app.state.render_cache = {}
    app.state.info_cache = {}
    app.state.metrics = Metrics(
        lambda: len(app.state.manager.names()) if hasattr(app.state, "manager") else 0)
    errors.install(app)
    app.include_router(api_router)
    app.openapi = partial(_openapi_with_bodies, app.openapi)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_request_bytes)
    app.add_middleware(AuthMiddleware, tokens=tokens, principal_key=PRINCIPAL_STATE_KEY)
    app.add_middleware(AccessMiddleware, metrics=app.state.metrics, principal_key=PRINCIPAL_STATE_KEY,
                       auth_enabled=bool(tokens))
    return app


def _openapi_with_bodies(generate: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """FastAPI's document (``generate``, cached by FastAPI) plus the schemas of bodies that routes read
    themselves (the factor batch, which the session host validates), which no signature names."""
    schema = generate()
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    if "FactorBatchCreate" not in components:
        body = _BATCH_SCHEMA.json_schema(ref_template="#/components/schemas/{model}")
        for name, definition in body.pop("$defs", {}).items():
            components.setdefault(name, definition)
        components["FactorBatchCreate"] = body
    return schema


def app_factory() -> FastAPI:
    """``uvicorn --factory api.main:app_factory``: settings from ``POSEGRAPHD_*`` environment variables."""
    return create_app(Settings())


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for ``uvicorn.Config``/``uvicorn.run`` that this app expects."""
    return {
        "host": settings.host,
        "port": settings.port,
        "access_log": False,  # the app logs authorised requests itself
        "timeout_graceful_shutdown": 5,  # event streams end when the service stops
        "log_level": "info",
    }
