"""The Localizer API on a small real kitchen split: success rates, rescaled queries, bad input."""
from __future__ import annotations

import threading
from dataclasses import replace

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.core.errors import MismatchError
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.inference.onnx_model import resolve_engine
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.mapping.build import build_map
from rgbd_reloc.runtime.retrieval.alpha import auto_alpha
from tolerances import SAME_POSE_ATOL

MAP_IDX = range(0, 150, 5)      # 30 keyframes
QUERY_IDX = range(2, 150, 15)   # 10 queries, each 2 frames from a keyframe (kitchen-easy's spacing)


@pytest.fixture(scope="module")
def kitchen(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    path = tmp_path_factory.mktemp("loc") / "kitchen.map"
    build_map(src.with_indices(MAP_IDX), path, features="xfeat", max_features=1024, calib_frames=10)
    return src, path


@pytest.fixture(scope="module")
def localizer(kitchen):
    return Localizer.from_map(kitchen[1], alpha="auto", topk=3)


def _ok(res, gt, t=0.05, r=5.0) -> bool:
    return res.ok and translation_error(res.pose, gt) <= t and rotation_error_deg(res.pose, gt) <= r


def test_localizes_real_kitchen_queries(kitchen, localizer):
    src, _ = kitchen
    queries = [src[i] for i in QUERY_IDX]
    results = [localizer.localize(q.color(), q.depth(), q.intrinsics) for q in queries]
    success = sum(_ok(r, q.pose) for r, q in zip(results, queries))
    reported = [r for r in results if r.ok]
    assert success >= 9, [(r.status, r.reason) for r in results]
    assert all(_ok(r, q.pose, 0.10, 10.0) for r, q in zip(results, queries) if r.ok)  # nothing wildly wrong
    assert len(reported) >= 9
    r = results[0]
    assert r.status == "ok" and r.reason == "" and r.inliers >= 12 and 0 < r.confidence <= 1
    assert len(r.retrieved) == 3 and r.retrieved[0].startswith("frame-")
    assert {"global_rgb", "global_depth", "retrieval", "local_features", "pose", "total"} <= set(r.timings)
    assert 0.0 <= r.alpha <= 1.0
    assert r.alpha == pytest.approx(auto_alpha(r.query_stats, localizer.calibration), abs=1e-6)
    assert "alpha auto (the map's calibration)" in localizer.describe_runtime()
    checked = [x for x in reported if x.method == "kabsch"]
    assert checked and all(localizer.pose_config.min_depth_fitness <= x.decision["depth_check"]["fitness"] <= 1
                           and 0 <= x.decision["depth_check"]["violation"]
                           <= localizer.pose_config.max_depth_violation for x in checked)
    # The nearest retrieved keyframe of a query 2 frames from a keyframe is that keyframe or its neighbour.
    near = sum(abs(int(r.retrieved[0][-6:]) - q.index) <= 7 for r, q in zip(results, queries))
    assert near >= 8


def test_rescales_a_smaller_query_and_refuses_another_aspect(kitchen, localizer):
    src, _ = kitchen
    q = src[QUERY_IDX[3]]
    small_intr = q.intrinsics.scaled(320, 240)
    color = cv2.resize(q.color(), (320, 240), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(q.depth(), (320, 240), interpolation=cv2.INTER_NEAREST)
    r = localizer.localize(color, depth, small_intr)
    assert _ok(r, q.pose, 0.08, 8.0), (r.status, r.reason)
    wide = q.intrinsics.scaled(640, 360)
    with pytest.raises(ValueError, match="aspect"):
        localizer.localize(np.zeros((360, 640, 3), np.uint8), np.zeros((360, 640), np.float32), wide)


def test_bad_input_is_refused_clearly(kitchen, localizer):
    src, _ = kitchen
    q = src[QUERY_IDX[0]]
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        localizer.localize(q.color().astype(np.float32), q.depth(), q.intrinsics)
    with pytest.raises(ValueError, match="depth must be HxW"):
        localizer.localize(q.color(), q.depth()[:100], q.intrinsics)
    with pytest.raises(ValueError, match="intrinsics say"):
        localizer.localize(q.color()[:200], q.depth()[:200], q.intrinsics)
    # intrinsics no RGB-D camera has: poses lifted with them would be wrong and could look right
    intr = q.intrinsics
    for bad, what in ((replace(intr, fx=intr.fx * 10, fy=intr.fy * 10), "field of view"),
                      (replace(intr, fx=intr.fx / 10, fy=intr.fy / 10), "field of view"),
                      (replace(intr, fy=intr.fy * 3), "fx / fy"), (replace(intr, fx=float("nan")), "not finite"),
                      (replace(intr, cx=-5.0), "principal point")):
        with pytest.raises(ValueError, match=what):
            localizer.localize(q.color(), q.depth(), bad)
    with pytest.raises(ValueError, match="alpha"):
        Localizer.from_map(kitchen[1], alpha=2.0)
    with pytest.raises(MismatchError, match="xfeat"):
        Localizer.from_map(kitchen[1], features="orb")


def test_no_depth_falls_back_and_empty_depth_is_not_a_crash(kitchen, localizer, tmp_path):
    src, _ = kitchen
    q = src[QUERY_IDX[5]]
    # 2D-3D poses rest on the keypoints' pixel positions: a map whose features see the frames at
    # their own size (the shared fixture's calibration chose 480 px, where this query's PnP ends
    # at 3.4 px against the gate's 3.0; mapping/resolution.py records that trade-off). The default
    # top-5 (with the fixture's top-3 it ends at 3.1 px).
    full = build_map(src.with_indices(MAP_IDX), tmp_path / "full.map", features="xfeat", max_features=1024,
                     calib_frames=10, max_side=None)
    r = Localizer.from_map(full, alpha="auto").localize(q.color(), None, q.intrinsics)   # PnP on 2D-3D
    assert r.ok and r.method == "pnp" and _ok(r, q.pose, 0.10, 5.0), (r.status, r.reason)
    assert r.alpha == 1.0                                          # retrieval by colour alone
    r0 = localizer.localize(q.color(), np.zeros_like(q.depth()), q.intrinsics)
    assert r0.status in ("ok", "not_localized")


def test_non_finite_and_negative_depth_count_as_no_measurement(kitchen, localizer):
    """NaN, negative and infinite depth is 0 (invalid) for every stage; the caller's array is left
    as it was, and depth with no valid pixel is no depth."""
    src, _ = kitchen
    q = src[QUERY_IDX[5]]
    d = q.depth()
    bad = d.copy()
    bad[0, :6] = [np.nan, -1.0, np.inf, -np.inf, 2.0, -0.0]
    before = bad.copy()
    got = localizer._depth_in(bad, q.intrinsics)
    assert got.dtype == np.float32 and got[0, :6].tolist() == [0.0, 0.0, 0.0, 0.0, 2.0, 0.0]
    np.testing.assert_array_equal(got[1:], d[1:])
    np.testing.assert_array_equal(bad, before)                     # not written into
    assert localizer._depth_in(np.full_like(d, np.nan), q.intrinsics) is None
    assert localizer._depth_in(-np.ones_like(d), q.intrinsics) is None
    r = localizer.localize(q.color(), bad, q.intrinsics)
    assert r.ok and _ok(r, q.pose, 0.05, 5.0), (r.status, r.reason)


def test_same_answer_from_another_thread(kitchen, localizer):
    src, _ = kitchen
    q = src[QUERY_IDX[2]]
    a = localizer.localize(q.color(), q.depth(), q.intrinsics)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", localizer.localize(q.color(), q.depth(), q.intrinsics)))
    th.start()
    th.join()
    assert a.ok and out["r"].ok
    np.testing.assert_allclose(out["r"].pose, a.pose, atol=SAME_POSE_ATOL)   # seeded: the same frame, the same pose


def test_openvino_engine_gives_the_onnxruntime_poses(kitchen, localizer):
    """The same map and ONNX files under OpenVINO (f32): the same keyframes, inliers within a few,
    poses within 1 mm. With OpenVINO installed (the dev extra, which the test command installs) the
    default engine ``auto`` is OpenVINO, in bf16 where the CPU has it natively."""
    src, path = kitchen
    assert resolve_engine("auto") in ("openvino", "openvino-bf16") and localizer.engine == resolve_engine("auto")
    assert localizer.extractor.model.backend == "openvino" and localizer.extractor.model.engine == localizer.engine
    ort = Localizer.from_map(path, alpha="auto", topk=3, engine="onnxruntime")
    ov = Localizer.from_map(path, alpha="auto", topk=3, engine="openvino")
    assert ort.engine == "onnxruntime" and ort.extractor.model.backend == "onnxruntime"
    assert ov.extractor.model.backend == "openvino"
    with pytest.raises(ValueError, match="unknown engine"):
        Localizer.from_map(path, engine="tensorrt")
    for i in QUERY_IDX[:4]:
        q = src[i]
        a = ort.localize(q.color(), q.depth(), q.intrinsics)
        b = ov.localize(q.color(), q.depth(), q.intrinsics)
        assert a.ok and b.ok, (a.reason, b.reason)
        assert a.retrieved == b.retrieved
        assert abs(a.inliers - b.inliers) <= max(3, 0.02 * a.inliers)
        assert translation_error(a.pose, b.pose) < 1e-3 and rotation_error_deg(a.pose, b.pose) < 0.05
        # the default engine (bf16 on a CPU with native bf16): a few mm from f32, not bit-equal
        c = localizer.localize(q.color(), q.depth(), q.intrinsics)
        assert c.ok and translation_error(a.pose, c.pose) < 0.01 and rotation_error_deg(a.pose, c.pose) < 0.5


def test_parallel_stages_give_the_sequential_answers(kitchen):
    """Features in the worker thread beside retrieval, half of each matching there too: the same
    keyframes and poses as one thread doing everything in turn, on real kitchen queries."""
    src, path = kitchen
    seq = Localizer.from_map(path, alpha="auto", topk=3, parallel=False)
    par = Localizer.from_map(path, alpha="auto", topk=3, parallel=True)
    assert not seq.parallel and par.parallel
    try:
        for i in QUERY_IDX[:5]:
            q = src[i]
            a = seq.localize(q.color(), q.depth(), q.intrinsics)
            b = par.localize(q.color(), q.depth(), q.intrinsics)
            assert a.ok and b.ok, (a.reason, b.reason)
            assert a.retrieved == b.retrieved and a.inliers == b.inliers
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
            assert "local_features_wait" in b.timings and "local_features_wait" not in a.timings
        assert par._worker is not None
    finally:
        par.close()
    assert par._worker is None


def test_a_blank_colour_image_goes_to_the_depth_alone(kitchen):
    """A colour image without structure (a blind camera's sensor noise, grey-level deviation well
    under a quarter level) is not matched: the pose is the depth-only one, the one the pose stage
    gives when told to use depth alone, and results.jsonl says why."""
    from rgbd_reloc.runtime.localizer import BLANK_CONTRAST, blank_colour
    src, path = kitchen
    rng = np.random.default_rng(0)
    loc = Localizer.from_map(path, alpha="auto", topk=3)
    depth_only = Localizer.from_map(path, alpha="auto", topk=3, pose=replace(loc.config.pose, method="icp"))
    try:
        for i in QUERY_IDX[:3]:
            q = src[i]
            color, depth = q.rgbd()
            noise = (2.0 + rng.normal(0.0, 0.4, color.shape)).clip(0, 255).astype(np.uint8)
            r = loc.localize(noise, depth, q.intrinsics)
            assert r.query_stats["contrast"] < BLANK_CONTRAST
            assert blank_colour(noise) and r.method == "icp" and "blank" in r.decision["colour"]
            ref = depth_only.localize(noise, depth, q.intrinsics)
            assert r.ok == ref.ok and r.retrieved == ref.retrieved
            if r.ok:
                np.testing.assert_allclose(r.pose, ref.pose, atol=SAME_POSE_ATOL)
            else:
                assert r.reason.startswith("colour image blank") and ref.reason in r.reason
            # the same frame in colour is matched as ever, and so is it darkened to a few grey levels
            lit = loc.localize(color, depth, q.intrinsics)
            assert lit.method == "kabsch" and "colour" not in lit.decision
            dim = (color.astype(np.float32) * 0.03).round().astype(np.uint8)
            assert not blank_colour(dim) and not blank_colour(color)
    finally:
        loc.close()
        depth_only.close()


def test_localize_frame_gives_localize_s_answers_and_times_the_decode(kitchen, tmp_path):
    """A Frame localized straight from disk (parallel: the worker decodes the colour and goes on to
    its features while the depth is decoded): the poses of localize() on the decoded arrays, with
    'decode' within 'total'; a frame whose colour file is gone raises the reader's error."""

    from rgbd_reloc.runtime.core.errors import FrameError
    src, path = kitchen
    for parallel in (True, False):
        loc = Localizer.from_map(path, alpha="auto", topk=3, parallel=parallel)
        try:
            for i in QUERY_IDX[:3]:
                q = src[i]
                a = loc.localize(q.color(), q.depth(), q.intrinsics)
                b = loc.localize_frame(q)
                assert a.ok and b.ok and a.retrieved == b.retrieved and a.inliers == b.inliers
                np.testing.assert_allclose(b.pose, a.pose, atol=SAME_POSE_ATOL)
                assert 0 < b.timings["decode"] < b.timings["total"] and "decode" not in a.timings
            # the colour file missing: the reader's error, from the worker or from here
            q = src[QUERY_IDX[0]]
            gone = replace(q, color_path=tmp_path / "missing.png")
            with pytest.raises(FrameError, match="not found"):
                loc.localize_frame(gone)
            assert loc.localize_frame(q).ok                  # and the next frame is fine
        finally:
            loc.close()


def test_the_keyframes_that_see_a_pose(kitchen, localizer):
    """``Localizer.views_near``: for a keyframe's own pose, that keyframe first and then others
    within the turn that still shares the view; for the same pose turned half round, only keyframes
    that look that way (the keyframe itself is not among them)."""
    from rgbd_reloc.runtime.core.geometry import se3 as _se3
    from rgbd_reloc.runtime.localizer import NEAR_TURN_DEG
    m = localizer.map
    k = len(m) // 2
    T = np.asarray(m.T_wc[k])
    views = localizer.views_near(T, localizer.topk)
    assert views[0].name == str(m.names[k]) and 2 <= len(views) <= localizer.topk
    assert all(rotation_error_deg(v.T_wc, T) <= NEAR_TURN_DEG for v in views)
    d = [translation_error(v.T_wc, T) for v in views]
    assert d[0] == 0.0 and max(d) < 0.5 * m.median_depth()
    turned = T @ _se3(np.diag([-1.0, 1.0, -1.0]), [0.0, 0.0, 0.0])
    back = localizer.views_near(turned)
    assert str(m.names[k]) not in {v.name for v in back}
    assert all(rotation_error_deg(v.T_wc, turned) <= NEAR_TURN_DEG for v in back)
