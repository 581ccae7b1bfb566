"""ORB features (OpenCV) spread over the image by grid bucketing, and Hamming matching between two sets."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from frontends.visual.config import MatchConfig, OrbConfig


@dataclass(frozen=True)
class Features:
    """``uv``: (N, 2) keypoint pixels (as detected, distorted); ``descriptors``: (N, 32) uint8 ORB;
    ``octave``: (N,) pyramid level; ``response``: (N,) FAST/Harris score."""

    uv: np.ndarray
    descriptors: np.ndarray
    octave: np.ndarray
    response: np.ndarray

    def __len__(self) -> int:
        return len(self.uv)

    def subset(self, index: np.ndarray) -> Features:
        return Features(self.uv[index], self.descriptors[index], self.octave[index], self.response[index])

    @staticmethod
    def empty() -> Features:
        return Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0, int), np.zeros(0))


class OrbExtractor:
    """ORB keypoints and descriptors; with a grid, the strongest per cell so that no region dominates
    (ORB-SLAM spreads its features for the same reason: clustered features condition poses badly)."""

    def __init__(self, config: OrbConfig | None = None) -> None:
        self.config = config or OrbConfig()
        c = self.config
        bucketed = c.grid_cols * c.grid_rows > 1
        n_detect = int(c.n_features * c.oversample) if bucketed else c.n_features
        self.orb = cv2.ORB_create(nfeatures=n_detect, scaleFactor=c.scale_factor, nlevels=c.n_levels,
                                  fastThreshold=c.fast_threshold, edgeThreshold=19, patchSize=19)

    def __call__(self, image: np.ndarray) -> Features:
        keypoints = self.orb.detect(image, None)
        if not keypoints:
            return Features.empty()
        keypoints = self._bucket(keypoints, image.shape)
        keypoints, descriptors = self.orb.compute(image, keypoints)
        if descriptors is None or not keypoints:
            return Features.empty()
        uv = np.array([k.pt for k in keypoints], dtype=np.float64)
        octave = np.array([k.octave for k in keypoints], dtype=int)
        response = np.array([k.response for k in keypoints], dtype=np.float64)
        return Features(uv, descriptors, octave, response)

    def _bucket(self, keypoints: tuple, shape: tuple[int, ...]) -> list:
        c = self.config
        if c.grid_cols * c.grid_rows == 1 or len(keypoints) <= c.n_features:
            return list(keypoints)
        h, w = shape[:2]
        uv = np.array([k.pt for k in keypoints])
        response = np.array([k.response for k in keypoints])
        cell = (np.minimum((uv[:, 1] * c.grid_rows / h).astype(int), c.grid_rows - 1) * c.grid_cols
                + np.minimum((uv[:, 0] * c.grid_cols / w).astype(int), c.grid_cols - 1))
        # Rank within each cell by response, then take ranks round-robin over cells until n_features are kept.
        order = np.lexsort((-response, cell))
        sorted_cells = cell[order]
        starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank = np.arange(len(order)) - starts
        chosen = order[np.lexsort((-response[order], rank))][: c.n_features]
        return [keypoints[i] for i in chosen]


def unique_train(pairs: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """``pairs`` (K, 2) keeping, for each train index (column 1), only its closest query."""
    if len(pairs) == 0:
        return pairs
    order = np.lexsort((distance, pairs[:, 1]))
    pairs = pairs[order]
    first = np.r_[True, pairs[1:, 1] != pairs[:-1, 1]]
    return pairs[first]


def match(a: np.ndarray, b: np.ndarray, config: MatchConfig | None = None, mutual: bool = True) -> np.ndarray:
    """Matches (K, 2) of indices into descriptor sets ``a`` (N, 32) and ``b`` (M, 32): nearest neighbours
    within ``max_hamming`` bits passing the ratio test, one per feature of ``b`` (the closest), and, with
    ``mutual``, also each other's nearest. The mutual check costs a second search (about a quarter more time)
    but without it KITTI sequence_2 had a frame with a 57 degree translation-direction error."""
    config = config or MatchConfig()
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=int)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = matcher.knnMatch(a, b, k=2)
    kept = [(m[0].queryIdx, m[0].trainIdx, m[0].distance) for m in knn
            if len(m) == 2 and m[0].distance <= config.max_hamming
            and m[0].distance < config.ratio * m[1].distance]
    if not kept:
        return np.zeros((0, 2), dtype=int)
    table = np.asarray(kept)
    pairs = unique_train(table[:, :2].astype(int), table[:, 2])
    if mutual:
        back = matcher.match(b[pairs[:, 1]], a)
        back_idx = np.array([m.trainIdx for m in back], dtype=int)
        pairs = pairs[back_idx == pairs[:, 0]]
    return pairs
