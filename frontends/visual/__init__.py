"""ORB visual front-end: camera models and readers (EuRoC, KITTI), monocular and stereo visual odometry with
covariances from the estimators' Jacobians, and place recognition (faiss binary index + geometric verification).

Layout: ``camera`` (pinhole + radial-tangential, stereo rectification), ``datasets/`` (one reader per format),
``sequence`` (which layout a folder is), ``features`` (ORB, matching), ``twoview`` / ``pnp`` (OpenCV or pycolmap
robust estimators via ``robust``, refinement), ``covariance`` (Jacobian covariances), ``odometry`` (per-frame
result, scale sources), ``mono`` / ``stereo`` (odometry), ``keyframes``, ``place`` (recognition), ``pipeline``
(the stream), ``frontend`` (the plug-in that posts factors), ``config`` (pydantic parameters)."""

from frontends.visual.config import VisualConfig
from frontends.visual.frontend import VisualFrontEnd

__all__ = ["VisualConfig", "VisualFrontEnd"]
