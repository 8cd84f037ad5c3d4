"""The query-dependent Net-AF weight alpha(q): the query's statistics, the rule and its calibration."""
from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

from ..core.errors import MapError
from ..core.geometry import rotation_error_deg, translation_error
from .fusion import descriptor_distances

ALPHA_GRID = tuple(round(a, 2) for a in np.linspace(0.0, 1.0, 11))


# The default contrast cell size: contrast is the gray standard deviation after 16x16 area
# averaging, so uncorrelated sensor noise (std s) contributes only s/16 while scene structure stays.
CONTRAST_CELL = 16


def query_stats(color_bgr: np.ndarray | None, depth_m: np.ndarray | None, cell: int = CONTRAST_CELL) -> dict:
    """Brightness (mean gray, 0-255), contrast (gray std after ``cell``x``cell`` averaging) and valid-depth share."""
    if color_bgr is None:
        brightness = contrast = 0.0
    else:
        g = cv2.cvtColor(color_bgr, cv2.COLOR_BGR2GRAY) if color_bgr.ndim == 3 else color_bgr
        h, w = g.shape
        small = cv2.resize(g.astype(np.float32), (max(1, w // cell), max(1, h // cell)),
                           interpolation=cv2.INTER_AREA)
        brightness, contrast = float(g.mean()), float(small.std())
    valid = 0.0 if depth_m is None else float((np.asarray(depth_m) > 0).mean())
    return {"brightness": brightness, "contrast": contrast, "valid_depth": valid}


def auto_alpha(stats: dict, calibration: dict) -> float:
    """alpha(q) from the query's statistics and a map's calibration (see ``calibrate_alpha``).

    The calibrated table gives alpha against log contrast (linear interpolation between bin
    centres, clamped beyond them). Then, when the query's valid-depth share falls below what the
    map's frames have (``valid_ref``), the depth weight shrinks in proportion: a depth branch that
    sees little is trusted little.
    """
    xs = np.asarray(calibration["log_contrast"], dtype=np.float64)
    ys = np.asarray(calibration["alpha"], dtype=np.float64)
    x = math.log(max(float(stats["contrast"]), 1e-3))
    a = float(np.interp(x, xs, ys)) if len(xs) else 0.5
    ref = float(calibration.get("valid_ref", 0.0))
    if ref > 0:
        a = 1.0 - (1.0 - a) * min(1.0, float(stats["valid_depth"]) / ref)
    return float(min(1.0, max(0.0, a)))


def _pose_close(T_a: np.ndarray, T_b: np.ndarray, max_t: float = 0.3, max_r_deg: float = 30.0) -> bool:
    return translation_error(T_a, T_b) <= max_t and rotation_error_deg(T_a, T_b) <= max_r_deg


def close_matrix(poses: np.ndarray, max_t: float = 0.3, max_r_deg: float = 30.0) -> np.ndarray:
    """(K, K) bool: keyframe pairs within ``max_t`` metres and ``max_r_deg`` degrees of each other."""
    P = np.asarray(poses, dtype=np.float64)
    t = P[:, :3, 3]
    dt = np.linalg.norm(t[:, None] - t[None], axis=-1)
    R = P[:, :3, :3]
    tr = np.einsum("aji,bji->ab", R, R)  # trace(R_a^T R_b)
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    return (dt <= max_t) & (ang <= max_r_deg)


def calibrate_alpha(map_rgb: np.ndarray, map_depth: np.ndarray, poses: np.ndarray,
                    samples: Sequence[tuple[int, np.ndarray, np.ndarray, dict]], k: int = 5,
                    bins: int = 8, grid: Sequence[float] = ALPHA_GRID, valid_ref: float = 0.0, tolerance: float = 0.01,
                    exclude_m: float = 0.10, exclude_deg: float = 10.0) -> dict:
    """Fit the contrast -> alpha table from degraded copies of map frames.

    ``samples`` holds ``(keyframe index, rgb descriptor, depth descriptor, query_stats)`` of each
    degraded copy. Each copy is retrieved against the map without its own keyframe and without
    every keyframe within ``exclude_m`` metres and ``exclude_deg`` degrees of it (a dense map's
    neighbours would make every alpha look perfect; a lost robot is rarely that close to a
    keyframe). A keyframe within 30 cm and 30 degrees of the source is right; a copy scores the
    reciprocal rank of the first right keyframe in the top ``k`` (0 when none). Copies are binned
    by log contrast (quantiles); each bin keeps, among the alphas within ``tolerance`` of the best
    mean score, the one nearest 0.5 (differences that small are noise), and the table is made non-decreasing in contrast (more visible structure never
    lowers the RGB weight).
    """
    if not samples:
        raise ValueError("calibrate_alpha needs at least one degraded sample")
    close = close_matrix(poses)
    near = close_matrix(poses, exclude_m, exclude_deg)
    idx = np.array([s[0] for s in samples])
    Q_rgb = np.stack([s[1] for s in samples])
    Q_dep = np.stack([s[2] for s in samples])
    logc = np.log(np.maximum([s[3]["contrast"] for s in samples], 1e-3))
    d_rgb = descriptor_distances(Q_rgb, map_rgb)
    d_dep = descriptor_distances(Q_dep, map_depth)
    excluded = near[idx]
    excluded[np.arange(len(idx)), idx] = True
    right = close[idx] & ~excluded
    usable = right.any(1)  # a frame with no other keyframe near it cannot be retrieved at all
    scores = np.zeros((len(grid), len(idx)))
    for gi, a in enumerate(grid):
        d = a * d_rgb + (1 - a) * d_dep
        d[excluded] = np.inf
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        hit = np.take_along_axis(right, order, axis=1)
        first = np.argmax(hit, axis=1)
        scores[gi] = np.where(hit.any(1), 1.0 / (first + 1.0), 0.0)
    keep = np.flatnonzero(usable)
    if len(keep) == 0:
        raise MapError("calibrate_alpha: no keyframe has another keyframe within 30 cm / 30 deg "
                         f"beyond the {exclude_m:g} m / {exclude_deg:g} deg exclusion")
    order = keep[np.argsort(logc[keep], kind="stable")]
    nb = int(max(1, min(bins, len(order) // 8 or 1)))
    centres, alphas, counts, table = [], [], [], []
    grid_arr = np.asarray(grid, dtype=np.float64)
    for part in np.array_split(order, nb):
        mean_score = scores[:, part].mean(1)
        best = mean_score.max()
        cand = np.flatnonzero(mean_score >= best - tolerance)
        gi = cand[np.argmin(np.abs(grid_arr[cand] - 0.5))]
        centres.append(float(np.median(logc[part])))
        alphas.append(float(grid_arr[gi]))
        counts.append(int(len(part)))
        table.append([round(float(s), 4) for s in mean_score])
    alphas = list(np.maximum.accumulate(alphas))
    return {"method": "contrast-bins/1", "k": int(k), "tolerance": float(tolerance), "grid": [float(g) for g in grid],
            "exclude_m": float(exclude_m), "exclude_deg": float(exclude_deg),
            "log_contrast": centres, "alpha": [float(a) for a in alphas], "counts": counts,
            "scores": table, "valid_ref": float(valid_ref), "samples": int(len(idx)),
            "usable": int(len(keep))}


def _dim_noisy(img_bgr: np.ndarray, rng: np.random.Generator, brightness: float,
              gamma: float = 1.2) -> np.ndarray:
    """A dimmed copy with shot and read noise (the sensor model of a dark room)."""
    x = brightness * (img_bgr.astype(np.float32) / 255.0) ** gamma * 255.0
    x = x + rng.standard_normal(x.shape).astype(np.float32) * np.sqrt(np.maximum(x, 0.0) * 0.5 + 4.0)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


# Brightness levels of the dimmed calibration copies, from a dim room down to a blind camera.
DIM_LEVELS = (0.3, 0.12, 0.05, 0.02, 0.008, 0.0)


def degraded_copies(img_bgr: np.ndarray, rng: np.random.Generator) -> list[tuple[np.ndarray, str]]:
    """The calibration copies of one map frame: the seed recipe, the dark preset, then ``DIM_LEVELS``.

    Uses ``rgbd_reloc.runtime.io.illumination`` (seed and dark presets) where it is installed.
    """
    out = []
    try:
        from ..io.illumination import dark_modify, seed_modify
    except ImportError:  # the illumination module is optional here: dimming alone still calibrates
        seed_modify = dark_modify = None
    if seed_modify is not None:
        img, note = seed_modify(img_bgr, rng)
        out.append((img, f"seed {note}"))
        img, note = dark_modify(img_bgr, rng)
        out.append((img, f"dark {note}"))
    for b in DIM_LEVELS:
        out.append((_dim_noisy(img_bgr, rng, b, gamma=float(rng.uniform(1.0, 1.5))), f"dim {b:g}"))
    return out
