"""Net-AF retrieval: the fused distance, top-k, the thumbnail descriptors on real frames, auto-alpha."""
from __future__ import annotations

import numpy as np
import pytest
from rgbd_reloc.runtime.features.thumbnail import ThumbnailDepth, ThumbnailRGB
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.retrieval.alpha import auto_alpha, calibrate_alpha, close_matrix, degraded_copies, query_stats
from rgbd_reloc.runtime.retrieval.fusion import descriptor_distances, fused_distances, topk, topk_diverse


def _unit_rows(rng, n, d):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_fused_distance_equals_the_definition():
    rng = np.random.default_rng(0)
    M_rgb, M_dep = _unit_rows(rng, 50, 64), _unit_rows(rng, 50, 32)
    Q_rgb, Q_dep = _unit_rows(rng, 4, 64), _unit_rows(rng, 4, 32)
    for a in (0.0, 0.3, 0.5, 1.0):
        ref = np.array([[a * np.linalg.norm(Q_rgb[i] - M_rgb[j]) + (1 - a) * np.linalg.norm(Q_dep[i] - M_dep[j])
                         for j in range(50)] for i in range(4)])
        np.testing.assert_allclose(fused_distances(Q_rgb, Q_dep, M_rgb, M_dep, a), ref, atol=1e-5)
        np.testing.assert_allclose(fused_distances(Q_rgb[1], Q_dep[1], M_rgb, M_dep, a), ref[1], atol=1e-5)
    per_query = np.array([0.0, 0.2, 0.9, 1.0])
    got = fused_distances(Q_rgb, Q_dep, M_rgb, M_dep, per_query)
    for i, a in enumerate(per_query):
        np.testing.assert_allclose(got[i], fused_distances(Q_rgb[i], Q_dep[i], M_rgb, M_dep, a), atol=1e-6)
    with pytest.raises(ValueError, match="alpha"):
        fused_distances(Q_rgb, Q_dep, M_rgb, M_dep, 1.5)
    with pytest.raises(ValueError, match="sizes differ"):
        descriptor_distances(Q_rgb, M_dep)


def test_topk_is_sorted_and_stable():
    d = np.array([0.5, 0.1, 0.3, 0.1, 0.9])
    assert topk(d, 3).tolist() == [1, 3, 2]
    assert topk(d, 10).tolist() == [1, 3, 2, 0, 4]
    assert topk(np.stack([d, d[::-1]]), 2).tolist() == [[1, 3], [1, 3]]


def test_auto_alpha_interpolates_and_trusts_little_depth_little():
    cal = {"log_contrast": [np.log(0.1), np.log(10.0)], "alpha": [0.0, 0.6], "valid_ref": 0.5}
    full = {"valid_depth": 0.9}
    assert auto_alpha({"contrast": 0.01, **full}, cal) == pytest.approx(0.0)
    assert auto_alpha({"contrast": 1.0, **full}, cal) == pytest.approx(0.3)
    assert auto_alpha({"contrast": 100.0, **full}, cal) == pytest.approx(0.6)
    # Half the reference depth validity: the depth weight halves.
    assert auto_alpha({"contrast": 100.0, "valid_depth": 0.25}, cal) == pytest.approx(1 - 0.4 * 0.5)
    assert auto_alpha({"contrast": 100.0, "valid_depth": 0.0}, cal) == pytest.approx(1.0)


def test_calibration_finds_the_informative_branch():
    """Generated descriptors: RGB tells the place apart only at high contrast, depth always a little."""
    rng = np.random.default_rng(1)
    K = 100
    t = np.zeros((K, 4, 4))
    t[:] = np.eye(4)
    t[:, 0, 3] = np.arange(K) * 0.15           # keyframes every 15 cm along a line: neighbours are right
    M_rgb, M_dep = _unit_rows(rng, K, 48), _unit_rows(rng, K, 48)
    samples = []
    for k in range(K):
        for c in (0.05, 50.0):
            nb = k + 1 if k + 1 < K else k - 1  # a query taken between keyframe k and its neighbour
            if c > 1:
                rgb = M_rgb[k] + M_rgb[nb] + 0.1 * rng.standard_normal(48)
            else:
                rgb = rng.standard_normal(48)
            dep = M_dep[k] + 0.6 * M_dep[nb] + 0.4 * rng.standard_normal(48)
            samples.append((k, rgb / np.linalg.norm(rgb), dep / np.linalg.norm(dep), {"contrast": c}))
    cal = calibrate_alpha(M_rgb, M_dep, t, samples, bins=2, exclude_m=0.01)
    assert cal["alpha"][0] <= 0.2 and cal["alpha"][1] >= 0.5
    lo, hi = np.array(cal["scores"])
    assert lo[0] > lo[-1] + 0.1 and hi[-1] > hi[0] + 0.1
    assert cal["log_contrast"][0] < cal["log_contrast"][1]


def test_close_matrix_uses_both_thresholds():
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 3] = 0.29
    T[2, :3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 degrees about x
    c = close_matrix(T)
    assert c[0, 1] and not c[0, 2] and c.diagonal().all()


def test_thumbnail_descriptors_on_real_frames(kitchen_dir):
    src = open_frames(kitchen_dir)
    g_rgb, g_dep = ThumbnailRGB(), ThumbnailDepth()
    a, b, far = src[100], src[102], src[600]
    ca = a.color()
    d_self = descriptor_distances(g_rgb(ca), g_rgb(b.color())[None])[0]
    d_far = descriptor_distances(g_rgb(ca), g_rgb(far.color())[None])[0]
    assert d_self < 0.5 * d_far
    # A global brightness change leaves the RGB thumbnail (zero mean, unit norm) nearly unchanged.
    dim = (ca.astype(np.float32) * 0.4).astype(np.uint8)
    assert descriptor_distances(g_rgb(ca), g_rgb(dim)[None])[0] < 0.05
    dd_near = descriptor_distances(g_dep(a.depth()), g_dep(b.depth())[None])[0]
    dd_far = descriptor_distances(g_dep(a.depth()), g_dep(far.depth())[None])[0]
    assert dd_near < 0.5 * dd_far
    assert g_rgb.sha256 != g_dep.sha256 and len(g_rgb.sha256) == 64


def test_query_stats_and_degraded_copies_on_a_real_frame(kitchen_dir):
    f = open_frames(kitchen_dir)[40]
    color, depth = f.color(), f.depth()
    s = query_stats(color, depth)
    assert 40 < s["brightness"] < 220 and s["contrast"] > 10 and 0.5 < s["valid_depth"] <= 1
    noise = np.clip(2 + np.random.default_rng(0).normal(0, 2, color.shape), 0, 255).astype(np.uint8)
    assert query_stats(noise, None)["contrast"] < 0.5   # sensor noise averages out: no structure
    copies = degraded_copies(color, np.random.default_rng(0))
    contrasts = [query_stats(img, None)["contrast"] for img, _ in copies]
    assert len(copies) >= 6 and min(contrasts) < 0.5 < s["contrast"] / 4 < max(contrasts)
    assert all(img.shape == color.shape and img.dtype == np.uint8 for img, _ in copies)


def test_diverse_topk_passes_over_near_duplicates():
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, 0, 3] = [0.0, 0.02, 0.04, 1.0, 1.03, 2.0]   # two clusters of near-duplicates and a loner
    order = np.array([0, 1, 2, 3, 4, 5])
    assert topk_diverse(order, 3, T).tolist() == [0, 3, 5]
    # Too few distinct places: the passed-over ones fill up, in order.
    assert topk_diverse(order[:3], 3, T).tolist() == [0, 1, 2]
    # Turned by more than the angle: not a duplicate even at the same position.
    T[1, :3, :3] = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert topk_diverse(order, 3, T).tolist() == [0, 1, 3]


def test_the_default_alpha_is_auto_and_a_map_without_calibration_says_what_it_uses(tmp_path, caplog):
    """alpha auto is the default (it wins on every protocol, BENCHMARKS.md "Session 11"); a map
    built without the calibration keeps working with its stored default weight, and says so (the
    calibrated case: tests/test_localizer.py)."""
    import logging

    from rgbd_reloc.runtime import Localizer, build_map
    from rgbd_reloc.runtime.io.demo import demo_dir
    bare = build_map(demo_dir() / "map", tmp_path / "bare", features="sift", global_desc="thumbnail",
                     calibrate=False)
    q = open_frames(demo_dir() / "query")[0]
    with caplog.at_level(logging.WARNING, logger="rgbd_reloc"):
        loc = Localizer.from_map(bare)
    assert loc.alpha == 0.5 and "no auto-alpha calibration" in loc.describe_runtime()
    assert any("alpha auto needs the map's calibration" in m for m in caplog.messages)
    r = loc.localize(q.color(), q.depth(), q.intrinsics)
    assert r.alpha == 0.5
    assert Localizer.from_map(bare, alpha=0.25).alpha == 0.25
