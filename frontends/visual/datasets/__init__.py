"""Readers of image datasets, one module per layout: EuRoC ``mav0/cam*``, KITTI-style ``image_*/``, plain folders.

Each reader yields :class:`frontends.visual.datasets.frames.Frame` objects in time order and, where the layout has
them, ground-truth poses ``T_world_body``.
"""

from frontends.visual.datasets.euroc import EurocStereo, read_euroc_camera
from frontends.visual.datasets.folder import ImageFolder
from frontends.visual.datasets.frames import Frame, load_grey
from frontends.visual.datasets.kitti import KittiSequence, read_kitti_calib, read_kitti_poses

__all__ = ["EurocStereo", "Frame", "ImageFolder", "KittiSequence", "load_grey", "read_euroc_camera",
           "read_kitti_calib", "read_kitti_poses"]
