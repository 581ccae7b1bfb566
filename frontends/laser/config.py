"""Parameters of the 2D laser front-end, one pydantic model per component (metres, radians, seconds)."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ScanConfig(_Config):
    """Which readings are used: closer than ``min_range`` is the robot itself, beyond ``max_range`` too noisy."""

    min_range: float = Field(0.1, ge=0.0)
    max_range: float = Field(30.0, gt=0.0)
    lasers: tuple[str, ...] = ("FLASER", "ROBOTLASER1")


class ICPConfig(_Config):
    """Point-to-line ICP (Censi's PL-ICP metric) with robust correspondence rejection.

    Correspondences farther than ``max_correspondence`` are dropped, the rest weighted by a Huber kernel of
    width ``huber`` on the point-to-line residual, and the worst ``trim_fraction`` of them discarded (trimmed
    ICP) so that doors, people and unseen walls cannot pull the solution."""

    max_iterations: int = Field(30, ge=1)
    max_correspondence: float = Field(0.5, gt=0.0)
    min_correspondence: float = Field(0.15, gt=0.0)
    huber: float = Field(0.03, gt=0.0)
    trim_fraction: float = Field(0.0, ge=0.0, lt=0.9)
    normal_neighbours: int = Field(5, ge=2)
    max_normal_spread: float = Field(0.2, gt=0.0, description="max eigenvalue ratio of a usable line fit")
    min_points: int = Field(20, ge=4)
    converged_translation: float = Field(1e-4, gt=0.0)
    converged_rotation: float = Field(1e-5, gt=0.0)
    range_sigma: float = Field(0.02, gt=0.0, description="point-to-line noise (m) that weighs a prior")
    min_sigma_translation: float = Field(0.002, ge=0.0, description="floor of a match's sigma (m): the "
                                         "Hessian ignores the correlation of neighbouring beams' errors")
    min_sigma_rotation: float = Field(math.radians(0.1), ge=0.0)


class KeyframeConfig(_Config):
    """A scan becomes a keyframe after this much travel or rotation since the last one; the local map that
    odometry matches against holds the last ``local_map_keyframes`` keyframes."""

    distance: float = Field(0.25, gt=0.0)
    rotation: float = Field(math.radians(12.0), gt=0.0)
    local_map_keyframes: int = Field(6, ge=1)
    local_map_voxel: float = Field(0.03, gt=0.0)
    odometry_sigmas: tuple[float, float, float] = Field(
        (0.01, 0.005, math.radians(0.5)), description="wheel odometry error (m, m, rad) per scan, body frame")
    odometry_sigmas_per_metre: tuple[float, float, float] = Field((0.05, 0.02, math.radians(2.0)))
    use_odometry_prior: bool = True


class LoopClosureConfig(_Config):
    """Loop-closure search: candidates within the current estimate's uncertainty, a correlative
    branch-and-bound search against a submap of old keyframes, then PL-ICP."""

    enabled: bool = True
    search_every: int = Field(4, ge=1, description="search after every n-th keyframe")
    confirm_window: int = Field(12, ge=0, description="keyframes an unconfirmed closure waits for a second")
    confirm_translation: float = Field(0.15, gt=0.0, description="agreement (m) of two closures' corrections")
    confirm_rotation: float = Field(math.radians(1.5), gt=0.0)
    cooldown: int = Field(10, ge=0, description="keyframes without a search after a closure was posted")
    min_separation: int = Field(40, ge=1, description="keyframes between a candidate and the current one")
    max_candidates: int = Field(3, ge=1)
    search_radius: float = Field(3.0, gt=0.0, description="radius (m) beyond the 3-sigma position uncertainty")
    max_search_radius: float = Field(10.0, gt=0.0)
    window_xy: float = Field(1.5, gt=0.0, description="half-width (m) of the correlative search, at least")
    max_window_xy: float = Field(6.0, gt=0.0)
    window_theta: float = Field(math.radians(20.0), gt=0.0)
    max_window_theta: float = Field(math.radians(45.0), gt=0.0)
    submap_keyframes: int = Field(12, ge=1, description="keyframes either side of the candidate in its submap")
    submap_radius: float = Field(35.0, gt=0.0, description="submap points farther (m) from its keyframe are left out")
    resolution: float = Field(0.05, gt=0.0, description="finest grid cell (m) of the correlative search")
    levels: int = Field(5, ge=1, description="branch-and-bound depth: the coarsest cell is 2^(levels-1) cells")
    hit_sigma: float = Field(0.05, gt=0.0, description="blur (m) of the submap's hit likelihood")
    min_score: float = Field(0.6, gt=0.0, le=1.0, description="mean hit likelihood of a correlative match")
    min_inlier_fraction: float = Field(0.75, gt=0.0, le=1.0, description="of the refined PL-ICP match")
    max_residual_rms: float = Field(0.05, gt=0.0, description="of the refined match's point-to-line residuals")


class MapConfig(_Config):
    """The occupancy grid drawn from the optimised keyframes."""

    resolution: float = Field(0.05, gt=0.0)
    margin: float = Field(1.0, ge=0.0)
    max_cells: int = Field(25_000_000, gt=0)


class LaserConfig(_Config):
    """The whole 2D laser front-end."""

    scan: ScanConfig = ScanConfig()
    icp: ICPConfig = ICPConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    loops: LoopClosureConfig = LoopClosureConfig()
    loop_icp: ICPConfig = ICPConfig(trim_fraction=0.1, max_correspondence=0.3, min_correspondence=0.1)
    map: MapConfig = MapConfig()
    prior_sigmas: tuple[float, float, float] = (1e-3, 1e-3, 1e-4)
    max_batch: int = Field(20, ge=1, description="odometry factors per request")


class CloudRegistrationConfig(_Config):
    """3D registration with small_gicp (``GICP``, ``PLANE_ICP``, ``ICP`` or ``VGICP``)."""

    registration_type: str = Field("GICP", pattern="^(GICP|PLANE_ICP|ICP|VGICP)$")
    downsampling_resolution: float = Field(0.1, gt=0.0, description="voxel grid (m) applied to both clouds")
    voxel_resolution: float = Field(0.2, gt=0.0, description="VGICP's voxel size (m)")
    max_correspondence_distance: float = Field(1.0, gt=0.0)
    max_iterations: int = Field(50, ge=1)
    rotation_epsilon: float = Field(1e-5, gt=0.0, description="convergence (rad)")
    translation_epsilon: float = Field(1e-5, gt=0.0, description="convergence (m)")
    num_threads: int = Field(1, ge=1)
