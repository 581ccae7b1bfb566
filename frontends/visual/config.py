"""Parameters of the visual front-end, one pydantic model per component (pixels, metres, degrees as named)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Estimator = Literal["opencv", "pycolmap"]


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OrbConfig(_Config):
    """ORB extraction (OpenCV's ``ORB_create``) with grid bucketing so features cover the whole image."""

    n_features: int = Field(1500, ge=50, le=20000, description="features kept per image")
    scale_factor: float = Field(1.2, gt=1.0, le=2.0)
    n_levels: int = Field(8, ge=1, le=16)
    fast_threshold: int = Field(12, ge=1, le=100)
    grid_cols: int = Field(8, ge=1, le=64, description="bucketing grid; 1x1 keeps OpenCV's own selection")
    grid_rows: int = Field(4, ge=1, le=64)
    oversample: float = Field(2.0, ge=1.0, le=5.0, description="detect this many times n_features before bucketing")


class MatchConfig(_Config):
    """Descriptor matching between two images."""

    max_hamming: int = Field(64, ge=1, le=256, description="largest accepted Hamming distance (bits)")
    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe's ratio test on the two nearest neighbours")


class KeyframeConfig(_Config):
    """A frame becomes a keyframe when the median parallax to the last keyframe exceeds ``min_parallax_px`` or
    the fraction of the keyframe's features still tracked drops below ``min_tracked_ratio``."""

    min_parallax_px: float = Field(20.0, ge=0.0, description="median feature displacement (pixels)")
    min_tracked_ratio: float = Field(0.3, ge=0.0, le=1.0)
    max_gap_frames: int = Field(30, ge=1, description="a keyframe at least this often")


class MonoConfig(_Config):
    """Monocular two-view odometry (essential matrix, robust, + a constant-velocity tie-break). pycolmap's
    LO-RANSAC is the default: on both KITTI snippets its median per-frame rotation and direction errors are
    below OpenCV USAC MAGSAC's at the same speed (``benchmarks/visual.py``)."""

    estimator: Estimator = "pycolmap"
    threshold_px: float = Field(1.0, gt=0.0, description="RANSAC inlier threshold (pixels)")
    confidence: float = Field(0.999, gt=0.5, lt=1.0)
    min_inliers: int = Field(30, ge=8)
    refine: bool = Field(True, description="Gauss-Newton on the Sampson error of the inliers")
    scale_sigma_ratio: float = Field(0.02, gt=0.0, description="1-sigma of a user-given scale, as a fraction")
    free_scale_sigma_m: float = Field(1.0e3, gt=0.0, description="sigma along the translation when the scale "
                                                                 "is unobservable (metres)")


class StereoConfig(_Config):
    """Stereo odometry: left-right matching on rectified rows, triangulation, PnP against the keyframe's map.
    pycolmap's LO-RANSAC PnP is the default: less drift and faster than OpenCV's USAC here
    (``benchmarks/visual.py``)."""

    estimator: Estimator = "pycolmap"
    max_row_error_px: float = Field(1.5, gt=0.0, description="rectified row difference of a stereo match")
    min_disparity_px: float = Field(1.0, gt=0.0)
    max_depth_m: float = Field(40.0, gt=0.0)
    pnp_threshold_px: float = Field(2.0, gt=0.0)
    pnp_confidence: float = Field(0.999, gt=0.5, lt=1.0)
    min_inliers: int = Field(20, ge=6)


class PlaceConfig(_Config):
    """Place recognition: a faiss binary (Hamming) index of keyframe ORB descriptors, voting, verification."""

    index: Literal["flat", "hnsw"] = "flat"
    descriptors: int = Field(400, ge=10, le=20000, description="strongest descriptors per keyframe indexed and "
                                                               "queried (the index cost grows with their square)")
    neighbours: int = Field(8, ge=1, le=64, description="index neighbours per query descriptor")
    max_hamming: int = Field(50, ge=1, le=256)
    candidates: int = Field(8, ge=1, le=100, description="top-voted images verified per query")
    exclude_recent: int = Field(10, ge=0, description="never propose the last N keyframes (as RTAB-Map's "
                                                      "short-term memory, 10 by default there too)")
    ratio: float = Field(0.7, gt=0.0, le=1.0, description="ratio test of the verification matches (stricter "
                                                          "than odometry's: revisits are not tracked)")
    min_inliers: int = Field(25, ge=8, description="inliers of the verifying two-view geometry")
    min_inlier_ratio: float = Field(0.25, ge=0.0, le=1.0)
    threshold_px: float = Field(2.0, gt=0.0, description="verification RANSAC threshold (pixels)")


class VisualConfig(_Config):
    """Everything the visual front-end needs; ``scale`` says where monocular scale comes from:
    ``"ground_truth"`` (the sequence's ``poses.txt``, a user-given odometry source) or ``"free"``."""

    orb: OrbConfig = OrbConfig()
    match: MatchConfig = MatchConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    mono: MonoConfig = MonoConfig()
    stereo: StereoConfig = StereoConfig()
    place: PlaceConfig = PlaceConfig()
    mode: Literal["auto", "mono", "stereo"] = "auto"
    scale: Literal["ground_truth", "free"] = "ground_truth"
    loop_closures: bool = True
    prior_sigma: float = Field(1e-3, gt=0.0, description="sigma of the anchoring prior (rad and m)")
