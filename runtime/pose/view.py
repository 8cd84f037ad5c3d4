"""A retrieved keyframe as the pose stage sees it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.camera import Intrinsics
from ..features.base import Features


@dataclass
class KeyframeView:
    """What the pose stage needs of one retrieved keyframe."""
    name: str
    T_wc: np.ndarray                     # 4x4 camera-to-world
    features: Features                   # local features in the keyframe's image
    points_w: np.ndarray                 # (N, 3) world-frame 3D point of each keypoint
    valid: np.ndarray                    # (N,) bool: the keypoint had valid depth
    depth: np.ndarray | None = None      # small depth image (metres, 0 = invalid), e.g. 160x120
    depth_intrinsics: Intrinsics | None = None   # intrinsics of ``depth`` at its resolution
    cache: dict = field(default_factory=dict, repr=False, compare=False)   # ICP target, computed once

    def with_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(indices, descriptors) of the keypoints that have a 3D point, computed once."""
        hit = self.cache.get("with_points")
        if hit is None:
            idx = np.flatnonzero(np.asarray(self.valid, bool))
            d = self.features.descriptors
            hit = self.cache["with_points"] = (idx, np.ascontiguousarray(d[idx] if len(idx) < len(d) else d))
        return hit

    def __post_init__(self):
        n = len(self.features)
        if np.shape(self.points_w) != (n, 3) or np.shape(self.valid) != (n,):
            raise ValueError(f"keyframe {self.name}: {n} keypoints but points_w {np.shape(self.points_w)} "
                             f"and valid {np.shape(self.valid)}")
        if self.depth is not None:
            if self.depth_intrinsics is None:
                raise ValueError(f"keyframe {self.name}: a depth image needs its depth_intrinsics")
            if np.shape(self.depth) != (self.depth_intrinsics.height, self.depth_intrinsics.width):
                raise ValueError(f"keyframe {self.name}: depth is {np.shape(self.depth)[::-1]}, its intrinsics say "
                                 f"{self.depth_intrinsics.width}x{self.depth_intrinsics.height}")


def keyframe_view(rmap, k: int, small_intrinsics=None):
    """Keyframe k of a map as the pose stage's ``KeyframeView`` (features, world points, small depth)."""
    pts, valid = rmap.points(k)
    return KeyframeView(str(rmap.names[k]), np.array(rmap.T_wc[k], dtype=np.float64), rmap.features(k),
                        pts.astype(np.float64), valid.astype(bool), rmap.depth_m(k),
                        small_intrinsics or rmap.small_intrinsics)
