"""The 2D laser front-end (CARMEN logs → PL-ICP odometry, correlative loop closures, occupancy map) and 3D
point-cloud registration with small_gicp."""

from frontends.laser.clouds import CloudFrontEnd
from frontends.laser.pipeline import LaserFrontEnd, LaserRun

__all__ = ["CloudFrontEnd", "LaserFrontEnd", "LaserRun"]
