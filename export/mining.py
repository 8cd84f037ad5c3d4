"""Pose-mined triplets for the global branch, with the seed's thresholds scaled to the map.

The seed (a building-sized map) took positives within 0.5 m and negatives beyond 10 m. In a room
those would leave no negatives, so the radii scale with the map's extent E (the diagonal of the
bounding box of the map's camera positions) and are clipped to the seed's values:

    positive:  distance <= r_pos = clip(0.1 E, 0.2 m, 0.5 m)  and  angle between optical axes <= 30 deg
    negative:  distance >= r_neg = clip(0.5 E, 1.0 m, 10 m)   or   angle between optical axes >= 90 deg

For E >= 20 m this is the seed's rule plus the heading bound (a positive must share the view).
Frames in neither set (near but not quite the same view) are never used as either.
"""
from __future__ import annotations

import numpy as np


def map_extent(poses: np.ndarray) -> float:
    t = np.asarray(poses)[:, :3, 3]
    return float(np.linalg.norm(t.max(0) - t.min(0)))


def mining_thresholds(poses: np.ndarray, pos_deg: float = 30.0, neg_deg: float = 90.0) -> dict:
    e = map_extent(poses)
    return {"extent_m": round(e, 3), "pos_m": float(np.clip(0.1 * e, 0.2, 0.5)),
            "neg_m": float(np.clip(0.5 * e, 1.0, 10.0)), "pos_deg": pos_deg, "neg_deg": neg_deg}


def pair_geometry(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) camera-centre distances (m) and angles between optical axes (deg)."""
    P = np.asarray(poses, dtype=np.float64)
    t = P[:, :3, 3]
    z = P[:, :3, 2]
    dist = np.linalg.norm(t[:, None] - t[None], axis=2)
    ang = np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))
    return dist, ang


def mine_pairs(poses: np.ndarray, thr: dict) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (N, N) positive and negative masks (no frame is its own positive)."""
    dist, ang = pair_geometry(poses)
    pos = (dist <= thr["pos_m"]) & (ang <= thr["pos_deg"])
    np.fill_diagonal(pos, False)
    neg = (dist >= thr["neg_m"]) | (ang >= thr["neg_deg"])
    return pos, neg


def hardest(descs: np.ndarray, pos: np.ndarray, neg: np.ndarray, n_neg: int = 10,
            positive: str = "random", rng: np.random.Generator | None = None) -> list[tuple[int, int, np.ndarray]]:
    """For every anchor with a positive and a negative: (anchor, a positive, the ``n_neg``
    negatives nearest in descriptor space). ``descs`` are the cached descriptors of this epoch.
    ``positive``: "random" (seeded ``rng``; poses are exact here, so every pose-positive is a true
    one, and the nearest would almost always be the next frame of the same video) or "nearest"
    (NetVLAD's choice for noisy GPS)."""
    if positive == "random" and rng is None:
        raise ValueError("positive='random' needs an rng")
    d = descs.astype(np.float32)
    sq = (d * d).sum(1)
    dd = np.maximum(sq[:, None] + sq[None] - 2 * d @ d.T, 0)
    out = []
    for a in range(len(d)):
        p_idx, n_idx = np.nonzero(pos[a])[0], np.nonzero(neg[a])[0]
        if len(p_idx) == 0 or len(n_idx) == 0:
            continue
        p = int(p_idx[np.argmin(dd[a, p_idx])]) if positive == "nearest" else int(rng.choice(p_idx))
        k = min(n_neg, len(n_idx))
        nn = n_idx[np.argpartition(dd[a, n_idx], k - 1)[:k]]
        out.append((a, p, nn[np.argsort(dd[a, nn], kind="stable")]))
    return out
