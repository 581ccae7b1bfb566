"""Factors: POST a batch (atomic), retract one by id.

A batch is validated once, by the session host that applies it (``backend.validation``): the route checks
only the envelope (a JSON object holding a non-empty ``factors`` list within ``max_batch_factors``) and
forwards the factors as they came. Validating here as well built every pose and noise model twice and cost
about as much as a small iSAM2 update. The OpenAPI document still describes the body in full
(:class:`api.schemas.FactorBatchCreate`, see :func:`api.main.create_app`).
"""

from __future__ import annotations

import time
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Path, Request
from starlette.responses import Response

from api.deps import ManagerDep, MetricsDep, SessionName, SettingsDep, require_auth
from api.errors import InvalidJson
from api.responses import json_response
from api.schemas import ERROR_RESPONSES, FACTOR_EXAMPLES, BatchPublic, RetractPublic
from backend.errors import InputError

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
    factors = batch_factors(await request.body(), settings.max_batch_factors)
    start = time.perf_counter()
    result = await manager.apply(session, factors)
    metrics.observe_batch(result, time.perf_counter() - start)
    return json_response({**result, "factors": with_decisions(result["factors"])})


def batch_factors(body: bytes, max_factors: int) -> list[Any]:
    """The ``factors`` of a ``{"factors": [...]}`` body, envelope checked; the factors themselves are not."""
    try:
        document = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise InvalidJson(f"the body is not valid JSON ({exc})") from None
    if not isinstance(document, dict):
        raise InputError('the body must be a JSON object {"factors": [...]}', field=None)
    extra = sorted(set(document) - {"factors"})
    if extra:
        raise InputError(f"{extra[0]}: extra inputs are not permitted (a batch has only 'factors')", field=extra[0])
    factors = document.get("factors")
    if not isinstance(factors, list) or not factors:
        raise InputError("factors: expected a non-empty list of factors", field="factors")
    if len(factors) > max_factors:
        raise InputError(f"a batch holds at most {max_factors} factors (max_batch_factors), "
                         f"this one has {len(factors)}; split it", field="factors")
    return factors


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
