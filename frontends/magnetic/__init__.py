"""Magnetic-signature front-end: pedestrian dead reckoning and DTW loop closures on GetSensorData logs.

Modules: ``reader`` (the log format), ``groundtruth`` (POSI points to local metres), ``pdr`` (steps, heading,
keyframe odometry and its covariance), ``signature`` (field resampled by distance), ``matching`` (gated,
LB_Keogh-pruned subsequence DTW), ``frontend`` (the plug-in), ``config``.
"""

from frontends.magnetic.config import MagneticConfig
from frontends.magnetic.frontend import MagneticFrontEnd
from frontends.magnetic.matching import SignatureMap

__all__ = ["MagneticConfig", "MagneticFrontEnd", "SignatureMap"]
