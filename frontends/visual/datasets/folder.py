"""A plain folder of images (``1.jpg``, ``2.jpg``, ... or any names), ordered by the number in the name."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from frontends.base import FrontEndError
from frontends.visual.datasets.frames import Frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm")


def _order(path: Path) -> tuple[int, str]:
    digits = re.findall(r"\d+", path.stem)
    return (int(digits[-1]) if digits else -1, path.name)


@dataclass
class ImageFolder:
    """The images of ``root`` whose names match ``pattern`` (default ``*``), in numeric order; stamps are the
    frame numbers divided by ``rate_hz``."""

    root: Path
    pattern: str = "*"
    rate_hz: float = 1.0

    def __post_init__(self) -> None:
        paths = sorted((p for p in Path(self.root).glob(self.pattern)
                        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()), key=_order)
        if not paths:
            raise FrontEndError(f"no images ({', '.join(IMAGE_SUFFIXES)}) matching {self.pattern!r} in {self.root}")
        self.frames = [Frame(i, i / self.rate_hz, p) for i, p in enumerate(paths)]

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)
