"""The pose stage's configuration: thresholds, their scale with the map, the named presets."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..core.errors import InputError
from .icp import IcpConfig, scaled_icp


@dataclass(frozen=True)
class PoseConfig:
    method: str = "auto"                 # auto (features, ICP fallback) | features | icp
    topk: int = 5                        # candidates pooled
    ratio: float = 0.9                   # Lowe ratio for float descriptors
    ratio_binary: float = 0.9            # ... for binary (Hamming) descriptors
    # 3D-3D
    threshold: float = 0.03              # RANSAC-Kabsch inlier threshold (metres)
    ransac_confidence: float = 0.9999
    max_iterations: int = 2000
    refit_rounds: int = 2                # least-squares refits on the inliers after RANSAC
    seed: int = 0
    min_depth_points: int = 12           # fewer lifted query keypoints -> PnP
    # early exit: when the first candidate alone gives a 3D-3D pose with this many unique inlier
    # keypoints and this inlier ratio, the others are not matched (0: always pool every candidate);
    # only when the first two candidates show the same place (``_retrieval_agrees``)
    early_inliers: int = 150
    early_ratio: float = 0.5
    # when at least this share of the query keypoints (and min_depth_points) have depth, only the
    # keypoints that can give a 3D-3D correspondence are matched: query keypoints with depth against
    # keyframe keypoints with a 3D point (about 0.7 of the products on kitchen-hard); with fewer than
    # min_depth_points such matches, all of them again for PnP. Above 1: every keypoint always
    depth_only_share: float = 0.5
    # 2D-3D fallback
    pnp_reprojection_px: float = 6.0
    pnp_iterations: int = 1000
    # refinement: "" | "pnp" | "icp" (depth only) | "joint" (depth and the feature inliers together)
    refine: str = "icp"
    # the keyframes the depth refinement aligns to: "support" (those that supplied feature inliers;
    # after an early exit the first alone) or "all" the candidates
    refine_targets: str = "support"
    # gate (calibrated on map frames with scripts/pose_dev/calibrate_gate.py, docs/pose.md)
    min_correspondences: int = 8
    min_inliers: int = 12                # unique query keypoints among the inliers
    # unique inlier query keypoints / unique matched query keypoints, over every pooled candidate.
    # It measures the descriptor's distinctiveness as much as the pose (the depth check judges the
    # pose): at 0.10 it refused correct SuperPoint poses and decided no XFeat answer; a little lower
    # than this, poses matched at a repeated texture's copy pass (BENCHMARKS.md "Session 16")
    min_inlier_ratio: float = 0.05
    # 2nd principal std of the inlier 3D points (metres at ref_depth: the test scales it with the
    # inliers' own median range, so that a view of a near desk is held to what a view of a wall
    # twice as far would be)
    min_spread: float = 0.15
    # a 3D-3D pose refused only for the spread above is reported when the depth check at it (as the
    # gate tests it) finds at most this share of the query's visible depth crossing keyframe free
    # space and passes the rest of the gate: the depth then confirms what the concentrated features
    # cannot pin down. A share, not a length; None: the spread bound refuses outright (BENCHMARKS.md
    # "Session 27")
    concentrated_max_violation: float | None = 0.01
    max_rmse: float = 0.025              # metres, of the 3D inliers
    pnp_min_inliers: int = 60
    pnp_min_inlier_ratio: float = 0.3
    pnp_min_spread: float = 0.2
    pnp_max_rmse_px: float = 3.0
    max_keyframe_distance: float = 1.5   # metres from the nearest supporting keyframe
    max_keyframe_angle: float = 60.0     # degrees from the nearest supporting keyframe
    # a 3D-3D pose is refused as ambiguous where one candidate keyframe's matches alone give a
    # pose elsewhere (farther than rival_distance, metres at ref_depth, or rival_angle degrees)
    # with at least this share of its unique inliers and the query depth fits there too
    # (``estimate._rival``; the depth check's bounds): a ratio of counts, free of the scene's
    # scale, chosen on the suite and the kitchen with three local-feature models (BENCHMARKS.md
    # "Session 23"). 0: not looked for
    max_rival_ratio: float = 0.7
    # ten RANSAC thresholds: two poses farther apart than this are two places, not one pose's noise
    rival_distance: float = 0.3
    rival_angle: float = 10.0
    # "full": every test below; "inliers": the inlier count alone (the plain baseline, ``pose_preset``)
    gate: str = "full"
    depth_check: bool = True             # also test the query depth against the keyframes' depth
    min_depth_fitness: float = 0.35      # share of query depth points on a keyframe surface
    max_depth_violation: float = 0.08    # share of query depth points in a keyframe's free space
    # a pose the depth check refuses against the candidates is judged once more against them and up
    # to this many more map keyframes, those that best see a camera at that pose
    # (``Localizer.views_near``): retrieval chose the candidates for the query's look, and where
    # the camera turns they may not cover what it sees from its pose (BENCHMARKS.md "Session 24").
    # 0: the candidates alone
    depth_check_views: int = 5
    icp: IcpConfig = field(default_factory=IcpConfig)
    # Scale: every length above (``POSE_LENGTHS``, and ``icp.ICP_LENGTHS``) holds at ``ref_depth``, the
    # median depth of the map frames it was calibrated on (the kitchen-hard map, docs/pose.md), and is
    # multiplied by the range of the scene at hand over ``ref_depth`` (``scaled``): the Localizer
    # takes the map's median keyframe depth (measured at build time, ``localizer.map_scale``); a
    # direct call of ``estimate_pose`` with ``scale`` None takes the query's (``for_query``).
    ref_depth: float = 1.88
    scale: float | None = None
    # the refinement is kept only when it does not move the feature inliers' reprojection in the
    # colour image by more than this (the median error in pixels may grow by this share, plus
    # refine_px): the pose is the colour image's, the depth may be taken at another instant.
    # None: as the map's pose reference says (the Localizer: off for a map whose poses are the
    # depth camera's, map_calibration), on elsewhere
    refine_check: bool | None = None
    refine_rel: float = 0.10
    refine_px: float = 0.25
    # when that check refuses the refinement: the refined pose's camera centre with the rotation
    # that points its rays at the feature inliers ("rotation": in the milliseconds between the two
    # images a turning camera changes its view much more than its position), the feature
    # inliers' reprojection minimised from the refined pose in all six degrees ("pnp"), or the
    # feature pose ("kabsch"). docs/pose.md, session 5
    refused_refinement: str = "rotation"
    # ... and that stands only where the refinement moved the feature inliers' reprojection by at
    # most this multiple of the feature pose's median error (plus refine_px): the mixed pose
    # assumes that the refinement followed the depth's instant, a small turn away; a refinement
    # that moved them much farther found the depth fitting somewhere else, and colour and depth
    # disagree (a ratio of two pixel errors, free of the scene's scale; BENCHMARKS.md "Session
    # 20"). 0: no such bound, as before session 20
    mixed_max_growth: float = 10.0
    # when the refinement is refused and what stands instead (``refused_refinement``) does not meet
    # the colour's bound either, or the refinement moved the pose past icp.max_refine_shift /
    # max_refine_turn, the colour and the depth disagree about the pose: "refuse" reports no feature
    # pose (the depth-only fallback may still answer), "features" the feature pose, as before session
    # 11 (such feature poses were mostly wrong: docs/pose.md, BENCHMARKS.md "Session 11")
    disagreement: str = "refuse"
    # ... and then, of a refused pose whose refinement stayed within those limits: "refinement" gates
    # the refinement (the depth's own pose at the place the colour's keypoints found) as a depth-only
    # pose before any search over places, the search running only when it fails; "search" runs the
    # depth-only search at once, as before session 12 (map calibration keeps that: its choices were
    # made with it). BENCHMARKS.md "Session 12"
    disagreement_fallback: str = "refinement"
    # a depth-only pose is refused where a refused feature attempt with at least the gate's inlier
    # count has fewer than this share of its inliers in front of the camera and inside the image
    # seen from it: the colour image shows what the camera looks at, and a pose turned away from it
    # (the depth of another view fitting) is not the camera's (BENCHMARKS.md "Session 20"). 0: no
    # such check
    depth_only_colour_in_view: float = 0.5


# The PoseConfig fields that are lengths in metres at ``PoseConfig.ref_depth`` (see ``for_query``).
POSE_LENGTHS = ("threshold", "max_rmse", "max_keyframe_distance", "rival_distance")


def scaled(conf: PoseConfig, s: float) -> PoseConfig:
    """``conf`` with every length (``POSE_LENGTHS``, ``icp.ICP_LENGTHS``) multiplied by ``s``, and
    ``scale`` set to ``s`` (so that ``for_query`` leaves it alone)."""
    kw = {k: float(getattr(conf, k)) * s for k in POSE_LENGTHS}
    return replace(conf, icp=scaled_icp(conf.icp, s), scale=float(s), **kw)


# the range of scale factors ``scaled`` is given (a 9 cm to 38 m scene at the reference 1.88 m)
SCALE_RANGE = (0.05, 20.0)


def scale_factor(median_depth: float | None, ref_depth: float) -> float:
    """A scene's median depth over ``ref_depth``, within ``SCALE_RANGE`` (1 when it is not known)."""
    if not median_depth:
        return 1.0
    return float(min(max(float(median_depth) / ref_depth, SCALE_RANGE[0]), SCALE_RANGE[1]))


def _depth_scale_factor(depth: np.ndarray | None, ref_depth: float) -> float:
    """``scale_factor`` of a depth image's median valid depth (1 without valid depth)."""
    if depth is None:
        return 1.0
    # every 4th pixel of every 4th row: the median to well under a percent, 16x fewer pixels
    v = np.asarray(depth)[::4, ::4]
    v = v[v > 0]
    return scale_factor(float(np.median(v)) if len(v) >= 16 else None, ref_depth)


def for_query(conf: PoseConfig, depth: np.ndarray | None) -> PoseConfig:
    """``conf`` scaled to this query's range (``_depth_scale_factor``); unchanged when its scale is
    already fixed (as the Localizer fixes it to the map's)."""
    if conf.scale is not None:
        return conf
    return scaled(conf, _depth_scale_factor(depth, conf.ref_depth))


POSE_PRESETS = ("default", "baseline")


def pose_preset(name: str = "default") -> PoseConfig:
    """A named pose configuration: ``default`` (the product), or ``baseline``: the plain pipeline every
    figure is compared with (RANSAC-Kabsch on the pooled matches, PnP without depth, no refinement,
    no depth-only fallback, a gate of the inlier count alone)."""
    if name == "default":
        return PoseConfig()
    if name == "baseline":
        return PoseConfig(method="features", refine="", gate="inliers", depth_check=False)
    raise InputError(f"unknown pose configuration {name!r}; one of {', '.join(POSE_PRESETS)}")


def with_overrides(conf: PoseConfig, **kw) -> PoseConfig:
    """A copy of ``conf`` with some fields changed (``icp`` may be given as a dict of its fields)."""
    if isinstance(kw.get("icp"), dict):
        kw["icp"] = replace(conf.icp, **kw["icp"])
    return replace(conf, **kw)
