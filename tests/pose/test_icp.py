"""Depth-only pose: small depth images, normals, point-to-plane ICP and its gate on real kitchen depth."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.geometry import (
    backproject_depth,
    rotation_error_deg,
    rotvec_to_R,
    se3,
    translation_error,
)
from rgbd_reloc.runtime.features.base import Features
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig
from rgbd_reloc.runtime.pose.estimate import estimate_pose
from rgbd_reloc.runtime.pose.icp import (
    OWN_CONSTRAINT_SHARE,
    DepthQuery,
    IcpConfig,
    _fit_scores,
    _quick_scores,
    _Stack,
    _target,
    _union_scores,
    align,
    align_many,
    downsample_depth,
    evaluate,
    localize_depth,
    points_and_normals,
    query_points,
    refine_pose,
)
from rgbd_reloc.runtime.pose.view import KeyframeView

INTR = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)


def _plane_depth(intr, n=(0.2, -0.1, -1.0), d=2.0):
    """Depth of the plane n.X + d = 0 seen by the camera (metres)."""
    n = np.asarray(n, float)
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    ray = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    return (-d / (ray @ n)).astype(np.float32), n / np.linalg.norm(n)


def test_downsampled_depth_stays_on_the_plane():
    depth, n = _plane_depth(INTR)
    small, sintr = downsample_depth(depth, INTR, 4)
    assert small.shape == (120, 160) and (sintr.width, sintr.height) == (160, 120)
    P = backproject_depth(small, sintr).reshape(-1, 3)
    # plane n.X + 2 = 0 (n unnormalised above): distances of the lifted small pixels to it
    dist = P @ n + 2.0 / np.linalg.norm((0.2, -0.1, -1.0))
    assert np.abs(dist).max() < 2e-3
    with pytest.raises(ValueError, match="even integer"):
        downsample_depth(depth, INTR, 3)


def test_downsampling_rejects_holes_and_edges():
    depth = np.full((480, 640), 2.0, np.float32)
    depth[:, 320:] = 3.0          # a step edge
    depth[100:104, 100:104] = 0   # a hole covering the centre of one block
    small, _ = downsample_depth(depth, INTR, 4)
    assert small[25, 25] == 0
    assert (small[:, :80] == 2.0).sum() > 0.95 * 120 * 80
    assert set(np.unique(small)) <= {0.0, 2.0, 3.0}


def test_normals_of_a_plane_face_the_camera():
    depth, n = _plane_depth(INTR.scaled(160, 120))
    P, N, valid = points_and_normals(depth, INTR.scaled(160, 120))
    assert valid[1:-1, 1:-1].all() and not valid[0].any()
    normals = N[valid]
    expect = n if (n @ P[60, 80]) < 0 else -n
    assert np.abs(normals @ expect - 1).max() < 1e-6


# --------------------------------------------------------------------------- real kitchen depth

QUERY = 430
NEAR = (424, 436)
FAR = (700, 712, 724)


@pytest.fixture(scope="module")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


def _view(fr):
    small, sintr = downsample_depth(fr.depth(), fr.intrinsics, 4)
    empty = Features.empty(128)
    return KeyframeView(fr.name, fr.pose, empty, np.zeros((0, 3)), np.zeros(0, bool), small, sintr)


@pytest.fixture(scope="module")
def scene(kitchen):
    q = kitchen[QUERY]
    q.pose = q.pose
    return dict(q=q, depth=q.depth(), near=[_view(kitchen[i]) for i in NEAR],
                far=[_view(kitchen[i]) for i in FAR])


def test_icp_recovers_a_perturbed_pose(scene):
    q = scene["q"]
    wrong = se3(rotvec_to_R(np.radians([3.0, -4.0, 2.0])), [0.06, -0.05, 0.04]) @ q.pose
    assert translation_error(wrong, q.pose) > 0.08 and rotation_error_deg(wrong, q.pose) > 4.5
    conf = IcpConfig()
    T = refine_pose(scene["depth"], q.intrinsics, scene["near"], wrong, conf, all_levels=True)
    assert translation_error(T, q.pose) < 0.02 and rotation_error_deg(T, q.pose) < 1.0
    src = query_points(scene["depth"], q.intrinsics, 8)
    targets = [_target(v) for v in scene["near"]]
    before = evaluate(src, targets, wrong, conf.inlier_distance)
    after = evaluate(src, targets, T, conf.inlier_distance)
    assert after["fitness"] > 0.8 > before["fitness"] + 0.3
    assert after["violation"] < 0.02 < before["violation"]


def test_localize_depth_from_the_candidate_poses(scene):
    q = scene["q"]
    r = localize_depth(scene["depth"], q.intrinsics, scene["near"], IcpConfig())
    assert r.ok, r.reason
    assert translation_error(r.T_wc, q.pose) < 0.03 and rotation_error_deg(r.T_wc, q.pose) < 2.0
    assert r.fitness > 0.8 and r.agreeing >= 1


def test_icp_gate_rejects_the_wrong_place(scene):
    q = scene["q"]
    r = localize_depth(scene["depth"], q.intrinsics, scene["far"], IcpConfig())
    assert not r.ok
    assert r.reason.split(" (")[0] in ("depth does not fit the keyframes", "high depth residual",
                                       "depth crosses keyframe free space", "geometry leaves the pose unconstrained")


def test_the_search_reaches_a_query_two_steps_off_the_map_walk(kitchen):
    """Kitchen frame 370 (kitchen-hard-nocolor's query 000370, trusted) against the five keyframes
    retrieval gave it: the nearest, 402, is 0.22 m to its side and 8 degrees turned. The 3x3x3 grid
    alone (``search_reach`` 0) ends 0.6 m off and is refused; the axis offsets at two steps reach it."""
    q = kitchen[370]
    views = [_view(kitchen[i]) for i in (402, 822, 418, 298, 22)]
    near = localize_depth(q.depth(), q.intrinsics, views, IcpConfig())
    assert near.ok, near.reason
    assert translation_error(near.T_wc, q.pose) < 0.04 and rotation_error_deg(near.T_wc, q.pose) < 2.0
    cube = localize_depth(q.depth(), q.intrinsics, views, replace(IcpConfig(), search_reach=0.0))
    assert not cube.ok and translation_error(cube.T_wc, q.pose) > 0.3     # the pose it tested


def test_estimate_pose_uses_icp_without_colour_features(scene):
    q = scene["q"]
    est = estimate_pose(Features.empty(128), scene["depth"], q.intrinsics, scene["near"], PoseConfig())
    assert est.ok and est.method == "icp", est.reason
    assert translation_error(est.T_wc, q.pose) < 0.03
    est = estimate_pose(Features.empty(128), scene["depth"], q.intrinsics, scene["far"], PoseConfig())
    assert not est.ok and est.method == "icp" and est.T_wc is None
    est = estimate_pose(Features.empty(128), np.zeros_like(scene["depth"]), q.intrinsics, scene["near"],
                        PoseConfig())
    assert not est.ok and "no depth" in est.reason


def test_hypotheses_stepped_together_end_as_each_alone(scene):
    """``align_many`` (the depth-only fallback's hypotheses in one projection a step) gives every
    hypothesis the very pose ``align`` gives it alone, and the batched scores are ``evaluate``'s,
    bit for bit: the shared steps change the time, not the answer."""
    q = scene["q"]
    conf = IcpConfig()
    st = _Stack([_target(v) for v in scene["near"] + scene["far"]])
    src = query_points(scene["depth"], q.intrinsics, 16)
    rng = np.random.default_rng(3)
    starts = [se3(rotvec_to_R(np.radians(rng.normal(0, 4, 3))), rng.normal(0, 0.08, 3)) @ q.pose for _ in range(6)]
    starts.append(scene["far"][0].T_wc)          # a start at the wrong place: it converges elsewhere
    for iterations, tol in ((10, conf.tolerance), (4, 0.0)):
        together = align_many(src, st, starts, conf.thresholds[0], iterations, conf.huber, True, tol)
        alone = [align(src, st, T, conf.thresholds[0], iterations, conf.huber, True, tol) for T in starts]
        for a, b in zip(together, alone):
            assert np.array_equal(a, b)
    # the starts ended in different places: the test compares hypotheses that moved apart
    assert max(translation_error(a, q.pose) for a in together) > 0.3 > min(translation_error(a, q.pose) for a in together)
    fs = (conf.free_space_margin, conf.free_space_rel)
    scores = _fit_scores(src, st, together, conf.inlier_distance, fs)
    for s, T in zip(scores, together):
        ev = evaluate(src, st, T, conf.inlier_distance, fs)
        assert s == ev["fitness"] - ev["violation"]
    assert max(scores) > 0.7 and min(scores) < 0.5
    quick = _quick_scores(src, st, together, conf.inlier_distance, fs)
    assert [np.argsort(quick)[-1]] == [np.argsort(scores)[-1]]
    # the same scores against the near and the far keyframes as two stacks (their union)
    parts = [_Stack([_target(v) for v in scene[k]]) for k in ("near", "far")]
    assert _union_scores(src, parts, together, conf.inlier_distance, fs) == scores


def test_a_query_of_one_plane_is_refused_before_any_alignment(scene):
    """The query's own surfaces bound what any alignment can constrain: one wall constrains one
    translation, so the depth-only pose is refused at once (no hypothesis aligned, no pose
    returned); the kitchen query, whose surfaces face every way, is aligned and localized as
    before, and with the bound off (the calibration's relaxed gate) nothing is refused early."""
    q = scene["q"]
    conf = IcpConfig()
    wall, _ = _plane_depth(q.intrinsics, n=(0.05, 0.02, -1.0), d=1.5)
    own_wall = DepthQuery(wall, q.intrinsics, scene["near"]).own_constraint
    own_kitchen = DepthQuery(scene["depth"], q.intrinsics, scene["near"]).own_constraint
    assert own_wall < 1e-6 and own_kitchen > 2 * conf.min_constraint
    r = localize_depth(wall, q.intrinsics, scene["near"], conf)
    assert not r.ok and r.T_wc is None and "own surfaces" in r.reason and "hypotheses" not in r.details
    assert r.details["own_constraint"] == own_wall
    r = localize_depth(scene["depth"], q.intrinsics, scene["near"], conf)
    assert r.ok and r.details["own_constraint"] == own_kitchen
    relaxed = localize_depth(wall, q.intrinsics, scene["near"], replace(conf, min_constraint=0.0))
    assert relaxed.T_wc is not None and relaxed.details["hypotheses"] >= len(scene["near"])
    # the share is of the map's own bound: a bound just above the kitchen's own value refuses it too
    r = localize_depth(scene["depth"], q.intrinsics, scene["near"],
                       replace(conf, min_constraint=1.01 * own_kitchen / OWN_CONSTRAINT_SHARE))
    assert not r.ok and "own surfaces" in r.reason


def _alike_places(kitchen, scene, copied):
    """The kitchen around the query, and a copy of the keyframes numbered ``copied`` at another
    place (turned half round and moved 6 m): two places whose surfaces are alike, as two facing walls
    of one room can be. Returns (M, originals, copies, neighbours): ``neighbours(T)`` gives the
    five keyframes of both places nearest a camera at T, as ``Localizer.views_near`` does."""
    M = se3(rotvec_to_R(np.radians([0.0, 180.0, 0.0])), [6.0, 0.0, 0.0])
    originals = [_view(kitchen[i]) for i in (418, 424, 436, 442)]
    copies = [replace(originals[i], name=f"copy-{originals[i].name}", T_wc=M @ originals[i].T_wc, cache={})
              for i in copied]
    pool = originals + copies

    def neighbours(T, n=5):
        d = [translation_error(v.T_wc, T) + np.radians(rotation_error_deg(v.T_wc, T)) for v in pool]
        return [pool[i] for i in np.argsort(d)[:n] if rotation_error_deg(pool[i].T_wc, T) < 30]

    return M, originals, copies, neighbours


def test_a_rival_place_is_judged_by_the_keyframes_that_see_it(kitchen, scene):
    """Two places alike in depth, and candidates that cover one of them better than the other (as
    retrieval may pick them for the query's look): judged on the candidates alone, the better
    covered place wins, wrongly. With the map's keyframes at both places (``neighbours``) the
    search's second opinion is judged again: where the two places are covered alike, the pose is
    ambiguous and refused; where the right one is the better covered by the map, it is the pose."""
    q = scene["q"]
    conf = IcpConfig()
    # both places in the map alike: refused as ambiguous
    M, originals, copies, neighbours = _alike_places(kitchen, scene, copied=range(4))
    cands = copies + originals[:1]
    alone = localize_depth(scene["depth"], q.intrinsics, cands, conf)
    assert alone.ok and translation_error(alone.T_wc, M @ q.pose) < 0.03            # the copy: wrong
    r = localize_depth(scene["depth"], q.intrinsics, cands, conf, neighbours=neighbours)
    assert not r.ok and "ambiguous" in r.reason, r.reason
    assert abs(r.details["rival_margin_near"]) < conf.min_rival_margin and r.details["rival_keyframes"] == 8
    # the copy place has two keyframes in the map, the query's own four: the right place wins
    M, originals, copies, neighbours = _alike_places(kitchen, scene, copied=range(2))
    cands = copies + originals[:1]
    alone = localize_depth(scene["depth"], q.intrinsics, cands, conf)
    assert alone.ok and translation_error(alone.T_wc, M @ q.pose) < 0.03
    r = localize_depth(scene["depth"], q.intrinsics, cands, conf, neighbours=neighbours)
    assert r.ok, r.reason
    assert translation_error(r.T_wc, q.pose) < 0.03 and rotation_error_deg(r.T_wc, q.pose) < 2.0
    assert "rival" in r.details["source"] and r.details["rival_margin_near"] >= conf.min_rival_margin
    # the second opinion off: no hypothesis at the other place reaches the end (no rival: the margin
    # is the winner's score over -1), nothing is judged again, and the wrong place is reported
    assert alone.details["rival_margin"] < 1.0
    r = localize_depth(scene["depth"], q.intrinsics, cands, replace(conf, second_opinion=False), neighbours=neighbours)
    assert r.details["rival_margin"] > 1.0 and "rival_margin_near" not in r.details
    assert r.ok and translation_error(r.T_wc, M @ q.pose) < 0.03
