"""One pose with its marginal covariance."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Path
from starlette.responses import Response

from api.deps import ManagerDep, SessionName, require_auth
from api.responses import json_response
from api.schemas import ERROR_RESPONSES, PosePublic
from backend.conventions import ROBOT_PATTERN, KeyCodec, gtsam_to_ros

router = APIRouter(prefix="/v1/sessions/{session}/poses", tags=["estimates"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)


@router.get("/{robot}/{index}", response_model=PosePublic)
async def get_pose(
    manager: ManagerDep, session: SessionName,
    robot: Annotated[str, Path(pattern=ROBOT_PATTERN.pattern, examples=["robot1"])],
    index: Annotated[int, Path(ge=0, le=KeyCodec.MAX_INDEX, examples=[0])],
) -> Response:
    """The pose ``<robot>/<index>`` (the key's two parts are two path segments) with its 6x6 marginal
    covariance, body frame: `covariance` in GTSAM order [rx, ry, rz, tx, ty, tz], `covariance_ros` the same
    permuted to ROS order [x, y, z, roll, pitch, yaw]."""
    payload = await manager.call(session, "pose", key=f"{robot}/{index}")
    payload["covariance_ros"] = gtsam_to_ros(np.asarray(payload["covariance"], dtype=float)).tolist()
    return json_response(payload)
