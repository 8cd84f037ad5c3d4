"""Pairs of synthetic RGB-D frames for the SuperPoint descriptor, with exact correspondences.

The paper trains the descriptor on an image and its warp by a homography. A homography is exact
only for a plane or a camera that turns in place; what relocalization needs is a descriptor that
survives a real change of viewpoint (parallax, occlusion, foreshortening), so the superpoint stage
can also learn from two frames of a ``reloc-synth`` training room seen from two poses. Each cell
centre of frame A is lifted with A's depth, moved by the relative pose and projected into B; it has
a correspondence where B's depth at that pixel agrees with the projected depth (the point is not
hidden there). Nothing here is in metres: the partner frame is chosen by the share of A's points
that fall inside its view, and the visibility test is relative to the depth.

``rgbd_pairs(n, h, w, seed)`` renders ``n`` such pairs at ``h x w`` (grey, uint8) and returns the
images and, per ordered pair (A, B) and (B, A), where each of A's cells lands in B.
"""
from __future__ import annotations

import cv2
import numpy as np
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.geometry import inv_se3, project, transform

from .sp_losses import CELL, cell_centres

VISIBLE_REL = 0.05          # B's depth within this share of the projected depth: the point is seen
OVERLAP = (0.35, 0.85)      # share of A's points inside B's view for a partner frame
FAR = -1e4                  # where a cell without a correspondence in B is put
MIN_SHARED = 0.25           # share of A's cells with a correspondence in B, else another partner


def cell_points(h: int, w: int) -> np.ndarray:
    """(N, 2) float64 pixel (x, y) of the 8x8 cell centres of an h x w image (``cell_centres``)."""
    return cell_centres(h // CELL, w // CELL).numpy().astype(np.float64)


def correspondences(depth_a: np.ndarray, T_a: np.ndarray, depth_b: np.ndarray, T_b: np.ndarray,
                    intr: Intrinsics, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the cell centres of A (an ``h x w`` image of a full-resolution frame with intrinsics
    ``intr`` and depth ``depth_a``) land in B.

    Returns (warped (N, 2) float32 pixels of B at ``h x w``, ``FAR`` where it is not seen; known
    (N,) bool: A has depth there; seen (N,) bool: the point is inside B and not hidden there).
    A cell that is known but not seen has no match in B: every cell of B is a negative for it.
    Depth is read at the nearest pixel (a cell centre is no keypoint: ``lift_keypoints``' edge
    rejection would drop the cells on every depth edge, which are negatives worth keeping)."""
    H, W = depth_a.shape
    sx, sy = W / w, H / h
    c = cell_points(h, w)
    u = (c[:, 0] + 0.5) * sx - 0.5                       # the same point at full resolution
    v = (c[:, 1] + 0.5) * sy - 0.5
    z = depth_a[np.clip(np.round(v).astype(int), 0, H - 1), np.clip(np.round(u).astype(int), 0, W - 1)]
    known = z > 0
    P = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], 1)   # A camera frame
    Q = transform(inv_se3(T_b) @ T_a, P)
    front = Q[:, 2] > 1e-9
    ub, vb = np.where(front[:, None], project(np.where(front[:, None], Q, 1.0), intr), -1e6).T
    inside = front & (ub >= -0.5) & (ub <= W - 0.5) & (vb >= -0.5) & (vb <= H - 0.5)
    db = np.zeros(len(Q))
    iu = np.clip(np.round(ub).astype(int), 0, W - 1)
    iv = np.clip(np.round(vb).astype(int), 0, H - 1)
    db[inside] = depth_b[iv[inside], iu[inside]]
    seen = known & inside & (db > 0) & (np.abs(db - Q[:, 2]) <= VISIBLE_REL * Q[:, 2])
    warped = np.stack([(ub + 0.5) / sx - 0.5, (vb + 0.5) / sy - 0.5], 1)
    warped[~seen] = FAR                               # hidden or outside: no cell of B is its match
    return warped.astype(np.float32), known, seen


def view_overlap(points_w: np.ndarray, T_cands: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Share of world points ``points_w`` (M, 3) inside the view of each camera pose (C, 4, 4),
    occlusion ignored; all poses at once (``geometry.project`` takes one)."""
    K, W, H = intr.K, intr.width, intr.height
    R = np.transpose(T_cands[:, :3, :3], (0, 2, 1))             # R_cw
    t = -np.einsum("cij,cj->ci", R, T_cands[:, :3, 3])
    Q = np.einsum("cij,mj->cmi", R, points_w) + t[:, None]
    z = Q[..., 2]
    ok = z > 1e-9
    u = K[0, 0] * Q[..., 0] / np.where(ok, z, 1.0) + K[0, 2]
    v = K[1, 1] * Q[..., 1] / np.where(ok, z, 1.0) + K[1, 2]
    ok &= (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return ok.mean(1)


def _gray(color: np.ndarray, h: int, w: int) -> np.ndarray:
    return cv2.resize(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), (w, h), interpolation=cv2.INTER_AREA)


def zoom_factor(rng: np.random.Generator, zoom: float) -> float:
    """A room's focal-length factor, log-uniform in [1, ``zoom``] (1 without a draw when ``zoom`` is 1)."""
    if zoom < 1.0:
        raise ValueError(f"zoom must be at least 1, got {zoom}")
    return 1.0 if zoom == 1.0 else float(np.exp(rng.uniform(0.0, np.log(zoom))))


def training_scene(seed: int, factor: float = 1.0):
    """A ``reloc-synth`` training room whose camera's focal length is ``factor`` times the
    configuration's (its view that much narrower, at the same image size)."""
    from .synth.scene import CONFS, build_scene
    c = CONFS["train"]
    return build_scene(seed=seed, conf="train", fx=c.fx * factor, fy=c.fy * factor)


def rgbd_pairs(n: int, h: int, w: int, seed: int = 0, per_scene: int = 50, bar=None, zoom: float = 1.0) -> dict:
    """``n`` pairs of frames of ``reloc-synth`` training rooms (``per_scene`` anchors along each
    room's map walk; seeds 1000 + 100 * seed + k, as the adaptation images). ``zoom``: each room's
    camera has its focal length multiplied by ``zoom_factor``, so that an ``h x w`` image shows
    the scene at up to ``zoom`` times its full view's pixel scale (what the runtime sees when it runs
    the network on frames larger than the training images).

    Returns {"images": (2n, h, w) uint8 (pair k is images 2k, 2k + 1), "pairs": (2n, 2) int (both
    orders), "warps": (2n, N, 2) float32 (``FAR`` where not seen), "known": (2n, N) bool}."""
    rng = np.random.default_rng([seed, 23])
    images, pairs, warps, known = [], [], [], []
    scene = 0
    while len(images) < 2 * n:
        if scene > 3 * (n // max(per_scene, 1) + 1):
            raise RuntimeError(f"{scene} training rooms gave only {len(images) // 2} of {n} pairs")
        sc = training_scene(1000 + seed * 100 + scene, zoom_factor(rng, zoom))
        scene += 1
        intr = sc.intrinsics
        walks = {name: sc.poses(name) for name in sc.paths}
        cand = [(name, i) for name, P in walks.items() for i in range(len(P))]
        T_c = np.stack([walks[name][i] for name, i in cand])
        m = min(per_scene, n - len(images) // 2)
        for i in np.linspace(0, sc.frame_count("map") - 1, m).round().astype(int):
            ca, da, Ta = sc.frame("map", int(i), walks["map"])
            pick = np.flatnonzero(da.ravel() > 0)
            if len(pick) == 0:
                continue
            pick = rng.choice(pick, min(400, len(pick)), replace=False)
            vv, uu = np.divmod(pick, intr.width)
            z = da.ravel()[pick]
            Pw = transform(Ta, np.stack([(uu - intr.cx) * z / intr.fx, (vv - intr.cy) * z / intr.fy, z], 1))
            ov = view_overlap(Pw, T_c, intr)
            ok = np.flatnonzero((ov >= OVERLAP[0]) & (ov <= OVERLAP[1]))
            for j in rng.permutation(ok)[:3]:
                name, k = cand[j]
                cb, db, Tb = sc.frame(name, k, walks[name])
                wab, kab, sab = correspondences(da, Ta, db, Tb, intr, h, w)
                if sab.sum() < MIN_SHARED * len(sab):
                    continue
                wba, kba, _ = correspondences(db, Tb, da, Ta, intr, h, w)
                a = len(images)
                images += [_gray(ca, h, w), _gray(cb, h, w)]
                pairs += [(a, a + 1), (a + 1, a)]
                warps += [wab, wba]
                known += [kab, kba]
                if bar is not None:
                    bar.update(2)
                break
    return {"images": np.stack(images), "pairs": np.array(pairs, np.int64), "warps": np.stack(warps),
            "known": np.stack(known)}
