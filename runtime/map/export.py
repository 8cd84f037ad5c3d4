"""A map's content for other tools: a coloured point cloud (binary PLY) and its keyframe poses (TUM).

The cloud is every keyframe's small depth image (``RelocMap.depth_m``, the one ICP uses) lifted
with the small intrinsics, coloured from the keyframe's small colour image (which has the colour
camera's field of view at the same size), moved into the map frame by the keyframe's pose, and
thinned on a voxel grid (one point, the mean of its points and colours, per occupied voxel). The
voxel's default edge is a share of the map's median depth, so a desk and a hall come out alike
dense.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..core.errors import InputError
from ..core.geometry import backproject_depth, write_tum_trajectory
from .format import RelocMap

VOXEL_REL = 0.005           # default voxel edge: this share of the map's median depth


def map_cloud(rmap: RelocMap, voxel: float | None = None, max_range_rel: float = 3.0,
              progress=None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 map-frame points and (N, 3) uint8 RGB colours (module doc). ``voxel``: the
    grid's edge in metres (None: ``VOXEL_REL`` of the median depth); depth beyond ``max_range_rel``
    times the median depth is left out (a sensor's far readings are its noisiest)."""
    med = rmap.median_depth() or 1.0
    voxel = float(voxel) if voxel is not None else VOXEL_REL * med
    if not voxel > 0:
        raise InputError(f"voxel must be a positive number of metres, got {voxel!r}")
    si = rmap.small_intrinsics
    # running per-voxel sums (of points and colours) and counts, merged every few keyframes
    keys, P_sum, C_sum, n = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    pending = []
    it = range(len(rmap)) if progress is None else progress(range(len(rmap)), desc="cloud", total=len(rmap))
    for k in it:
        d = rmap.depth_m(k)
        ok = (d > 0) & (d < max_range_rel * med)
        if not ok.any():
            continue
        col = np.asarray(rmap.color_small[k])
        if col.shape[:2] != d.shape:
            col = cv2.resize(col, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_AREA)
        T = np.asarray(rmap.T_wc[k], np.float64)
        W = backproject_depth(d, si)[ok].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        pending.append((W, col[ok][:, ::-1].astype(np.float64)))          # BGR -> RGB
        if sum(len(w) for w, _ in pending) > 1_000_000 or k == len(rmap) - 1:
            keys, P_sum, C_sum, n = _merge(keys, P_sum, C_sum, n, pending, voxel)
            pending = []
    if pending:
        keys, P_sum, C_sum, n = _merge(keys, P_sum, C_sum, n, pending, voxel)
    if not len(n):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return ((P_sum / n[:, None]).astype(np.float32),
            np.clip(np.rint(C_sum / n[:, None]), 0, 255).astype(np.uint8))


def _merge(keys, P_sum, C_sum, n, pending, voxel: float):
    """The voxel sums with the ``pending`` (points, colours) added."""
    W = np.concatenate([w for w, _ in pending])
    C = np.concatenate([c for _, c in pending])
    g = np.floor(W / voxel).astype(np.int64) + (1 << 20)      # one int64 per voxel: 21 bits per axis
    if g.min(initial=0) < 0 or g.max(initial=0) >= (1 << 21):
        raise InputError(f"the map spans more than {(1 << 20) * voxel:.0f} m from its origin at a voxel of "
                         f"{voxel:g} m; give a larger voxel")
    all_keys = np.concatenate([keys, (g[:, 0] << 42) | (g[:, 1] << 21) | g[:, 2]])
    uniq, inv = np.unique(all_keys, return_inverse=True)
    inv = inv.ravel()
    P = np.concatenate([P_sum, W])
    Cc = np.concatenate([C_sum, C])
    w = np.concatenate([n, np.ones(len(W))])
    m = len(uniq)
    return (uniq, np.stack([np.bincount(inv, P[:, j], m) for j in range(3)], 1),
            np.stack([np.bincount(inv, Cc[:, j], m) for j in range(3)], 1), np.bincount(inv, w, m))


def write_ply(path, points: np.ndarray, colors: np.ndarray) -> Path:
    """A binary little-endian PLY of float32 x y z and uint8 red green blue per vertex."""
    path = Path(path)
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    col = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(pts) != len(col):
        raise InputError(f"{len(pts)} points but {len(col)} colours")
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["r"], rec["g"], rec["b"] = col[:, 0], col[:, 1], col[:, 2]
    head = ("ply\nformat binary_little_endian 1.0\ncomment rgbd-reloc map cloud (map frame, metres)\n"
            f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        f.write(rec.tobytes())
    return path


def read_ply(path) -> tuple[np.ndarray, np.ndarray]:
    """The points and colours of a PLY that ``write_ply`` wrote."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in head:
        raise InputError(f"{path}: not a binary little-endian PLY")
    n = int(next(h.split()[2] for h in head if h.startswith("element vertex")))
    rec = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                           ("b", "u1")], count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)


def write_keyframe_poses(rmap: RelocMap, path) -> Path:
    """The keyframes' poses (T_wc, map frame) as a TUM trajectory, in keyframe order."""
    write_tum_trajectory(path, np.asarray(rmap.timestamps, np.float64), np.asarray(rmap.T_wc, np.float64))
    return Path(path)
