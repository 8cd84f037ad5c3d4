"""Sensor effects on rendered frames: depth noise like a Kinect/OAK camera, colour noise, motion blur.

Depth (``DepthNoise``): axial Gaussian noise whose sigma grows with the square of the distance
(``sigma(z) = a + b (z - z0)^2``; a Kinect v1 fit after Nguyen, Izadi and Lovell 2012 is
a = 1.2 mm, b = 1.9 mm/m^2, z0 = 0.4 m), holes at depth discontinuities (pixels within
``edge_px`` of a jump are dropped with probability ``edge_drop``), dropout on surfaces seen at a
grazing angle, no depth nearer than ``min_range`` or beyond ``max_range``, and a small share of
random dropouts; finally the depth is quantised the way a disparity sensor quantises it (1/z on a
lattice of ``inv_depth_step``, about 1.1 cm steps at 2 m for a Kinect v1). Colour: Gaussian read noise. Motion blur: a line kernel along the image motion
of the scene during the exposure.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthNoise:
    sigma_a: float = 0.0012      # metres
    sigma_b: float = 0.0019      # metres per metre^2
    sigma_z0: float = 0.4        # metres
    min_range: float = 0.4       # metres; nearer gives no depth
    max_range: float = 5.0       # metres; farther gives no depth
    edge_jump: float = 0.04      # a neighbour this much farther (relative to z) makes a depth edge
    edge_px: int = 1             # pixels either side of an edge that may drop out
    edge_drop: float = 0.8       # probability that such a pixel drops out
    grazing_cos: float = 0.1     # |cos| of the viewing angle below which depth drops out
    dropout: float = 0.002       # share of random single-pixel dropouts
    inv_depth_step: float = 2.87e-3  # 1/m; disparity quantisation (Kinect v1: 1/8 px of f*b = 43.5 px m); 0 = off

    def sigma(self, z: np.ndarray) -> np.ndarray:
        return self.sigma_a + self.sigma_b * (np.asarray(z) - self.sigma_z0) ** 2

    def scaled(self, s: float) -> "DepthNoise":
        """This sensor scaled with a room scaled by ``s``: what it does at z, the result does at s z.

        A hall twice the kitchen's size seen by a Kinect would lose its far half past 5 m; the
        scaled model is a longer-range sensor whose errors relative to the room are the kitchen's:
        sigma_s(z) = s sigma(z / s), ranges times s, the disparity lattice 1/s as fine (steps in
        z times s at the scaled depth). Edge, grazing and dropout parameters are relative already.
        """
        s = float(s)
        if not s > 0:
            raise ValueError(f"a sensor scale must be positive, got {s}")
        return replace(self, sigma_a=self.sigma_a * s, sigma_b=self.sigma_b / s, sigma_z0=self.sigma_z0 * s,
                       min_range=self.min_range * s, max_range=self.max_range * s,
                       inv_depth_step=self.inv_depth_step / s)


def depth_edges(depth: np.ndarray, jump: float, width: int = 1) -> np.ndarray:
    """Pixels within ``width`` of a depth discontinuity (a 3x3 neighbour differs by > jump * z)."""
    z = depth.astype(np.float32)
    big = np.where(z > 0, z, np.float32(1e4))
    lo = cv2.erode(big, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(z, np.ones((3, 3), np.uint8))
    edge = (z > 0) & ((hi - lo) > jump * z)
    if width > 1:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((2 * width - 1, 2 * width - 1), np.uint8)) > 0
    return edge


class NoiseBank:
    """Pre-drawn random fields, cropped at a random offset per frame (fast noise for long renders).

    Drawing ~1.2 million Gaussian numbers per 640x480 frame costs as much as rendering it; a bank
    draws larger fields once (from its own seed) and each frame takes a crop at an offset drawn
    from that frame's generator. Within a frame the noise is i.i.d. as before; across frames it
    is the same field shifted, which no use of these frames can tell apart.
    """

    def __init__(self, seed, shape: tuple, margin: int = 192):
        h, w = shape[:2]
        self.shape, self.margin = (h, w), margin
        g = np.random.default_rng(seed)
        self.normal = g.standard_normal((h + margin, w + margin), dtype=np.float32)
        self.normal3 = g.standard_normal((h + margin, w + margin, 3), dtype=np.float32)
        self.uniform = g.random((h + margin, w + margin), dtype=np.float32)
        self.uniform2 = g.random((h + margin, w + margin), dtype=np.float32)

    def crop(self, field: str, rng: np.random.Generator) -> np.ndarray:
        oy, ox = (int(v) for v in rng.integers(0, self.margin, 2))
        h, w = self.shape
        return getattr(self, field)[oy:oy + h, ox:ox + w]


def _draw(rng, bank: NoiseBank | None, field: str, shape):
    if bank is not None and bank.shape == tuple(shape[:2]):
        return bank.crop(field, rng)
    if field.startswith("normal"):
        return rng.standard_normal(shape, dtype=np.float32)
    return rng.random(shape, dtype=np.float32)


def apply_depth_noise(depth: np.ndarray, cos_incidence: np.ndarray | None, rng: np.random.Generator,
                      conf: DepthNoise, bank: NoiseBank | None = None) -> np.ndarray:
    """A noisy copy of an exact depth image (float32 metres, 0 = invalid)."""
    z = depth.astype(np.float32)
    sigma = np.float32(conf.sigma_a) + np.float32(conf.sigma_b) * np.square(z - np.float32(conf.sigma_z0))
    noisy = z + _draw(rng, bank, "normal", z.shape) * sigma
    drop = (z <= 0) | (z < conf.min_range) | (z > conf.max_range)
    if conf.edge_drop > 0:
        drop |= depth_edges(z, conf.edge_jump, conf.edge_px) & (_draw(rng, bank, "uniform", z.shape) < conf.edge_drop)
    if cos_incidence is not None and conf.grazing_cos > 0:
        drop |= cos_incidence < conf.grazing_cos
    if conf.dropout > 0:
        drop |= _draw(rng, bank, "uniform2", z.shape) < conf.dropout
    if conf.inv_depth_step > 0:   # depth comes from a quantised disparity: 1/z on a lattice
        q = float(conf.inv_depth_step)
        inv = cv2.divide(1.0 / q, cv2.max(noisy, 1e-3))
        np.rint(inv, out=inv)
        noisy = cv2.divide(1.0 / q, cv2.max(inv, 1.0))
    noisy[drop] = 0.0
    return noisy


def add_color_noise(img: np.ndarray, rng: np.random.Generator, sigma: float,
                    bank: NoiseBank | None = None) -> np.ndarray:
    """Gaussian read noise of ``sigma`` grey levels on a BGR uint8 image."""
    if sigma <= 0:
        return img
    n = _draw(rng, bank, "normal3", img.shape)
    return cv2.add(img, cv2.multiply(n, float(sigma)), dtype=cv2.CV_8U)


def image_motion(depth: np.ndarray, T_wc: np.ndarray, T_wc_next: np.ndarray, K: np.ndarray,
                 step: int = 16) -> np.ndarray:
    """Median image displacement (dx, dy) in pixels of the scene between two poses."""
    h, w = depth.shape
    v, u = np.mgrid[step // 2:h:step, step // 2:w:step]
    z = depth[v, u]
    ok = z > 0
    if not ok.any():
        return np.zeros(2)
    u, v, z = u[ok].astype(float), v[ok].astype(float), z[ok].astype(float)
    X = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    T = np.linalg.inv(T_wc_next) @ T_wc
    Y = X @ T[:3, :3].T + T[:3, 3]
    front = Y[:, 2] > 0.05
    if not front.any():
        return np.zeros(2)
    Y, u, v = Y[front], u[front], v[front]
    pu = K[0, 0] * Y[:, 0] / Y[:, 2] + K[0, 2]
    pv = K[1, 1] * Y[:, 1] / Y[:, 2] + K[1, 2]
    return np.array([np.median(pu - u), np.median(pv - v)])


def motion_blur(img: np.ndarray, motion_px: np.ndarray) -> np.ndarray:
    """Blur along a straight image motion (dx, dy) in pixels (the motion during the exposure)."""
    dx, dy = float(motion_px[0]), float(motion_px[1])
    length = np.hypot(dx, dy)
    if length < 1.0:
        return img
    k = int(np.ceil(length)) | 1
    kernel = np.zeros((k, k), np.float32)
    c = (k - 1) / 2
    n = max(2, int(np.ceil(length * 2)))
    for s in np.linspace(-0.5, 0.5, n):
        x, y = c + s * dx, c + s * dy
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for (xx, yy, wgt) in ((x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                              (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)):
            if 0 <= xx < k and 0 <= yy < k:
                kernel[yy, xx] += wgt
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REFLECT)
