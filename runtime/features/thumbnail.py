"""The classical baseline global descriptors named ``thumbnail``: no network, a few microseconds a frame.

RGB: the gray image reduced by area averaging to a small thumbnail, blurred, made zero-mean and
L2-normalised, so that a global brightness or contrast change leaves it unchanged (sensor noise
averages out under the reduction). Depth: the valid-aware average of depth over the same cells,
in log depth, made zero-mean and L2-normalised (invalid cells take the mean). Both expose the
``GlobalDescriptor`` protocol (features.base): ``__call__(image) -> (D,) float32``, ``.dim``,
``.sha256`` (of the settings, so that a map records exactly which descriptor built it), ``.kind``
and ``.name``.
"""
from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np

THUMB_W, THUMB_H = 32, 24


def _settings_sha(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _gray_thumbnail(color_bgr: np.ndarray, width: int = THUMB_W, height: int = THUMB_H) -> np.ndarray:
    """Area-averaged float32 gray thumbnail (0-255 scale) of a BGR or gray uint8 image."""
    img = np.asarray(color_bgr)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return cv2.resize(img.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)


def _depth_thumbnail(depth_m: np.ndarray, width: int = THUMB_W, height: int = THUMB_H) -> tuple[np.ndarray, np.ndarray]:
    """Valid-aware mean depth per cell (0 where a cell holds no valid pixel) and each cell's valid share."""
    d = np.asarray(depth_m, dtype=np.float32)
    valid = (d > 0).astype(np.float32)
    s = cv2.resize(d * valid, (width, height), interpolation=cv2.INTER_AREA)
    w = cv2.resize(valid, (width, height), interpolation=cv2.INTER_AREA)
    mean = np.where(w > 1e-3, s / np.maximum(w, 1e-6), 0.0).astype(np.float32)
    return mean, w


def _unit(v: np.ndarray) -> np.ndarray:
    v = v.astype(np.float32).ravel()
    v = v - v.mean()
    n = float(np.linalg.norm(v))
    if n < 1e-9:  # a flat image carries no information: a fixed unit vector, equally far from all
        out = np.zeros_like(v)
        out[0] = 1.0
        return out
    return v / n


class _Thumbnail:
    """The ``GlobalDescriptor`` protocol's record of a classical descriptor: its settings."""
    settings: dict

    @property
    def preprocessing(self) -> dict:
        return self.settings

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "dim": int(self.dim), "sha256": self.sha256, "precision": None}


class ThumbnailRGB(_Thumbnail):
    """Zero-mean, unit-norm blurred gray thumbnail."""
    kind = "global-rgb"
    name = "thumbnail-rgb"

    def __init__(self, width: int = THUMB_W, height: int = THUMB_H, blur_sigma: float = 1.0):
        self.width, self.height, self.blur_sigma = int(width), int(height), float(blur_sigma)
        self.settings = {"type": "thumbnail", "kind": self.kind, "version": 1, "width": self.width,
                         "height": self.height, "blur_sigma": self.blur_sigma}
        self.sha256 = _settings_sha(self.settings)
        self.dim = self.width * self.height

    def __call__(self, color_bgr: np.ndarray) -> np.ndarray:
        t = _gray_thumbnail(color_bgr, self.width, self.height)
        if self.blur_sigma > 0:
            t = cv2.GaussianBlur(t, (0, 0), self.blur_sigma)
        return _unit(t)


class ThumbnailDepth(_Thumbnail):
    """Zero-mean, unit-norm log-depth thumbnail; cells without valid depth take the mean."""
    kind = "global-depth"
    name = "thumbnail-depth"

    def __init__(self, width: int = THUMB_W, height: int = THUMB_H):
        self.width, self.height = int(width), int(height)
        self.settings = {"type": "thumbnail", "kind": self.kind, "version": 1, "width": self.width,
                         "height": self.height, "transform": "log"}
        self.sha256 = _settings_sha(self.settings)
        self.dim = self.width * self.height

    def __call__(self, depth_m: np.ndarray) -> np.ndarray:
        mean, w = _depth_thumbnail(depth_m, self.width, self.height)
        ok = w > 0.25
        if not ok.any():
            return _unit(np.zeros(self.dim, np.float32))
        logd = np.log(np.maximum(mean, 1e-3))
        logd[~ok] = logd[ok].mean()
        return _unit(logd)
