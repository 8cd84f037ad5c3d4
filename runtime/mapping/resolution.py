"""The resolution a map's learned local features are seen at, chosen on the map's own keyframes.

3D-3D poses take their metric accuracy from the depth, not from the keypoints' sub-pixel positions,
so a map may often be matched at a lower resolution than its frames' own, for a fraction of the
network's cost (XFeat's time grows with the pixel count; BENCHMARKS.md, "Session 7"). Whether it
can is a property of the scene and the camera, so ``choose_side`` asks the map's keyframes:
held-out keyframes are localized against their nearest other keyframes (as ``calibrate`` does),
with their colour as it is and darkened, by the product's pose stage and by the plain baseline
(whose inlier-count gate feels fewer or worse keypoints first), once with the features at the
frames' size and once at ``AUTO_SIDE``; the smaller size is chosen only where it gives no fewer
correct poses in all. The same keyframes without depth (2D-3D poses, which rest on the keypoints'
pixel positions) are counted too and recorded, not decided on: the protocols this choice is made
for all have depth, and on the kitchen a 480-pixel map gives fewer of them (BENCHMARKS.md,
"Session 7"); a map for queries that may come without depth is built with ``max_side=None``. The
candidate is a pixel count of the image, not a length in the scene: the same rule holds for a desk
and a hall.
"""
from __future__ import annotations

import numpy as np

from ..core.geometry import rotation_error_deg, translation_error

# The one smaller size tried: the longer side in pixels. 320 lost a point on kitchen-hard that
# forty held-out keyframes cannot show (BENCHMARKS.md, "Session 7"), so it is not tried.
AUTO_SIDE = 480


SIDE_FRAMES = 40            # held-out keyframes of the comparison


def candidate_side(width: int, height: int) -> int | None:
    """The smaller size worth trying for frames of this size (None: they are no larger than it)."""
    return AUTO_SIDE if max(int(width), int(height)) > AUTO_SIDE else None


def choose_side(full_views: list, small_views: list, frames, intrinsics, extract_full, extract_small, confs,
                median_depth: float, side: int, n: int = SIDE_FRAMES, seed: int = 0, progress=None) -> dict:
    """``{"max_side": side or None, ...}``: ``side`` when the held-out keyframes give at least as
    many correct poses with the features at ``side`` as at the frames' size, with the counts.

    ``full_views`` / ``small_views``: every keyframe's ``KeyframeView`` with its features at the
    frames' size / at ``side``; ``frames(k)``: keyframe k's (colour, depth) at full resolution;
    ``extract_*``: the two extractors (for the darkened copies); ``confs``: the pose configurations
    at the map's scale (the product's and the baseline). A pose is correct within 5 cm (at the map's
    scale) and 5 degrees of the keyframe's own pose. The counts are per configuration, as recorded
    and darkened."""
    from ..io.illumination import dark_modify
    from ..pose.estimate import estimate_pose
    from .calibrate import EXCLUDE_REL, MIN_KEYFRAMES, _candidates

    K = len(full_views)
    if K < MIN_KEYFRAMES:
        return {"max_side": None, "reason": f"{K} keyframes (< {MIN_KEYFRAMES}): not tried"}
    s = confs[0].scale or 1.0
    T = np.stack([v.T_wc for v in full_views])
    rng = np.random.default_rng([seed, 47])
    pick = np.sort(rng.choice(K, size=min(n, K), replace=False))
    good = {"full": [0] * (2 * len(confs)), "small": [0] * (2 * len(confs))}   # per conf: recorded, darkened
    # the same keyframes without their depth (2D-3D poses, within 10 cm): recorded, not decided on
    no_depth = {"full": 0, "small": 0}
    tried = 0
    it = pick if progress is None else progress(pick, desc="calibrate resolution", total=len(pick))
    for k in it:
        k = int(k)
        near = _candidates(T, k, EXCLUDE_REL * median_depth)
        if not near:
            continue
        tried += 1
        color, depth = frames(k)
        dark = dark_modify(color, rng)[0]
        for name, views, extract in (("full", full_views, extract_full), ("small", small_views, extract_small)):
            cands = [views[j] for j in near]
            for i, feats in enumerate((views[k].features, extract(dark))):
                for c, conf in enumerate(confs):
                    est = estimate_pose(feats, depth, intrinsics, cands, conf)
                    good[name][2 * c + i] += bool(est.ok and translation_error(est.T_wc, T[k]) <= 0.05 * s
                                                  and rotation_error_deg(est.T_wc, T[k]) <= 5.0)
            est = estimate_pose(views[k].features, None, intrinsics, cands, confs[0])
            no_depth[name] += bool(est.ok and translation_error(est.T_wc, T[k]) <= 0.10 * s
                                   and rotation_error_deg(est.T_wc, T[k]) <= 5.0)
    chosen = side if tried and sum(good["small"]) >= sum(good["full"]) else None
    return {"max_side": chosen, "candidate": int(side), "held_out": tried,
            "correct_full": good["full"], "correct_small": good["small"],
            "correct_without_depth": [no_depth["full"], no_depth["small"]],
            "rule": f"{side} px when its held-out keyframes (as recorded and darkened, by the pose stage and "
                    "the baseline) give no fewer correct poses in all than the frames' own size"}
