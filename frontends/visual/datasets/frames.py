"""What every reader yields: one (mono or stereo) frame with its time stamp, images loaded on demand."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from frontends.base import FrontEndError


def load_grey(path: Path) -> np.ndarray:
    """An 8-bit grey image (H, W); raises FrontEndError naming the file if it cannot be read."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FrontEndError(f"cannot read image {path} (expected a PNG/JPEG file)")
    return image


@dataclass(frozen=True)
class Frame:
    """Frame ``index`` at ``stamp_s`` (seconds): the left (or only) image and, for stereo, the right one."""

    index: int
    stamp_s: float
    left_path: Path
    right_path: Path | None = None

    def left(self) -> np.ndarray:
        return load_grey(self.left_path)

    def right(self) -> np.ndarray:
        if self.right_path is None:
            raise FrontEndError(f"frame {self.index} has no right image (a monocular dataset)")
        return load_grey(self.right_path)
