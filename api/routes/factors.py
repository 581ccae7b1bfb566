"""Factors: POST a batch (atomic), retract one by id.

A batch is parsed and validated once, by the session host that applies it (``backend.validation``): the route
forwards the body's bytes as they came. Validating here as well built every pose and noise model twice and cost
about as much as a small iSAM2 update; parsing here and pickling the result over the pipe cost about a tenth of
an IMU stream's time. The OpenAPI document still describes the body in full
(:class:`api.schemas.FactorBatchCreate`, see :func:`api.main.create_app`).
"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Path, Request
from starlette.responses import Response

from api.deps import ManagerDep, MetricsDep, SessionName, SettingsDep, require_auth
from api.responses import json_response
from api.schemas import ERROR_RESPONSES, FACTOR_EXAMPLES, BatchPublic, RetractPublic

router = APIRouter(prefix="/v1/sessions/{session}/factors", tags=["factors"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)

BATCH_BODY = {"requestBody": {"required": True, "content": {"application/json": {
    "schema": {"$ref": "#/components/schemas/FactorBatchCreate"}, "examples": FACTOR_EXAMPLES}}}}


@router.post("", response_model=BatchPublic, openapi_extra=BATCH_BODY,
             responses={409: {"description": "A factor id was used before for a different factor."},
                        413: {"description": "The body exceeds max_request_bytes."}})
async def post_factors(
    request: Request, manager: ManagerDep, settings: SettingsDep, metrics: MetricsDep, session: SessionName,
) -> Response:
    """Apply a batch of factors atomically (all or none) and return the newest pose of every robot it
    touched, plus one result per factor (a loop closure's carries the verifier's `decision` and its `reason`).

    Factors may carry a client `id`: re-sending an id already applied is a no-op returning the original
    result (`duplicate: true`), so a client may retry after a timeout; the same id with other content is 409.
    """
    body = await request.body()
    start = time.perf_counter()
    result = await manager.apply_json(session, body, settings.max_batch_factors)
    metrics.observe_batch(result, time.perf_counter() - start)
    return json_response({**result, "factors": with_decisions(result["factors"])})


def with_decisions(results: list[dict]) -> list[dict]:
    """Loop closures' results also name their fate ``decision`` (the conventions' word for their status)."""
    return [{**r, "decision": r["status"]} if r.get("type") == "loop_closure" else r for r in results]


@router.delete("/{factor_id:path}", response_model=RetractPublic,
               responses={409: {"description": "Retracting it would leave poses unanchored."}})
async def retract_factor(
    manager: ManagerDep, session: SessionName,
    factor_id: Annotated[str, Path(min_length=1, max_length=128, description="The factor's client id.")],
) -> Response:
    """Remove a factor from the graph by its client id (a loop closure's decision becomes `retracted`).

    Retracting an already retracted factor returns its result with `duplicate: true`."""
    return json_response(await manager.retract(session, factor_id))
