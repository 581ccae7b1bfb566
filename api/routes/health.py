"""Liveness and Prometheus metrics."""

from __future__ import annotations

import time
from importlib import metadata

from fastapi import APIRouter
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.responses import Response

from api.deps import ManagerDep, MetricsDep, require_auth
from api.responses import json_response
from api.schemas import HealthPublic

router = APIRouter(tags=["service"])

try:
    VERSION = metadata.version("posegraphd")
except metadata.PackageNotFoundError:  # pragma: no cover - running from a source tree
    VERSION = "0+unknown"


@router.get("/healthz", response_model=HealthPublic)
async def healthz(manager: ManagerDep) -> Response:
    """Liveness: answers without a token and without touching any session."""
    return json_response({"status": "ok", "sessions": len(manager.names()),
                          "uptime_s": time.time() - manager.started_at, "start_s": manager.start_s,
                          "version": VERSION})


@router.get("/metrics", dependencies=[require_auth], response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format."}})
async def metrics(metrics: MetricsDep) -> Response:
    """Prometheus metrics: `posegraphd_http_requests_total`, `posegraphd_factors_applied_total`,
    `posegraphd_batches_total`, `posegraphd_batch_latency_seconds`, `posegraphd_loop_closure_decisions_total`,
    `posegraphd_sessions` and `posegraphd_http_request_duration_seconds`. Needs a token when tokens are on."""
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
