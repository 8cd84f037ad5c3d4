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
    """Turns a BGR uint8 image into ``Features``; ONNX (``local_onnx``) and OpenCV (``opencv``) backends."""
    name: str                    # the backend's name as a map header records it
    sha256: str | None           # of the ONNX file (None: a classical backend, no model)
    dim: int                     # descriptor length (bytes for binary descriptors)
    preprocessing: dict | None   # settings a map header records beside the sha256 (None: in the model)

    def __call__(self, color_bgr: np.ndarray) -> Features: ...

    def describe(self) -> dict:
        """``{"name", "sha256", "precision"}``: what a map records of it and checks on load."""
        ...


class GlobalDescriptor(Protocol):
    """Turns a colour (``kind`` global-rgb) or depth (global-depth) image into an L2-normalised
    ``(dim,)`` float32 vector; ONNX NetVLAD (``global_onnx``) and classical thumbnails (``thumbnail``)."""
    name: str
    kind: str                    # global-rgb | global-depth
    sha256: str                  # of the ONNX file, or of a classical descriptor's settings
    dim: int
    preprocessing: dict | None

    def __call__(self, image: np.ndarray) -> np.ndarray: ...

    def describe(self) -> dict:
        """``{"name", "kind", "dim", "sha256", "precision"}``: what a map records of it."""
        ...
