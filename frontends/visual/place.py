"""Place recognition: a faiss binary (Hamming) index of keyframe ORB descriptors, voting for the keyframes
whose descriptors are nearest to a query's, and geometric verification of the best-voted candidates.

Verification is two-view geometry between the query and a candidate: the essential matrix when the camera is
known (calibrated), the fundamental matrix otherwise; a candidate survives with at least ``min_inliers`` inliers
making up ``min_inlier_ratio`` of the putative matches. Its score is the inlier count."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import faiss
import numpy as np

from frontends.base import FrontEndError
from frontends.visual.camera import PinholeCamera
from frontends.visual.config import MatchConfig, PlaceConfig
from frontends.visual.features import Features, match
from frontends.visual.twoview import TwoView, relative_pose

log = logging.getLogger(__name__)

ORB_BITS = 256


@dataclass(frozen=True)
class Candidate:
    """A keyframe voted for by a query: its id and the fraction of the query's descriptors voting for it."""

    keyframe: int
    votes: float


@dataclass(frozen=True)
class Verified:
    """A verified candidate: inliers, putative matches, their ratio, and (calibrated) the two-view pose
    ``T_candidate_query`` with unit translation."""

    keyframe: int
    votes: float
    inliers: int
    matches: int
    two_view: TwoView | None

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / max(self.matches, 1)


class PlaceIndex:
    """Keyframe ORB descriptors in one faiss binary index; :meth:`query` votes per keyframe."""

    def __init__(self, config: PlaceConfig | None = None) -> None:
        self.config = config or PlaceConfig()
        if self.config.index == "flat":
            self.index = faiss.IndexBinaryFlat(ORB_BITS)
        else:
            self.index = faiss.IndexBinaryHNSW(ORB_BITS, 16)
        self.owner = np.zeros(0, dtype=np.int64)
        self.features: dict[int, Features] = {}

    def __len__(self) -> int:
        return len(self.features)

    def _strongest(self, features: Features) -> np.ndarray:
        keep = np.argsort(-features.response, kind="stable")[: self.config.descriptors]
        return np.ascontiguousarray(features.descriptors[keep], dtype=np.uint8)

    def add(self, keyframe: int, features: Features) -> None:
        """Index ``keyframe``'s strongest descriptors; all of ``features`` are kept for verification."""
        if keyframe in self.features:
            raise FrontEndError(f"keyframe {keyframe} is already in the place index")
        self.features[keyframe] = features
        if len(features):
            descriptors = self._strongest(features)
            self.index.add(descriptors)
            self.owner = np.concatenate([self.owner, np.full(len(descriptors), keyframe, dtype=np.int64)])

    def query(self, features: Features, exclude: set[int] | frozenset = frozenset()) -> list[Candidate]:
        """The ``candidates`` keyframes (not in ``exclude``) with most votes: each query descriptor votes once
        for every keyframe among its ``neighbours`` nearest descriptors within ``max_hamming`` bits."""
        c = self.config
        if not len(features) or self.index.ntotal == 0:
            return []
        k = min(c.neighbours, self.index.ntotal)
        descriptors = self._strongest(features)
        distances, rows = self.index.search(descriptors, k)
        ok = (rows >= 0) & (distances <= c.max_hamming)
        voter = np.repeat(np.arange(len(descriptors)), k).reshape(rows.shape)[ok]
        owners = self.owner[rows[ok]]
        pairs = np.unique(np.column_stack([voter, owners]), axis=0) if len(owners) else np.zeros((0, 2), int)
        keyframes, votes = np.unique(pairs[:, 1], return_counts=True)
        ranked = sorted(((int(kf), v / len(descriptors)) for kf, v in zip(keyframes, votes, strict=True)
                         if int(kf) not in exclude), key=lambda kv: -kv[1])
        return [Candidate(kf, float(v)) for kf, v in ranked[: c.candidates]]


def verify(query: Features, candidate: Features, config: PlaceConfig, matching: MatchConfig,
           camera: PinholeCamera | None = None) -> tuple[int, int, TwoView | None]:
    """``(inliers, matches, two_view)`` of the two-view geometry from ``candidate`` to ``query``."""
    pairs = match(candidate.descriptors, query.descriptors, matching)
    if len(pairs) < 8:
        return 0, len(pairs), None
    if camera is not None:
        x1 = camera.normalised(candidate.uv[pairs[:, 0]])
        x2 = camera.normalised(query.uv[pairs[:, 1]])
        try:
            view = relative_pose(x1, x2, camera, "opencv", config.threshold_px, 0.999, 8, refine=False)
            if view.inliers.sum() >= config.min_inliers:  # refine only what may be posted: a fifth of the cost
                view = relative_pose(x1, x2, camera, "opencv", config.threshold_px, 0.999, 8, refine=True)
        except FrontEndError:
            return 0, len(pairs), None
        return int(view.inliers.sum()), len(pairs), view
    try:
        F, mask = cv2.findFundamentalMat(candidate.uv[pairs[:, 0]], query.uv[pairs[:, 1]], cv2.USAC_MAGSAC,
                                         config.threshold_px, 0.999)
    except cv2.error:  # USAC asserts instead of returning nothing on degenerate samples
        return 0, len(pairs), None
    if F is None or mask is None:
        return 0, len(pairs), None
    return int(mask.sum()), len(pairs), None


class PlaceRecognizer:
    """Index keyframes with :meth:`add`; :meth:`detect` proposes verified loop-closure candidates."""

    def __init__(self, config: PlaceConfig | None = None, matching: MatchConfig | None = None,
                 camera: PinholeCamera | None = None) -> None:
        self.config = config or PlaceConfig()
        self.matching = (matching or MatchConfig()).model_copy(update={"ratio": self.config.ratio})
        self.camera = camera
        self.index = PlaceIndex(self.config)

    def add(self, keyframe: int, features: Features) -> None:
        self.index.add(keyframe, features)

    def candidates(self, features: Features, exclude: set[int] | frozenset = frozenset()) -> list[Verified]:
        """Every voted candidate with its verification outcome (verified or not), best-voted first."""
        out = []
        for cand in self.index.query(features, exclude):
            inliers, n, view = verify(features, self.index.features[cand.keyframe], self.config, self.matching,
                                      self.camera)
            out.append(Verified(cand.keyframe, cand.votes, inliers, n, view))
        return out

    def accepted(self, verified: Verified) -> bool:
        return (verified.inliers >= self.config.min_inliers
                and verified.inlier_ratio >= self.config.min_inlier_ratio)

    def detect(self, features: Features, exclude: set[int] | frozenset = frozenset()) -> list[Verified]:
        """The candidates that pass verification, most inliers first."""
        found = [v for v in self.candidates(features, exclude) if self.accepted(v)]
        return sorted(found, key=lambda v: -v.inliers)
