"""Local features: the one data type every extractor returns, and the extractor interface.

Backends (ONNX XFeat/SuperPoint, OpenCV SIFT/ASIFT/ORB) live in their own modules and all return
``Features``; matching and pose code only ever sees this type.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Features:
    keypoints: np.ndarray     # (N, 2) float32 sub-pixel (u, v) in the original image's pixels
    descriptors: np.ndarray   # (N, D) float32 L2-normalised, or uint8 packed bits for binary descriptors
    scores: np.ndarray        # (N,) float32, higher is better

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def binary(self) -> bool:
        return self.descriptors.dtype == np.uint8

    def subset(self, mask_or_idx) -> "Features":
        return Features(self.keypoints[mask_or_idx], self.descriptors[mask_or_idx], self.scores[mask_or_idx])

    @classmethod
    def empty(cls, dim: int, binary: bool = False) -> "Features":
        dt = np.uint8 if binary else np.float32
        return cls(np.zeros((0, 2), np.float32), np.zeros((0, dim), dt), np.zeros(0, np.float32))


class LocalExtractor(Protocol):
    """Anything that turns a BGR uint8 image into Features."""
    name: str

    def __call__(self, color_bgr: np.ndarray) -> Features: ...
