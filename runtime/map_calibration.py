"""What a map's own frames say about how to read its poses: calibrated at ``reloc-map build``.

``calibrate_refinement`` holds keyframes out as queries and asks which pose agrees with the map's
own poses: the colour image's (RANSAC-Kabsch on the features, refined by ICP only where the
feature inliers' reprojection agrees: ``PoseConfig.refine_check``), or the one that fits the
query's depth (always the ICP refinement). A map's trajectory may come from visual SLAM or motion
capture of the colour camera, so that its poses agree with the colour image; or from depth SLAM on
a sensor whose colour and depth are not registered (7-Scenes: KinectFusion poses, colour and depth
from two cameras), so that its poses agree with the depth. Where the depth's pose is clearly the
closer (``DEPTH_RULE``), the map is read as the depth camera's and the runtime reports the refined
pose; otherwise it reports the colour image's pose (the frame's timestamp is the colour's; a depth
image taken a few milliseconds apart while the camera turns pulls ICP towards another instant).

Held-out keyframes meet candidates farther than ``EXCLUDE_REL`` of the map's median depth (their
sequence neighbours left out), so that they are as far from their candidates as queries are.
Seeded; the figures it was chosen on go into the map header.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from .geometry import rotation_error_deg, translation_error

# The map's poses are read as the depth camera's when the always-refined pose's median rotation
# error against them is below this share of the colour-checked pose's.
DEPTH_RULE = 0.8
MIN_KEYFRAMES = 10          # fewer: not calibrated, the shipped default (colour) applies
MIN_POSES = 6               # held-out keyframes that must give a pose
EXCLUDE_REL = 0.05          # candidates nearer than this share of the map's median depth are left out


def keyframe_view(rmap, k: int, small_intrinsics=None):
    """Keyframe k of a map as the pose stage's ``KeyframeView`` (features, world points, small depth)."""
    from .pose import KeyframeView
    pts, valid = rmap.points(k)
    return KeyframeView(str(rmap.names[k]), np.array(rmap.T_wc[k], dtype=np.float64), rmap.features(k),
                        pts.astype(np.float64), valid.astype(bool), rmap.depth_m(k),
                        small_intrinsics or rmap.small_intrinsics)


def calibrate_map(rmap, depths, frames: int = 20, seed: int = 0, progress=None, conf=None) -> dict:
    """``calibrate_refinement`` of a map (``RelocMap``, in memory or loaded); ``depths(k)``: keyframe
    k's full-resolution depth. ``conf``: the shipped pose configuration (None: ``PoseConfig()``)."""
    from .pose import PoseConfig, scaled
    conf = conf or PoseConfig()
    med = (rmap.header.get("scene") or {}).get("median_depth") or conf.ref_depth
    views = [keyframe_view(rmap, k) for k in range(len(rmap))]
    return calibrate_refinement(views, depths, rmap.intrinsics, scaled(conf, med / conf.ref_depth), med,
                                frames=frames, seed=seed, progress=progress)


def _candidates(T: np.ndarray, k: int, radius: float, n: int = 5) -> list[int]:
    """The n keyframes nearest to keyframe k in pose, farther than ``radius`` and within 60 degrees,
    its sequence neighbours (k-1, k+1) left out."""
    d = np.linalg.norm(T[:, :3, 3] - T[k, :3, 3], axis=1)
    ang = np.array([rotation_error_deg(Tj, T[k]) for Tj in T])
    score = d + ang / 100.0
    idx = np.arange(len(T))
    score[np.abs(idx - k) <= 1] = np.inf
    score[ang > 60] = np.inf
    far = score.copy()
    far[d < radius] = np.inf
    if np.isfinite(far).sum() >= 3:          # a walk that turns on the spot has no far candidates
        score = far
    return [int(j) for j in np.argsort(score)[:n] if np.isfinite(score[j])]


def calibrate_refinement(views: list, depths, intrinsics, conf, median_depth: float, frames: int = 20,
                         seed: int = 0, progress=None) -> dict:
    """``{"instant": "colour" | "depth" | None, ...}`` with its figures (module doc).

    ``views``: every keyframe's ``pose.KeyframeView``; ``depths(k)``: keyframe k's full-resolution
    depth (metres); ``conf``: the pose configuration at the map's scale."""
    from .pose import estimate_pose

    K = len(views)
    if K < MIN_KEYFRAMES:
        return {"instant": None, "reason": f"{K} keyframes (< {MIN_KEYFRAMES}): not calibrated"}
    T = np.stack([np.asarray(v.T_wc, np.float64) for v in views])
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(K, size=min(frames, K), replace=False))
    radius = EXCLUDE_REL * median_depth
    checked, unchecked = replace(conf, refine_check=True), replace(conf, refine_check=False)
    rows = []
    it = pick if progress is None else progress(pick, desc="calibrate pose", total=len(pick))
    for k in it:
        k = int(k)
        cands = [views[j] for j in _candidates(T, k, radius)]
        if not cands:
            continue
        depth = depths(k)
        col = estimate_pose(views[k].features, depth, intrinsics, cands, checked)
        dep = estimate_pose(views[k].features, depth, intrinsics, cands, unchecked)
        if not (col.ok and dep.ok and dep.details.get("icp_refined")):
            continue
        rows.append((rotation_error_deg(col.T_wc, T[k]), rotation_error_deg(dep.T_wc, T[k]),
                     translation_error(col.T_wc, T[k]), translation_error(dep.T_wc, T[k])))
    if len(rows) < MIN_POSES:
        return {"instant": None, "reason": f"{len(rows)} held-out keyframes gave a pose (< {MIN_POSES}): not calibrated"}
    a = np.array(rows)
    med = np.median(a, axis=0)
    depth = med[1] < DEPTH_RULE * med[0]
    return {"instant": "depth" if depth else "colour", "keyframes": len(rows),
            "rotation_deg_colour_checked": round(float(med[0]), 3), "rotation_deg_refined": round(float(med[1]), 3),
            "translation_m_colour_checked": round(float(med[2]), 4), "translation_m_refined": round(float(med[3]), 4),
            "rule": f"depth when the refined pose's median rotation error is below {DEPTH_RULE:g} x the "
                    f"colour-checked pose's"}
