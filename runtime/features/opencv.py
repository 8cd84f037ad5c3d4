"""Classical local features through OpenCV: SIFT (as RootSIFT), ASIFT and ORB, as ``Features``.

``make_opencv_extractor(name, max_features)`` returns a ``LocalExtractor``:

- ``sift``: ``cv2.SIFT_create``; descriptors turned into RootSIFT (L1-normalise, square root), which
  are unit-L2 by construction, so a dot product is the Hellinger kernel of the original histograms.
  RootSIFT is the usual cheap win over L2-SIFT for matching (Arandjelovic & Zisserman 2012); on these
  frames the difference is measured in docs/pose.md.
- ``asift``: ``cv2.AffineFeature`` around SIFT (simulated tilts and rotations), RootSIFT descriptors;
  the keypoints of all simulated views are pooled and the strongest ``max_features`` are kept.
- ``orb``: ``cv2.ORB_create``; binary 256-bit descriptors as 32 uint8 bytes (Hamming matching).

``normalize`` (default on) stretches the grey image's intensity between its 1st and 99.5th
percentiles before detection: a dark frame then has the contrast SIFT's threshold expects, while a
well-lit frame is left almost unchanged. Keypoints are in the input image's pixels, scores are the
detector responses.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..core.errors import InputError
from .base import Features

NAMES = ("sift", "asift", "orb")


def _to_gray(color_bgr: np.ndarray) -> np.ndarray:
    img = np.asarray(color_bgr)
    if img.ndim == 2:
        return img
    if img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
        raise InputError(f"expected an HxWx3 uint8 BGR image, got shape {img.shape} dtype {img.dtype}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)


def stretch_contrast(gray: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.5,
                     max_gain: float = 12.0) -> np.ndarray:
    """Linear stretch of a uint8 grey image so its [lo_pct, hi_pct] percentiles span [0, 255].

    The gain is capped at ``max_gain`` so that an image of pure sensor noise is not blown up into
    structure-free speckle of full contrast (it stays noise either way, but fewer spurious keypoints).
    """
    hist = np.bincount(gray.ravel(), minlength=256).cumsum()
    n = hist[-1]
    lo = int(np.searchsorted(hist, n * lo_pct / 100.0))
    hi = int(np.searchsorted(hist, n * hi_pct / 100.0))
    span = max(hi - lo, 1)
    gain = min(255.0 / span, max_gain)
    if gain <= 1.05 and lo < 8:
        return gray
    lut = np.clip((np.arange(256, dtype=np.float32) - lo) * gain, 0, 255).astype(np.uint8)
    return cv2.LUT(gray, lut)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise each SIFT histogram and take the square root (unit L2 norm)."""
    d = np.maximum(np.asarray(desc, dtype=np.float32), 0.0)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d, dtype=np.float32)


def l2_normalize(desc: np.ndarray) -> np.ndarray:
    d = np.asarray(desc, dtype=np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


@dataclass
class OpenCVExtractor:
    """A ``LocalExtractor`` around an OpenCV Feature2D."""
    name: str
    max_features: int = 2048
    normalize: bool = True
    root: bool = True                     # RootSIFT for sift/asift (ignored for orb)
    contrast_threshold: float = 0.02      # SIFT's (OpenCV default 0.04): more keypoints on plain surfaces
    _detector: object = field(default=None, init=False, repr=False)
    # LocalExtractor: no model behind it, nothing beyond the name to record
    sha256 = None
    preprocessing = None

    def describe(self) -> dict:
        return {"name": self.name, "sha256": None, "precision": None}

    def __post_init__(self):
        if self.name not in NAMES:
            raise InputError(f"unknown OpenCV feature {self.name!r}: choose one of {', '.join(NAMES)}")
        if int(self.max_features) <= 0:
            raise InputError(f"max_features must be positive, got {self.max_features}")
        if self.name == "sift":
            self._detector = cv2.SIFT_create(nfeatures=int(self.max_features),
                                             contrastThreshold=self.contrast_threshold)
        elif self.name == "asift":
            # Fewer simulated tilts than the paper's 5 (2 tilt levels, 144 deg rotation steps):
            # the full set costs seconds per 640x480 frame on a small CPU.
            backend = cv2.SIFT_create(nfeatures=max(int(self.max_features) // 4, 256),
                                      contrastThreshold=self.contrast_threshold)
            self._detector = cv2.AffineFeature.create(backend, maxTilt=2, minTilt=0,
                                                      tiltStep=1.4142135623730951, rotateStepBase=72)
        else:
            self._detector = cv2.ORB_create(nfeatures=int(self.max_features), scaleFactor=1.2,
                                            nlevels=8, fastThreshold=10)

    @property
    def binary(self) -> bool:
        return self.name == "orb"

    @property
    def dim(self) -> int:
        return 32 if self.binary else 128

    def __call__(self, color_bgr: np.ndarray) -> Features:
        gray = _to_gray(color_bgr)
        if self.normalize:
            gray = stretch_contrast(gray)
        kps, desc = self._detector.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            return Features.empty(self.dim, binary=self.binary)
        uv = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        scores = np.array([k.response for k in kps], dtype=np.float32)
        h, w = gray.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
        if not inside.all():            # ASIFT maps some keypoints of warped views past the border
            uv, scores, desc = uv[inside], scores[inside], desc[inside]
        if len(kps) > self.max_features:
            keep = np.argsort(-scores, kind="stable")[: self.max_features]
            uv, scores, desc = uv[keep], scores[keep], desc[keep]
        if self.binary:
            desc = np.ascontiguousarray(desc, dtype=np.uint8)
        else:
            desc = root_sift(desc) if self.root else l2_normalize(desc)
        return Features(uv, desc, scores)


def make_opencv_extractor(name: str, max_features: int = 2048, **options) -> OpenCVExtractor:
    """An OpenCV ``LocalExtractor`` by name: ``sift``, ``asift`` or ``orb`` (see the module doc)."""
    return OpenCVExtractor(str(name).lower(), int(max_features), **options)
