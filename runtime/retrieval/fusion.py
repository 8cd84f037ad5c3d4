"""Net-AF retrieval: late fusion of RGB and depth global descriptors, fixed or query-dependent alpha.

``s(q, j) = alpha * ||f_rgb(q) - f_rgb(j)|| + (1 - alpha) * ||f_depth(q) - f_depth(j)||`` with every
descriptor L2-normalised, so ``||a - b|| = sqrt(2 - 2 a.b)`` and all distances to the map are one
matrix product per branch.

``auto_alpha`` is the seed report's future work: alpha chosen per query from the query's own
image statistics (``query_stats``: brightness, contrast, share of valid depth). The mapping from
contrast to alpha is calibrated on the map itself (``calibrate_alpha``): degraded copies of map
frames (the seed's illumination recipe, dimmer and dimmer copies with sensor noise) are retrieved
leave-one-out with every alpha of a grid, and for each contrast bin the alpha that retrieves the
right keyframes most often is kept. The calibration is plain data stored in the map header.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.errors import InputError


def _as2d(x: np.ndarray) -> tuple[np.ndarray, bool]:
    x = np.asarray(x, dtype=np.float32)
    return (x[None], True) if x.ndim == 1 else (x, False)


def descriptor_distances(q: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Euclidean distances between L2-normalised query descriptors (Q, D) or (D,) and map rows (M, D)."""
    q2, single = _as2d(q)
    M = np.asarray(M, dtype=np.float32)
    if q2.shape[1] != M.shape[1]:
        raise ValueError(f"descriptor sizes differ: query {q2.shape[1]}, map {M.shape[1]}")
    d = np.sqrt(np.maximum(2.0 - 2.0 * (q2 @ M.T), 0.0))
    return d[0] if single else d


def fused_distances(q_rgb: np.ndarray, q_depth: np.ndarray, map_rgb: np.ndarray, map_depth: np.ndarray,
                    alpha) -> np.ndarray:
    """Net-AF distances of one query (D,) -> (M,), or of a batch (Q, D) -> (Q, M).

    ``alpha`` is a scalar or, for a batch, one value per query; 1 is RGB only, 0 depth only.
    """
    d_rgb = descriptor_distances(q_rgb, map_rgb)
    d_dep = descriptor_distances(q_depth, map_depth)
    a = np.asarray(alpha, dtype=np.float32)
    if a.ndim == 1 and d_rgb.ndim == 2:
        a = a[:, None]
    if np.any(a < 0) or np.any(a > 1):
        raise InputError(f"alpha must lie in [0, 1], got {alpha}")
    return a * d_rgb + (1.0 - a) * d_dep


def topk(distances: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k smallest distances, nearest first (ties broken by index); rows for a batch."""
    d = np.asarray(distances)
    k = int(min(k, d.shape[-1]))
    if k <= 0:
        return np.zeros(d.shape[:-1] + (0,), np.int64)
    idx = np.argsort(d, axis=-1, kind="stable")
    return idx[..., :k]


def topk_diverse(order: np.ndarray, k: int, poses: np.ndarray, min_m: float = 0.10,
                 min_deg: float = 10.0) -> np.ndarray:
    """The first k of ``order`` (keyframe indices, nearest first) that are not near-duplicates.

    A keyframe within ``min_m`` metres and ``min_deg`` degrees of one already taken is passed
    over: a dense map's neighbours would otherwise fill the top k with one place, and a wrong
    first place would take every slot. When fewer than k survive, the passed-over ones fill the
    rest in order.
    """
    order = np.asarray(order, dtype=np.int64)
    P = np.asarray(poses, dtype=np.float64)
    k = int(min(k, len(order)))
    cos_min = math.cos(math.radians(min_deg))
    picked, skipped = [], []
    for j in order:
        if len(picked) == k:
            break
        if picked:
            Pp = P[picked]
            dt = np.linalg.norm(Pp[:, :3, 3] - P[j, :3, 3], axis=1)
            c = (np.einsum("nij,ij->n", Pp[:, :3, :3], P[j, :3, :3]) - 1.0) / 2.0  # cos of relative angle
            if np.any((dt <= min_m) & (c >= cos_min)):
                skipped.append(int(j))
                continue
        picked.append(int(j))
    picked += skipped[: k - len(picked)]
    return np.array(picked, dtype=np.int64)
