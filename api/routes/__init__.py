"""The API's routers, one module per resource, aggregated into ``api_router``."""

from __future__ import annotations

from fastapi import APIRouter

from api.routes import events, factors, health, loop_closures, poses, sessions, trajectory

api_router = APIRouter()
for module in (sessions, factors, trajectory, poses, loop_closures, events, health):
    api_router.include_router(module.router)

__all__ = ["api_router"]
