"""The estimate of a session: whole trajectories in JSON, TUM, KITTI or g2o."""

from __future__ import annotations

import asyncio
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from starlette.responses import Response

from api import render
from api.deps import ManagerDep, SessionName, require_auth
from api.responses import dumps
from api.schemas import ERROR_RESPONSES, TrajectoryPublic
from backend.conventions import ROBOT_PATTERN
from backend.errors import NotFoundError

router = APIRouter(prefix="/v1/sessions/{session}", tags=["estimates"], dependencies=[require_auth],
                   responses=ERROR_RESPONSES)

TEXT = "text/plain; charset=utf-8"
Format = Literal["json", "tum", "kitti", "g2o"]


@router.get(
    "/trajectory", response_model=TrajectoryPublic,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                     "description": "JSON, or text for tum, kitti and g2o."}},
)
async def get_trajectory(
    request: Request, manager: ManagerDep, session: SessionName,
    robot: Annotated[str | None, Query(pattern=ROBOT_PATTERN.pattern, description="One robot only.")] = None,
    fmt: Annotated[Format, Query(alias="format", description="json | tum | kitti | g2o")] = "json",
) -> Response:
    """The current estimate (``T_world_body`` per pose), per robot in index order.

    - `json`: `{session, version, robots: {robot: {indices, t, q_wxyz, stamps}}}`, columnar (row n of
      each array is pose n; `stamps[n]` is null when the pose has no stamp). Robots with IMU factors also
      carry `velocity` (N, 3, m/s, map frame) and `bias` (N, 6, `[ax, ay, az, gx, gy, gz]`), rows null for
      keyframes without IMU states.
    - `tum`: `stamp tx ty tz qx qy qz qw` lines (quaternion xyzw, as TUM requires). A pose sent without a
      stamp gets its **index** as its stamp. One trajectory per file: give `robot` when there are several.
    - `kitti`: 12 numbers a line, row-major 3x4 `[R|t]`; same robot rule as `tum`.
    - `g2o`: `VERTEX_SE3:QUAT` per pose (ids = position in the (robot, index)-sorted list, mapped back by a
      leading `# key <id> <robot>/<index>` comment per vertex) and `EDGE_SE3:QUAT` per active between and
      accepted loop-closure factor with its information matrix; priors, position and IMU factors and robust
      kernels have no g2o form and are left out.

    While a write or a refinement runs, the last published estimate is returned (see `version`).
    """
    if fmt == "g2o":
        graph = await manager.call(session, "export_graph")
        data = await manager.call(session, "trajectory")
        if robot is not None and robot not in data["robots"]:
            raise NotFoundError(f"session {session!r} has no robot {robot!r}", field="robot")
        text = await asyncio.to_thread(render.trajectory_g2o, data, graph["factors"], robot)
        return Response(text, media_type=TEXT)
    data = await manager.trajectory(session)
    if robot is not None and robot not in data["robots"]:
        raise NotFoundError(f"session {session!r} has no robot {robot!r}", field="robot")
    cache: dict = request.app.state.render_cache
    cache_key = (session, robot, fmt)
    hit = cache.get(cache_key)
    if hit is not None and hit[0] is data:
        body = hit[1]
    else:
        body = _render(session, data, robot, fmt)
        if len(cache) >= 64:  # bounded: a few sessions x robots x formats
            cache.clear()
        cache[cache_key] = (data, body)
    return Response(body, media_type="application/json" if fmt == "json" else TEXT)


def _render(session: str, data: dict, robot: str | None, fmt: Format) -> bytes:
    if fmt == "json":
        view = data if robot is None else {"version": data["version"],
                                           "robots": {robot: data["robots"][robot]},
                                           "imu": {k: v for k, v in data.get("imu", {}).items() if k == robot}}
        return dumps(render.trajectory_json(session, view))
    chosen = render.single_robot(data, robot)
    arrays = None if chosen is None else chosen[1]
    text = render.trajectory_tum(arrays) if fmt == "tum" else render.trajectory_kitti(arrays)
    return text.encode("ascii")
