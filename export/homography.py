"""Random homographies and photometric changes for the SuperPoint stages.

``sample_homography(rng, h, w)`` maps pixel coordinates of an image to those of its warp. It is
drawn as the paper does (a centred patch, scaled, rotated, translated and with perspective
jitter of its corners, kept inside the image) and then stretched onto the whole frame: the warped
image shows a quadrilateral of the source, with no border outside it, so that every pixel of the
warp has a source. ``photometric(rng, gray)``: brightness, contrast, Gaussian noise, speckle,
a shade and motion blur (``motion_blur``, streaks up to ``max_blur`` pixels), each drawn per image.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class HomographyConfig:
    patch: tuple[float, float] = (0.75, 0.95)   # side of the source patch / image side
    max_angle_deg: float = 30.0
    scale: tuple[float, float] = (0.8, 1.2)
    perspective: float = 0.12                   # corner jitter, share of the patch side
    identity_share: float = 0.0                 # draws that return the identity


def sample_homography(rng: np.random.Generator, h: int, w: int,
                      conf: HomographyConfig = HomographyConfig()) -> np.ndarray:
    """3x3 float64 H with x_warp ~ H x_source; the source quadrilateral lies inside the image."""
    if rng.uniform() < conf.identity_share:
        return np.eye(3)
    full = np.float64([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    for _ in range(50):
        r = rng.uniform(*conf.patch)
        c = np.array([(w - 1) / 2, (h - 1) / 2])
        quad = c + (full - c) * r
        quad = quad + rng.uniform(-conf.perspective, conf.perspective, (4, 2)) * np.array([w, h]) * r
        s = rng.uniform(*conf.scale)
        a = np.radians(rng.uniform(-conf.max_angle_deg, conf.max_angle_deg))
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        quad = c + ((quad - c) / s) @ R.T
        lo, hi = quad.min(0), quad.max(0)
        room_lo, room_hi = -lo, np.array([w - 1, h - 1]) - hi     # translation that keeps it inside
        if np.any(room_lo > room_hi):
            continue
        quad = quad + rng.uniform(room_lo, room_hi)
        return cv2.getPerspectiveTransform(quad.astype(np.float32), full.astype(np.float32)).astype(np.float64)
    return np.eye(3)


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return pts.astype(np.float32)
    q = np.c_[pts, np.ones(len(pts))] @ np.asarray(H, np.float64).T
    return (q[:, :2] / q[:, 2:3]).astype(np.float32)


def warp_image(img: np.ndarray, H: np.ndarray, h: int | None = None, w: int | None = None,
               interpolation=cv2.INTER_LINEAR) -> np.ndarray:
    h = img.shape[0] if h is None else h
    w = img.shape[1] if w is None else w
    return cv2.warpPerspective(img, np.asarray(H, np.float64), (w, h), flags=interpolation,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def inside(pts: np.ndarray, h: int, w: int) -> np.ndarray:
    return (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)


def motion_blur(rng: np.random.Generator, img: np.ndarray, max_blur: int = 7) -> np.ndarray:
    """``img`` (float32) smeared along a straight streak of random direction and an odd length
    from 3 pixels up to ``max_blur``, as a camera turning during its exposure smears it."""
    k = int(rng.integers(1, max(max_blur // 2, 1) + 1)) * 2 + 1
    ker = np.zeros((k, k), np.float32)
    ker[k // 2] = 1.0 / k
    rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
    ker = cv2.warpAffine(ker, rot, (k, k))
    return cv2.filter2D(img, -1, ker / max(float(ker.sum()), 1e-6))


def photometric(rng: np.random.Generator, gray: np.ndarray, max_blur: int = 7) -> np.ndarray:
    """A photometrically changed copy of a uint8 image (each change drawn with probability 1/2).
    ``max_blur``: the longest motion-blur streak in pixels (odd lengths from 3 up to it)."""
    img = gray.astype(np.float32)
    h, w = img.shape
    if rng.uniform() < 0.5:
        img = img + rng.uniform(-40, 40)
    if rng.uniform() < 0.5:
        img = (img - img.mean()) * rng.uniform(0.6, 1.4) + img.mean()
    if rng.uniform() < 0.5:                     # a soft elliptical shade
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        ax, ay = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
        d = ((xx - cx) / ax) ** 2 + ((yy - cy) / ay) ** 2
        img = img * (1 - rng.uniform(0.2, 0.7) * np.exp(-d))
    if rng.uniform() < 0.5:
        img = motion_blur(rng, img, max_blur)
    if rng.uniform() < 0.5:
        img = img + rng.normal(0, rng.uniform(0, 10), img.shape).astype(np.float32)
    if rng.uniform() < 0.5:                     # speckle (salt and pepper)
        m = rng.uniform(size=img.shape) < rng.uniform(0, 0.005)
        img[m] = rng.choice([0.0, 255.0], int(m.sum()))
    return np.clip(img, 0, 255).astype(np.uint8)
