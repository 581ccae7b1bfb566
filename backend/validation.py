"""Pydantic's validation errors as the project's own, with a field path a client can act on.

Both edges that validate input use this: the API for query, path and small bodies, and the session host for
factor batches (parsed and validated once, where they are applied: the service forwards a batch's body as
bytes, see :func:`batch_from_json`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import orjson
from pydantic import TypeAdapter, ValidationError

from backend.errors import InputError, InvalidJsonError, PosegraphError
from backend.factors.specs import FactorSpec

FACTOR_TAGS = frozenset({"prior", "between", "loop_closure", "position", "imu"})
LOCATIONS = frozenset({"body", "query", "path", "header", "cookie"})
_FACTORS = TypeAdapter(list[FactorSpec])


def field_path(loc: Sequence) -> str | None:
    """A pydantic error location as a field path: ``("body", "factors", 3, "prior", "pose", "Pose3In",
    "q_wxyz")`` becomes ``factors[3].pose.q_wxyz`` (union tags and member labels dropped)."""
    parts = list(loc)
    if parts and parts[0] in LOCATIONS:
        parts = parts[1:]
    out = ""
    previous: object = None
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str):
            is_tag = part in FACTOR_TAGS and isinstance(previous, int)
            is_label = part[:1].isupper() or "[" in part or "(" in part
            if not (is_tag or is_label):
                out += f".{part}" if out else part
        previous = part
    return out or None


def as_posegraph_error(problems: list[dict], prefix: Sequence = ()) -> PosegraphError:
    """The first of pydantic's ``problems`` as a :class:`PosegraphError`; ``prefix`` is prepended to its location.

    An error our own validators raised keeps its class (hence its code) and message, its field nested under
    the location pydantic reports."""
    if not problems:
        return InputError("the request is not valid")
    first = problems[0]
    field = field_path((*prefix, *first.get("loc", ())))
    cause = (first.get("ctx") or {}).get("error")
    if isinstance(cause, PosegraphError):
        if cause.field:
            inner = cause.field
            if field is None:
                field = inner
            elif not (field == inner or field.endswith("." + inner)):
                field = f"{field}.{inner}"
        return type(cause)(cause.message, field=field)
    message = str(first.get("msg", "invalid input"))
    if first.get("type") in ("union_tag_invalid", "union_tag_not_found"):
        field = f"{field}.type" if field else "type"
    return InputError(f"{field}: {message}" if field else message, field=field)


def parse_factors(batch: list) -> list:
    """Validate a wire-format batch (the body's ``factors`` list) into factor specs."""
    try:
        return _FACTORS.validate_python(batch)
    except ValidationError as exc:
        raise as_posegraph_error(exc.errors(), ("factors",)) from None


def batch_from_json(body: bytes, max_factors: int) -> list[Any]:
    """The ``factors`` of a ``{"factors": [...]}`` body with the envelope checked (a non-empty list of at most
    ``max_factors``); the factors themselves are checked by :func:`parse_factors`."""
    try:
        document = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise InvalidJsonError(f"the body is not valid JSON ({exc})") from None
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
