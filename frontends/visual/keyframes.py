"""When a frame becomes a keyframe: enough parallax, too few of the keyframe's features left, or too long."""

from __future__ import annotations

import numpy as np

from frontends.visual.config import KeyframeConfig


def median_parallax_px(uv_keyframe: np.ndarray, uv_frame: np.ndarray) -> float:
    """Median displacement (pixels) of matched features between the keyframe and the frame."""
    if len(uv_keyframe) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(uv_frame - uv_keyframe, axis=1)))


def is_keyframe(parallax_px: float, tracked_ratio: float, frames_since: int, config: KeyframeConfig) -> bool:
    """The keyframe decision for a frame ``frames_since`` frames after the last keyframe."""
    return (parallax_px >= config.min_parallax_px or tracked_ratio < config.min_tracked_ratio
            or frames_since >= config.max_gap_frames)
