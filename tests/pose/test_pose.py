"""The pose stage on real kitchen frames with ground-truth poses: Kabsch, PnP fallback, the gate."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.core.geometry import (
    lift_keypoints,
    rotation_error_deg,
    rotvec_to_R,
    se3,
    transform,
    translation_error,
)
from rgbd_reloc.runtime.core.errors import InputError
from rgbd_reloc.runtime.features.opencv import make_opencv_extractor
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig
from rgbd_reloc.runtime.pose.estimate import _colour_contradicts, estimate_pose, inlier_spread
from rgbd_reloc.runtime.pose.icp import downsample_depth
from rgbd_reloc.runtime.pose.view import KeyframeView

QUERY = 430
NEAR = (416, 422, 438, 444)           # keyframes around the query (4-14 frames away)
FAR = (700, 712, 724, 736)            # keyframes from another part of the kitchen (about 1.9 m away)


@pytest.fixture(scope="module")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


@pytest.fixture(scope="module", params=["sift", "orb"])
def setup(request, kitchen):
    ext = make_opencv_extractor(request.param, 2048)

    def view(i):
        fr = kitchen[i]
        f = ext(fr.color())
        depth = fr.depth()
        P, valid = lift_keypoints(f.keypoints, depth, fr.intrinsics)
        small, sintr = downsample_depth(depth, fr.intrinsics, 4)
        T = fr.pose
        return KeyframeView(fr.name, T, f, transform(T, P), valid, small, sintr)

    q = kitchen[QUERY]
    return dict(name=request.param, query=q, feats=ext(q.color()), depth=q.depth(),
                near=[view(i) for i in NEAR], far=[view(i) for i in FAR])


def _err(T, gt):
    gt = gt
    return translation_error(T, gt), rotation_error_deg(T, gt)


def test_kabsch_pose_within_tolerance(setup):
    q = setup["query"]
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], PoseConfig())
    assert est.ok, est.reason
    assert est.method == "kabsch" and est.reason == ""
    te, re = _err(est.T_wc, q.pose)
    assert te < 0.05 and re < 3.0
    assert est.inliers >= 30 and 0 < est.confidence <= 1
    assert est.num_correspondences >= est.inliers
    assert set(est.support) <= {v.name for v in setup["near"]}
    assert {"match", "kabsch"} <= set(est.timings)


def test_pooling_beats_or_equals_the_single_nearest_keyframe(setup):
    q = setup["query"]
    conf = PoseConfig(early_inliers=0)        # pool every candidate
    one = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"][:1], conf)
    pooled = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], conf)
    assert pooled.inliers > one.inliers
    assert len(pooled.support) >= 2


def test_gate_rejects_candidates_from_elsewhere(setup):
    q = setup["query"]
    conf = PoseConfig(method="features")
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["far"], conf)
    assert not est.ok and est.T_wc is None
    assert est.reason.split(" (")[0] in ("too few matches", "low inliers", "low inlier ratio",
                                         "inliers too concentrated", "high residual",
                                         "no consistent pose", "pose disagrees with its supporting keyframes")


def test_gate_rejects_elsewhere_also_with_the_depth_fallback(setup):
    q = setup["query"]
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["far"], PoseConfig())
    assert not est.ok and est.T_wc is None
    assert "depth-only" in est.reason


def test_pnp_fallback_without_query_depth(setup):
    q = setup["query"]
    est = estimate_pose(setup["feats"], None, q.intrinsics, setup["near"], PoseConfig())
    assert est.method == "pnp"
    te, re = _err(est.T_attempt, q.pose)
    assert te < 0.08 and re < 3.0
    # the PnP gate's reprojection bound (3 px, calibrated with XFeat) passes SIFT here; ORB's
    # coarser keypoints (3.6 px) are refused, with the reason
    if setup["name"] == "sift":
        assert est.ok, est.reason
    else:
        assert est.ok or est.reason.startswith("high reprojection error")


def test_pnp_fallback_when_query_depth_is_too_sparse(setup):
    q = setup["query"]
    sparse = np.zeros_like(setup["depth"])
    sparse[:8] = setup["depth"][:8]          # a strip of depth at the top only
    est = estimate_pose(setup["feats"], sparse, q.intrinsics, setup["near"], PoseConfig(method="features"))
    assert est.method == "pnp"
    te, re = _err(est.T_attempt, q.pose)
    assert te < 0.08 and re < 3.0
    assert est.ok or (setup["name"] == "orb" and est.reason.startswith("high reprojection error"))


def test_no_features_no_depth_gives_a_reason(setup):
    q = setup["query"]
    est = estimate_pose(setup["feats"].subset(slice(0, 0)), None, q.intrinsics, setup["near"], PoseConfig())
    assert not est.ok and "no local features" in est.reason
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, [], PoseConfig())
    assert not est.ok and est.reason == "no candidate keyframes"


def test_depth_of_the_wrong_size_is_refused(setup):
    q = setup["query"]
    with pytest.raises(ValueError, match="intrinsics say 640x480"):
        estimate_pose(setup["feats"], setup["depth"][:100], q.intrinsics, setup["near"], PoseConfig())


def test_estimate_is_deterministic(setup):
    q = setup["query"]
    a = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], PoseConfig())
    b = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], PoseConfig())
    assert np.array_equal(a.T_wc, b.T_wc) and a.inliers == b.inliers


def test_inlier_spread_is_small_for_a_line_and_large_for_a_plane():
    rng = np.random.default_rng(0)
    line = np.outer(rng.uniform(-1, 1, 200), [1.0, 0.5, 0.2]) + 0.001 * rng.normal(size=(200, 3))
    plane = np.c_[rng.uniform(-0.5, 0.5, (200, 2)), np.zeros(200)]
    plane = transform(se3(rotvec_to_R([0.3, 0.2, 0.1]), [1, 2, 3]), plane)
    assert inlier_spread(line) < 0.01
    assert 0.2 < inlier_spread(plane) < 0.35


def test_keyframe_view_refuses_inconsistent_arrays(setup):
    kf = setup["near"][0]
    with pytest.raises(ValueError, match="keypoints but points_w"):
        KeyframeView(kf.name, kf.T_wc, kf.features, kf.points_w[:-1], kf.valid, kf.depth, kf.depth_intrinsics)
    with pytest.raises(ValueError, match="its intrinsics say 160x120"):
        KeyframeView(kf.name, kf.T_wc, kf.features, kf.points_w, kf.valid, kf.depth[:-1], kf.depth_intrinsics)


def test_early_exit_matches_one_keyframe_when_it_is_enough(setup):
    """A strong first candidate ends matching there: fewer correspondences, the same pose within mm."""
    q = setup["query"]
    full = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], PoseConfig(early_inliers=0))
    early = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"],
                          PoseConfig(early_inliers=30, early_ratio=0.2))
    assert full.ok and early.ok, (full.reason, early.reason)
    assert full.details["early_exit"] == 0 and early.details["early_exit"] == 1
    assert set(early.support) == {setup["near"][0].name}
    assert early.num_correspondences < full.num_correspondences
    te, re = _err(early.T_wc, q.pose)
    assert te < 0.05 and re < 3.0
    assert translation_error(early.T_wc, full.T_wc) < 0.02


def test_early_exit_falls_back_to_pooling_when_the_first_keyframe_is_weak(setup):
    """An unreachable bar: every candidate is matched, and the result equals plain pooling."""
    q = setup["query"]
    full = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], PoseConfig(early_inliers=0))
    tried = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"],
                          PoseConfig(early_inliers=100000))
    assert tried.details["early_exit"] == 0
    assert tried.num_correspondences == full.num_correspondences
    assert np.allclose(tried.T_attempt, full.T_attempt)


def test_refinement_aligns_to_the_supporting_keyframes(setup):
    """After an early exit the depth refinement aligns to the first keyframe alone ("support"),
    "all" to every candidate: both refine (the ICP moved the pose) and agree within 1 cm, each
    within 5 cm / 3 deg of the ground truth; the depth check still sees every candidate."""
    q = setup["query"]
    conf = PoseConfig(early_inliers=30, early_ratio=0.2, refine_check=False)
    sup = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], conf)
    every = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"],
                          replace(conf, refine_targets="all"))
    for est in (sup, every):
        assert est.ok and est.details["early_exit"] == 1 and est.details.get("icp_refined") == 1, est.reason
        te, re = _err(est.T_wc, q.pose)
        assert te < 0.05 and re < 3.0
        assert "depth_fitness" in est.details
    assert translation_error(sup.T_wc, every.T_wc) < 0.01
    with pytest.raises(ValueError, match="refine_targets"):
        estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], replace(conf, refine_targets="one"))


def _scaled_world(setup, s: float):
    """The query and its candidates in a world s times the size: points, depth and translations."""
    def scale_T(T):
        T = np.array(T, np.float64)
        T[:3, 3] *= s
        return T
    views = [KeyframeView(v.name, scale_T(v.T_wc), v.features, np.asarray(v.points_w) * s, v.valid,
                          np.asarray(v.depth) * s, v.depth_intrinsics) for v in setup["near"]]
    return views, setup["depth"] * s, scale_T(setup["query"].pose)


@pytest.mark.parametrize("s", [0.3, 3.0])
def test_the_same_decision_at_another_scale(setup, s):
    """A desk (0.3x the kitchen) or a hall (3x): every tolerance follows the scene's range, so the
    pose passes the gate there too and its error is the kitchen's, scaled (within 2 cm at the
    kitchen's range: depth-edge tests in lifting and the ICP's noise weights are the sensor's, not scaled)."""
    q = setup["query"]
    # the feature pose at each scale: where the colour check's pixel bounds meet the unscaled sensor
    # noise (0.3x) the default would answer from the depth alone (the disagreement test below)
    conf = PoseConfig(disagreement="features")
    ref = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], conf)
    views, depth, gt = _scaled_world(setup, s)
    est = estimate_pose(setup["feats"], depth, q.intrinsics, views, conf)
    assert ref.ok and est.ok, (ref.reason, est.reason)
    assert abs(est.details["keyframe_distance"] / s - ref.details["keyframe_distance"]) < 0.03
    te, re = _err(est.T_wc, gt)
    te0, re0 = _err(ref.T_wc, q.pose)
    assert abs(te / s - te0) < 0.02 and abs(re - re0) < 0.5, (te / s, te0, re, re0)
    assert abs(est.spread / s - ref.spread) < 0.01 * ref.spread + 1e-3


def _turned_depth(setup, degrees: float) -> np.ndarray:
    """The query depth as a camera turned by ``degrees`` about its y axis would have seen it."""
    intr = setup["query"].intrinsics
    d = setup["depth"]
    v, u = np.nonzero(d > 0)
    z = d[v, u].astype(np.float64)
    P = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], 1)
    R = rotvec_to_R(np.radians([0.0, degrees, 0.0]))
    Pc = P @ R.T
    uu = np.rint(intr.fx * Pc[:, 0] / Pc[:, 2] + intr.cx).astype(int)
    vv = np.rint(intr.fy * Pc[:, 1] / Pc[:, 2] + intr.cy).astype(int)
    ok = (uu >= 0) & (uu < intr.width) & (vv >= 0) & (vv < intr.height)
    warped = np.zeros_like(d)
    order = np.argsort(-Pc[ok, 2])                      # far first, so that the nearest is written last
    warped[vv[ok][order], uu[ok][order]] = Pc[ok, 2][order].astype(np.float32)
    return np.where(warped > 0, warped, cv2.dilate(warped, np.ones((3, 3), np.uint8)))


def test_a_refinement_the_colour_image_disagrees_with_is_not_reported(setup):
    """Depth taken while the camera turned (the query depth warped by 1.5 degrees): ICP follows the
    depth's instant; the feature inliers' reprojection in the colour image says so, and the
    reported pose is the colour's, nearer the ground truth than the refined one."""
    q = setup["query"]
    intr = q.intrinsics
    warped = _turned_depth(setup, 1.5)
    # (where no mixed pose meets the colour's bound either, the default reports no feature pose:
    # the next test; here that case reports the feature pose, as it did before session 11)
    checked = estimate_pose(setup["feats"], warped, intr, setup["near"], PoseConfig(disagreement="features"))
    unchecked = estimate_pose(setup["feats"], warped, intr, setup["near"], PoseConfig(refine_check=False))
    assert checked.ok and unchecked.ok, (checked.reason, unchecked.reason)
    assert checked.details["refine_why"].startswith("refused")
    assert unchecked.details["icp_refined"] == 1
    assert _err(checked.T_wc, q.pose)[1] < _err(unchecked.T_wc, q.pose)[1]
    # reported: the colour image's own pose (PnP from the refined one) or the feature pose
    assert checked.details["reprojection_mixed_px"] < checked.details["reprojection_refined_px"]
    kabsch = estimate_pose(setup["feats"], warped, intr, setup["near"],
                           PoseConfig(refine_check=True, refused_refinement="kabsch"))
    assert kabsch.ok and kabsch.details["icp_refined"] == 0


def test_colour_and_depth_that_no_pose_reconciles_give_no_feature_pose(setup):
    """When the depth refinement is refused and no mixed pose meets the colour's bound either (here
    a bound below the feature pose's own reprojection), or the refinement moves the pose past its
    limits, the feature pose is not reported: the colour and the depth disagree about it
    (``PoseConfig.disagreement``; "features" reports it, as before)."""
    q = setup["query"]
    warped = _turned_depth(setup, 1.5)
    strict = PoseConfig(method="features", refine_rel=0.0, refine_px=-0.5)
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], strict)
    assert not est.ok and est.T_wc is None and est.T_attempt is not None
    assert est.reason.startswith("colour and depth disagree about the pose") and "refused" in est.reason
    old = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], replace(strict, disagreement="features"))
    assert old.ok and old.details["icp_refined"] == 0
    np.testing.assert_array_equal(old.T_wc, est.T_attempt)
    moved = replace(PoseConfig(method="features", depth_check=False),
                    icp=replace(PoseConfig().icp, max_refine_shift=1e-5, max_refine_turn=1e-3))
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], moved)
    assert not est.ok and "moved the pose" in est.reason
    # with the depth-only fallback (method "auto", the default) the frame whose feature pose is so
    # refused is answered from the depth: within 5 cm / 5 deg, at the depth's instant (1.5 degrees
    # from the colour's)
    auto = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], replace(strict, method="auto"))
    t, a = _err(auto.T_wc, q.pose)
    assert auto.ok and auto.method == "icp" and t < 0.05 and a < 5.0
    # the defaults' own bound is met by the refined centre with the colour's rotation, within
    # 5 cm / 5 deg too
    default = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], PoseConfig())
    t, a = _err(default.T_wc, q.pose)
    assert default.ok and default.details["refine_why"].startswith("refused") and t < 0.05 and a < 5.0


def test_a_disagreeing_frame_takes_the_depth_refinement_before_any_search(setup):
    """Colour and depth disagree at a place the colour's keypoints settled: the depth's own pose
    there (the refinement) is gated as a depth-only pose, with no search over hypotheses; the
    search runs where there is no such pose (a refinement refused for moving too far) or where it
    fails the depth-only gate."""
    q = setup["query"]
    warped = _turned_depth(setup, 1.5)
    strict = PoseConfig(refine_rel=0.0, refine_px=-0.5)            # no mixed pose meets the bound
    feat = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], replace(strict, method="features"))
    assert not feat.ok and feat.details["T_depth"] is not None
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], strict)
    assert est.ok and est.method == "icp", est.reason
    assert est.details["source"] == "the depth refinement" and est.details["hypotheses"] == 1
    np.testing.assert_array_equal(est.T_wc, feat.details["T_depth"])
    t, a = _err(est.T_wc, q.pose)
    assert t < 0.05 and a < 5.0
    assert est.information is not None and np.linalg.eigvalsh(est.information)[0] > 0
    # "search" (map calibration's setting) runs the depth-only search at once, as before session 12
    searched = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"],
                             replace(strict, disagreement_fallback="search"))
    assert searched.method == "icp" and "source" not in searched.details and searched.details["hypotheses"] > 1
    with pytest.raises(InputError, match="disagreement_fallback"):
        estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], replace(strict, disagreement_fallback="x"))
    # a refinement refused for moving too far leaves no depth pose at the place: the search runs
    moved = replace(strict, icp=replace(strict.icp, max_refine_shift=1e-5, max_refine_turn=1e-3))
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], moved)
    assert est.method == "icp" and "source" not in est.details and est.details["hypotheses"] > 1
    # ... and so it does where the refinement fails the depth-only gate (here a fitness no pose has)
    unfit = replace(strict, icp=replace(strict.icp, min_fitness=1.01))
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], unfit)
    assert not est.ok and est.details["icp"]["hypotheses"] > 1
    with pytest.raises(InputError, match="disagreement"):
        estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], PoseConfig(disagreement="maybe"))


def test_no_mixed_pose_where_the_refinement_moved_the_colour_far(setup):
    """The mixed pose (the refined centre with the colour's rotation) stands only where the
    refinement moved the feature inliers' reprojection by at most ``mixed_max_growth`` times the
    feature pose's error: the depth warped by 1.5 degrees grows it a few times, which the default
    bound takes; a bound under that growth leaves colour and depth disagreeing, with the figures."""
    q = setup["query"]
    warped = _turned_depth(setup, 1.5)
    conf = PoseConfig(method="features")
    mixed = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], conf)
    assert mixed.ok and "reprojection_mixed_px" in mixed.details, mixed.reason
    growth = mixed.details["reprojection_refined_px"] / mixed.details["reprojection_px"]
    assert 1.0 < growth < conf.mixed_max_growth
    t, a = _err(mixed.T_wc, q.pose)
    assert t < 0.05 and a < 5.0
    tight = replace(conf, mixed_max_growth=0.5 * growth, refine_px=0.0)
    est = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], tight)
    assert not est.ok and est.T_wc is None and est.details["T_depth"] is not None
    assert est.reason.startswith("colour and depth disagree about the pose") and "no mixed pose" in est.reason
    assert "reprojection_mixed_px" not in est.details
    # 0: no such bound, the mixed pose as before
    off = estimate_pose(setup["feats"], warped, q.intrinsics, setup["near"], replace(conf, mixed_max_growth=0.0))
    assert off.ok and "reprojection_mixed_px" in off.details
    np.testing.assert_array_equal(off.T_wc, mixed.T_wc)


def test_the_colour_vetoes_a_depth_only_pose_turned_away_from_it(setup):
    """A feature attempt the depth check refuses (here a fitness bound no pose meets) leaves the
    answer to the depth-only fallback, which the colour's inliers then vet: a correct depth-only pose
    sees them all in view; the same pose turned 180 degrees about the camera's vertical axis (as a
    desk seen from its far side) sees none and is refused, with the share in the reason."""
    q = setup["query"]
    conf = PoseConfig(min_depth_fitness=1.01)
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], conf)
    assert est.ok and est.method == "icp", est.reason
    t, a = _err(est.T_wc, q.pose)
    assert t < 0.05 and a < 5.0
    feat = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], replace(conf, method="features"))
    assert not feat.ok and feat.inliers >= conf.min_inliers
    assert _colour_contradicts(est.T_wc, feat, q.intrinsics, conf) == ""
    flipped = est.T_wc @ se3(rotvec_to_R(np.radians([0.0, 180.0, 0.0])), np.zeros(3))
    why = _colour_contradicts(flipped, feat, q.intrinsics, conf)
    assert why.startswith("the colour contradicts the depth-only pose: 0 %")
    assert _colour_contradicts(flipped, feat, q.intrinsics, replace(conf, depth_only_colour_in_view=0.0)) == ""
    # a feature attempt under the gate's inlier count is no evidence against it
    assert _colour_contradicts(flipped, feat, q.intrinsics, replace(conf, min_inliers=feat.inliers + 1)) == ""


def _moved_copy(view: KeyframeView, M: np.ndarray, name: str) -> KeyframeView:
    """``view`` as a copy of its place elsewhere: the same image, its pose and points moved by M
    (a repeated structure: the same keypoints and depth at another place of the map)."""
    return KeyframeView(name, M @ view.T_wc, view.features, transform(M, view.points_w), view.valid,
                        view.depth, view.depth_intrinsics)


def _partly_seen(view: KeyframeView, keep: float) -> KeyframeView:
    """``view`` (renamed) whose small depth image keeps only its left ``keep`` share of columns: a
    candidate that saw only part of what the query sees."""
    d = np.array(view.depth, copy=True)
    d[:, int(keep * d.shape[1]):] = 0
    return KeyframeView("part-" + view.name, view.T_wc, view.features, view.points_w, view.valid, d,
                        view.depth_intrinsics)


def test_the_depth_check_refused_by_the_candidates_asks_the_keyframes_near_the_pose(setup):
    """Candidates whose depth covers a quarter of their view: at the right pose the query's depth
    fits them too little, and the depth check refuses. Judged again with the map keyframes that see
    the camera at that pose (here the same four frames, whole), it fits and the pose is reported,
    with the candidates' own figures; keyframes from another part of the kitchen add no surface
    the query sees and the refusal stands; ``depth_check_views`` 0 asks none."""
    q = setup["query"]
    cands = [_partly_seen(v, 0.25) for v in setup["near"]]
    conf = PoseConfig(method="features", refine="")
    asked = []

    def near(T, n):
        asked.append(n)
        return setup["near"][:n]

    alone = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, conf)
    assert not alone.ok and alone.reason.startswith("query depth does not fit the keyframes"), alone.reason
    f0 = alone.details["depth_fitness"]
    assert f0 < conf.min_depth_fitness and "depth_views" not in alone.details
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, conf, neighbours=near)
    assert est.ok, est.reason
    te, re = _err(est.T_wc, q.pose)
    assert te < 0.05 and re < 3.0
    dv = est.details["depth_views"]
    assert dv["keyframes"] == [v.name for v in setup["near"]] and dv["candidates_fitness"] == round(f0, 4)
    assert est.details["depth_fitness"] >= max(2 * f0, conf.min_depth_fitness)
    assert asked == [conf.depth_check_views + len(cands)]
    elsewhere = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, conf,
                              neighbours=lambda T, n: setup["far"][:n])
    assert not elsewhere.ok and elsewhere.reason.startswith("query depth does not fit the keyframes")
    assert elsewhere.details["depth_fitness"] == pytest.approx(f0, abs=0.02)
    off = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, replace(conf, depth_check_views=0),
                        neighbours=near)
    assert not off.ok and "depth_views" not in off.details and len(asked) == 1


def test_concentrated_inliers_are_reported_where_the_depth_confirms_them(setup):
    """The query's keypoints cut to the middle quarter of the image: the inliers are too concentrated
    for the spread bound, yet the depth check at the pose finds almost none of the query's depth in
    the keyframes' free space, and the pose is reported (right within 5 cm and 3 degrees) with what
    waived the bound; with the waiver off, or a violation bound below the pose's, it is refused for
    its spread as before."""
    q = setup["query"]
    W, H = q.intrinsics.width, q.intrinsics.height
    kp = setup["feats"].keypoints
    middle = setup["feats"].subset((np.abs(kp[:, 0] - W / 2) < W / 8) & (np.abs(kp[:, 1] - H / 2) < H / 8))
    conf = PoseConfig(method="features")
    est = estimate_pose(middle, setup["depth"], q.intrinsics, setup["near"], conf)
    assert est.ok, est.reason
    te, re = _err(est.T_wc, q.pose)
    assert te < 0.05 and re < 3.0
    w = est.details["spread_waived"]
    assert w["spread"] < w["bound"] and w["violation"] <= conf.concentrated_max_violation
    off = estimate_pose(middle, setup["depth"], q.intrinsics, setup["near"],
                        replace(conf, concentrated_max_violation=None))
    assert not off.ok and off.reason.startswith("inliers too concentrated"), off.reason
    assert "spread_waived" not in off.details
    strict = estimate_pose(middle, setup["depth"], q.intrinsics, setup["near"],
                           replace(conf, concentrated_max_violation=w["violation"] / 2))
    assert not strict.ok and strict.reason.startswith("inliers too concentrated"), strict.reason


def test_a_copy_of_the_place_elsewhere_makes_the_pose_ambiguous(setup):
    """Two candidates of the query's place and a copy of a third 2 m away and turned 162 degrees (a
    room's symmetric half): whichever place the pooled matches gather at, one keyframe's matches
    alone put the camera at the other with about as many inliers, and the pose is refused as
    ambiguous with the rival's figures; without the copy no rival comes near, and
    ``max_rival_ratio`` 0 looks for none."""
    q = setup["query"]
    M = se3(rotvec_to_R(np.array([0.0, np.pi * 0.9, 0.0])), np.array([2.0, 0.0, 0.5]))
    cands = [setup["near"][0], setup["near"][2], _moved_copy(setup["near"][1], M, "copy")]
    conf = PoseConfig(method="features", early_inliers=0)
    est = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, conf)
    assert not est.ok and est.T_wc is None and est.reason.startswith("ambiguous: keyframe"), est.reason
    r = est.details["rival"]
    assert r["ratio"] >= conf.max_rival_ratio and r["angle"] > 100 and r["distance"] > 1.0
    assert r["keyframe"] in {c.name for c in cands}
    assert r["fitness"] >= conf.min_depth_fitness and not r["ruled_out"]   # the depth fits the copy too
    # the same candidates with the rival not looked for: a pose is reported, at one of the places
    off = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands, replace(conf, max_rival_ratio=0.0))
    assert off.ok and "rival" not in off.details
    # a copy whose depth differs (its surfaces 1.5 times as far): the depth tells the places apart,
    # the rival is ruled out and the pose at the query's place reported
    c = cands[2]
    deeper = KeyframeView(c.name, c.T_wc, c.features, c.points_w, c.valid, np.asarray(c.depth) * 1.5,
                          c.depth_intrinsics)
    told = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, cands[:2] + [deeper], conf)
    assert told.ok and told.details["rival"]["ruled_out"], told.reason
    te, re = _err(told.T_wc, q.pose)
    assert te < 0.05 and re < 3.0
    # the query's own place alone: any rival is far weaker than the pose
    near = estimate_pose(setup["feats"], setup["depth"], q.intrinsics, setup["near"], conf)
    assert near.ok, near.reason
    assert near.details.get("rival") is None or near.details["rival"]["ratio"] < 0.5 * conf.max_rival_ratio
