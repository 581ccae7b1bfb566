"""Fast responses: orjson straight to bytes (no ``jsonable_encoder`` pass over big payloads)."""

from __future__ import annotations

from typing import Any

import orjson
from starlette.responses import Response

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def dumps(payload: Any) -> bytes:
    """JSON bytes; numpy arrays and scalars are serialised natively, NaN and inf become null."""
    return orjson.dumps(payload, option=_OPTIONS)


class ORJSONResponse(Response):
    media_type = "application/json"

    def render(self, content: Any) -> bytes:
        return dumps(content)


def json_response(payload: Any, status_code: int = 200) -> Response:
    return Response(dumps(payload), status_code=status_code, media_type="application/json")
