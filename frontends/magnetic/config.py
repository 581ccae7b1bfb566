"""Parameters of the magnetic front-end: one pydantic model per component, nested in :class:`MagneticConfig`."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class StepConfig(BaseModel):
    """Step detection on the accelerometer magnitude and the Weinberg step length ``L = K·(a_max − a_min)^¼``."""

    lowpass_hz: float = Field(default=3.0, gt=0, description="Butterworth low-pass of |a| before peak picking.")
    min_peak_ms2: float = Field(default=0.8, gt=0, description="A step peak rises this far above g (m/s²).")
    min_prominence_ms2: float = Field(default=1.0, gt=0, description="Peak prominence of |a| (m/s²).")
    min_interval_s: float = Field(default=0.3, gt=0, description="Shortest time between two steps.")
    max_interval_s: float = Field(default=1.5, gt=0, description="A longer gap starts a new walking bout.")
    weinberg_k: float = Field(default=0.48, gt=0, description="Weinberg constant K (m / (m/s²)^¼); calibrate "
                              "per person and phone with :func:`frontends.magnetic.pdr.calibrate_weinberg`.")
    length_sigma_rel: float = Field(default=0.08, ge=0, description="Step length noise, fraction of the length.")
    length_sigma_m: float = Field(default=0.03, gt=0, description="Step length noise floor (m).")


class HeadingConfig(BaseModel):
    """Walking heading: the phone's forward (+y) axis in the gravity-aligned ENU frame."""

    source: Literal["ahrs", "gyro"] = Field(
        default="ahrs", description="ahrs: Android's rotation vector (absolute, magnetically referenced); gyro: "
        "yaw rate about gravity integrated, aligned with the AHRS heading over the first align_s seconds.")
    align_s: float = Field(default=4.0, gt=0, description="gyro: seconds of AHRS heading the start is aligned to.")
    sigma_rad_per_sqrt_m: float = Field(default=0.04, gt=0, description="Heading random walk per √metre walked.")
    step_sigma_rad: float = Field(default=0.03, gt=0, description="White noise of each step's direction (sway).")
    end_sigma_rad: float = Field(default=0.02, gt=0, description="Noise of a keyframe's heading reading.")


class KeyframeConfig(BaseModel):
    every_steps: int = Field(default=2, ge=1, description="A keyframe every this many steps ... (2: a match is "
                             "at most ~0.7 m from a keyframe; 4 gave closures 2.1-2.4 m apart by ground truth)")
    every_m: float = Field(default=1.5, gt=0, description="... or once this many metres were walked.")


class SignatureConfig(BaseModel):
    """Magnetic signatures resampled by distance walked."""

    spacing_m: float = Field(default=0.25, gt=0, description="Distance between signature samples (m).")
    channels: Literal["magnitude", "magnitude+components"] = Field(
        default="magnitude+components", description="|B| alone, or |B| with the horizontal and vertical "
        "components in the gravity-aligned frame (all three are invariant to walking direction).")


class MatcherConfig(BaseModel):
    """Subsequence DTW of the recent stretch against the map, pruned by pose uncertainty and LB_Keogh."""

    enabled: bool = Field(default=True, description="Search for loop closures (off: odometry and priors only).")

    query_m: float = Field(default=14.0, gt=0, description="Length of the recent stretch matched (m).")
    min_query_std_ut: float = Field(default=1.5, ge=0, description="A flatter stretch is not distinctive (µT).")
    self_exclusion_m: float = Field(default=20.0, ge=0, description="The robot's own last metres beyond the "
                                    "query are not matched (they overlap it).")
    length_ratios: tuple[float, ...] = Field(default=(0.88, 1.0, 1.12),
                                             description="Candidate lengths relative to the query (step length "
                                             "errors stretch signatures).")
    own_length_ratios: tuple[float, ...] = Field(default=(1.0,), description="The same against the robot's own "
                                                 "earlier path: one walk shares one step-length scale error, so "
                                                 "its passes differ only by the step-to-step noise DTW absorbs.")
    end_stride: int = Field(default=2, ge=1, description="Candidate ends every this many map samples.")
    band_fraction: float = Field(default=0.1, gt=0, le=1, description="Sakoe-Chiba band, fraction of the query.")
    gate_sigmas: float = Field(default=3.0, gt=0, description="Spatial gate: Mahalanobis radius of the query "
                               "and map keyframe positions.")
    max_keyframes: int = Field(default=48, ge=1, description="Of the gated map keyframes, only this many nearest "
                               "(Mahalanobis) give candidates: the budget that keeps a query's cost flat when "
                               "many walks pass the same place.")
    gate_margin_m: float = Field(default=2.0, ge=0, description="Added to the gate radius (corridor width).")
    max_rms_ut: float = Field(default=1.5, gt=0, description="Largest accepted DTW distance per sample (µT RMS).")
    max_ratio: float = Field(default=0.8, gt=0, le=1, description="Best / second-best DTW within one map "
                             "traversal (robot and direction), second best outside the best's neighbourhood.")
    max_closures_per_query: int = Field(default=3, ge=1, description="Best matches posted per query, each "
                                        "against a different map robot or direction.")
    max_heading_error_rad: float = Field(default=0.8, gt=0, description="Largest difference between a match's "
                                         "relative heading and the estimate's (rejects reversed readings).")
    sigma_along_m: float = Field(default=0.6, gt=0, description="Along-track sigma of a perfect match (m).")
    sigma_cross_m: float = Field(default=0.6, gt=0, description="Cross-track sigma (corridor width) (m).")
    sigma_yaw_rad: float = Field(default=0.15, gt=0, description="Relative heading sigma of a match (rad).")


class ManhattanConfig(BaseModel):
    """Heuristic drift elimination: heading priors toward the building's dominant corridor directions on the
    keyframes that end a straight stretch (:mod:`frontends.magnetic.manhattan`)."""

    enabled: bool = Field(default=False, description="Post the heading priors. Off unless asked for: they need "
                          "the building's grid, and a walk's own estimate (dominant_deg None) is bent by the very "
                          "disturbances they should remove (IPIN 2023 trial 03: fused error 13.9 m, 4.0 m with "
                          "a grid from the other trials' reference points).")
    dominant_deg: float | None = Field(default=None, ge=0, lt=90, description="The building's grid direction "
                                       "(deg CCW from East, mod 90), e.g. from a floor plan; None: estimated from "
                                       "the walk's own AHRS headings on its straight stretches.")
    window_steps: int = Field(default=6, ge=2, description="A keyframe ends a straight stretch when its last "
                              "this many steps ...")
    straight_tol_deg: float = Field(default=10.0, gt=0, description="... span less than this gyro heading (deg).")
    max_gap_s: float = Field(default=1.0, gt=0, description="... and follow each other within this (s).")
    max_offset_deg: float = Field(default=15.0, gt=0, le=45, description="Only a walking heading this near a "
                                  "grid direction is pulled to it (HDE's threshold; farther: a diagonal corridor).")
    sigma_deg: float = Field(default=6.0, gt=0, description="Heading prior sigma (deg): how straight corridors "
                             "are and how well the walker follows them.")


class AnchorConfig(BaseModel):
    """How a run is anchored: a prior at its first ``POSI`` point (the start alignment the metric assumes) with
    the AHRS heading, loose enough that loop closures rather than the prior place the rest of the run."""

    mode: Literal["posi", "origin"] = Field(default="posi", description="posi: the first reference point; "
                                            "origin: (0, 0) with the AHRS heading.")
    origin_lat_deg: float | None = Field(default=None, description="Local frame origin; None: the run's first "
                                         "POSI point (give it explicitly when several runs share a map).")
    origin_lon_deg: float | None = None
    sigma_xy_m: float = Field(default=0.3, gt=0, description="The walker starts on the reference point.")
    sigma_yaw_rad: float = Field(default=0.35, gt=0)


class MagneticConfig(BaseModel):
    """Everything the magnetic front-end needs, one model per component."""

    steps: StepConfig = StepConfig()
    heading: HeadingConfig = HeadingConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    signature: SignatureConfig = SignatureConfig()
    matcher: MatcherConfig = MatcherConfig()
    manhattan: ManhattanConfig = ManhattanConfig()
    anchor: AnchorConfig = AnchorConfig()
