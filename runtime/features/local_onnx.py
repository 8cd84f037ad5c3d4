"""Learned local features from an ONNX model with dense outputs (XFeat, SuperPoint), post-processed
in NumPy: non-maximum suppression, threshold, top-k, sub-pixel refinement, bilinear descriptor
sampling, L2 normalisation. Keypoints come back in the original image's pixels.

The model's metadata gives the output names (``outputs``: ``{"keypoint_prob": ..., "descriptors":
..., "reliability": ...}``; reliability is optional) and the defaults of the post-processing
(``postprocess``: ``nms_radius``, ``threshold``, ``top_k``, ``cell``).
"""
from __future__ import annotations

import cv2
import numpy as np

from ..core.errors import ModelError
from ..inference.onnx_model import OnnxModel
from ..inference.preprocess import prepare_color
from .base import Features


def nms_peaks(heat: np.ndarray, radius: int, threshold: float) -> np.ndarray:
    """(N, 2) int (x, y) of pixels above ``threshold`` that are the maximum of their
    (2r+1)^2 window (exact ties on a plateau, rare on float maps, all survive), in row-major order.
    OpenCV's comparisons and ``findNonZero``, faster than NumPy's (BENCHMARKS.md, "Code choices")."""
    heat = np.ascontiguousarray(heat, np.float32)
    k = 2 * int(radius) + 1
    dil = cv2.dilate(heat, np.ones((k, k), np.uint8))
    mask = cv2.compare(heat, dil, cv2.CMP_GE)
    mask &= cv2.compare(heat, float(threshold), cv2.CMP_GT)
    xy = cv2.findNonZero(mask)
    if xy is None:
        return np.zeros((0, 2), np.int64)
    return xy.reshape(-1, 2).astype(np.int64)


def subpixel(heat: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Refine integer peaks by a separable quadratic fit on the 3-neighbourhood (offset <= 0.5)."""
    h, w = heat.shape
    x, y = xy[:, 0], xy[:, 1]
    xl, xr = np.clip(x - 1, 0, w - 1), np.clip(x + 1, 0, w - 1)
    yu, yd = np.clip(y - 1, 0, h - 1), np.clip(y + 1, 0, h - 1)
    c = heat[y, x].astype(np.float64)

    def offset(m, p):
        den = m - 2 * c + p
        with np.errstate(divide="ignore", invalid="ignore"):
            o = np.where(den < -1e-12, 0.5 * (m - p) / den, 0.0)
        return np.clip(o, -0.5, 0.5)

    dx = offset(heat[y, xl].astype(np.float64), heat[y, xr].astype(np.float64))
    dy = offset(heat[yu, x].astype(np.float64), heat[yd, x].astype(np.float64))
    return np.stack([x + dx, y + dy], axis=1).astype(np.float32)


def bilinear_sample(fmap: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample a (C, h, w) map at (N, 2) continuous map coordinates (pixel centres at integers,
    clamped to the border) -> (N, C)."""
    c, h, w = fmap.shape
    uv = np.asarray(uv, np.float32)
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, max(w - 2, 0))
    v0 = np.clip(np.floor(v).astype(np.int64), 0, max(h - 2, 0))
    a, b = u - u0, v - v0
    du, dv = (1 if w > 1 else 0), (w if h > 1 else 0)
    i00 = v0 * w + u0
    # the map as rows of C values, so that each corner is one gather of contiguous rows, and the
    # four corners weighted in one contraction, faster than by columns (BENCHMARKS.md, "Code choices")
    rows = np.ascontiguousarray(fmap.reshape(c, -1).T)
    idx = np.stack([i00, i00 + du, i00 + dv, i00 + dv + du], axis=1)
    wts = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1).astype(np.float32)
    return np.einsum("nk,nkc->nc", wts, rows[idx]).astype(np.float32, copy=False)


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(n, 1e-12)).astype(np.float32)


class OnnxLocalExtractor:
    """A ``LocalExtractor`` running a local-feature ONNX model (kind ``local``)."""

    def __init__(self, path=None, top_k: int | None = None, threads: int | None = None,
                 threshold: float | None = None, nms_radius: int | None = None, engine: str = "onnxruntime",
                 max_side: int | None = None):
        if path is None:
            from ..inference.onnx_model import default_model_path
            path = default_model_path("local")
        self.model = OnnxModel(path, threads=threads, backend=engine)
        if self.model.kind != "local":
            raise ModelError(f"{self.model.path}: a {self.model.kind} model, not a local-feature model")
        meta = self.model.meta
        # ``max_side``: the network sees the image scaled down so that its longer side is at most
        # this many pixels (None: the model's own size rule); keypoints still come back in the
        # original image's pixels. A map records it (``features.max_side``), so that its keyframes
        # and its queries are seen at one scale.
        self.max_side = None if max_side is None else int(max_side)
        if self.max_side is not None:
            if self.max_side < 32:
                raise ModelError(f"max_side must be at least 32 pixels, got {max_side}")
            meta = {**meta, "size_rule": {**meta.get("size_rule", {}), "max_side": self.max_side}}
        self.meta = meta
        pp = meta.get("postprocess", {})
        self.top_k = int(top_k if top_k is not None else pp.get("top_k", 4096))
        self.threshold = float(threshold if threshold is not None else pp.get("threshold", 0.05))
        self.nms_radius = int(nms_radius if nms_radius is not None else pp.get("nms_radius", 2))
        self.cell = int(pp.get("cell", 8))
        self.use_reliability = bool(pp.get("use_reliability", True))
        outs = meta["outputs"]
        self.out_heat = outs["keypoint_prob"]["name"]
        self.out_desc = outs["descriptors"]["name"]
        self.out_rel = outs.get("reliability", {}).get("name")
        self.dim = int(outs["descriptors"].get("dim", 64))
        self.name = meta["name"]
        self.sha256 = self.model.sha256
        self.preprocessing = None            # in the model's own metadata (OnnxModel.meta)

    def describe(self) -> dict:
        return {"name": self.name, "sha256": self.sha256, "precision": self.model.export_precision,
                "max_side": self.max_side}

    def dense(self, color_bgr: np.ndarray):
        """The raw network outputs for one image, and the ``Resize`` of its input."""
        x, rs = prepare_color(color_bgr, self.meta)
        return self.model.run(x), rs

    def __call__(self, color_bgr: np.ndarray) -> Features:
        return self.from_dense(*self.dense(color_bgr))

    def from_dense(self, outs: dict, rs) -> Features:
        """The features from ``dense``'s outputs (which a shared global head may read too)."""
        # the runtimes hand over arrays of their own: no copies here
        heat = np.asarray(outs[self.out_heat][0, 0], np.float32)
        desc = np.asarray(outs[self.out_desc][0], np.float32)
        xy = nms_peaks(heat, self.nms_radius, self.threshold)
        if len(xy) == 0:
            return Features.empty(self.dim)
        # Sub-pixel position and score, at full network resolution.
        uv = subpixel(heat, xy)
        score = heat[xy[:, 1], xy[:, 0]]
        to_map = (uv + 0.5) / self.cell - 0.5          # network pixels -> 1/cell map coordinates
        if self.out_rel is not None and self.use_reliability:
            rel = np.asarray(outs[self.out_rel][0], np.float32)
            score = score * bilinear_sample(rel, to_map)[:, 0]
        order = np.argsort(-score, kind="stable")[: self.top_k]
        uv, score, to_map = uv[order], score[order], to_map[order]
        d = l2_normalize(bilinear_sample(desc, to_map))
        return Features(rs.to_original(uv), d, score.astype(np.float32))
