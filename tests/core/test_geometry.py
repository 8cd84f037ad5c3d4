"""Geometry core: SE(3)/quaternions, lifting, Kabsch and RANSAC-Kabsch (property tests)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rgbd_reloc.runtime.core import geometry
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.geometry import (
    R_from_quat,
    backproject_depth,
    interpolate_pose,
    inv_se3,
    kabsch,
    lift_keypoints,
    project,
    quat_from_R,
    ransac_iterations,
    ransac_kabsch,
    read_tum_trajectory,
    rotation_error_deg,
    rotvec_to_R,
    se3,
    transform,
    translation_error,
    write_tum_trajectory,
)

INTR = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)


def random_pose(rng, max_angle=np.pi, max_t=3.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return se3(rotvec_to_R(axis * rng.uniform(0, max_angle)), rng.uniform(-max_t, max_t, 3))


def test_quaternion_round_trip_and_slerp_interpolation():
    rng = np.random.default_rng(0)
    for _ in range(200):
        T = random_pose(rng)
        q = quat_from_R(T[:3, :3])
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.allclose(R_from_quat(q), T[:3, :3], atol=1e-10)
    # Halfway between identity and a 40 degree turn about z is a 20 degree turn, translation halved.
    T0 = np.eye(4)
    T1 = se3(rotvec_to_R([0, 0, np.radians(40)]), [1.0, 0, 0])
    Tm = interpolate_pose(np.array([0.0, 1.0]), np.stack([T0, T1]), 0.5, max_gap=2.0)
    assert rotation_error_deg(Tm, T0) == pytest.approx(20.0, abs=1e-6)
    assert np.allclose(Tm[:3, 3], [0.5, 0, 0])
    assert interpolate_pose(np.array([0.0, 1.0]), np.stack([T0, T1]), 1.5, max_gap=2.0) is None
    assert interpolate_pose(np.array([0.0, 1.0]), np.stack([T0, T1]), 0.5, max_gap=0.5) is None


def test_inverse_and_errors():
    rng = np.random.default_rng(1)
    T = random_pose(rng)
    assert np.allclose(T @ inv_se3(T), np.eye(4), atol=1e-12)
    T2 = T.copy()
    T2[:3, 3] += [0.03, 0.04, 0.0]
    assert translation_error(T, T2) == pytest.approx(0.05)
    T3 = T @ se3(rotvec_to_R([np.radians(7), 0, 0]), [0, 0, 0])
    assert rotation_error_deg(T, T3) == pytest.approx(7.0, abs=1e-6)


def test_tum_trajectory_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    poses = np.stack([random_pose(rng) for _ in range(10)])
    ts = np.arange(10) * 0.033 + 1305031102.0
    write_tum_trajectory(tmp_path / "t.txt", ts, poses)
    ts2, poses2 = read_tum_trajectory(tmp_path / "t.txt")
    assert np.allclose(ts, ts2, atol=1e-6)
    assert np.allclose(poses, poses2, atol=1e-8)
    (tmp_path / "bad.txt").write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"bad.txt:3"):
        read_tum_trajectory(tmp_path / "bad.txt")


def test_backprojection_and_projection_agree():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 4.0, (480, 640)).astype(np.float32)
    pts = backproject_depth(depth, INTR)
    uv = project(pts.reshape(-1, 3), INTR)
    vv, uu = np.mgrid[0:480, 0:640]
    assert np.abs(uv - np.stack([uu.ravel(), vv.ravel()], 1)).max() < 1e-3


def test_subpixel_lifting_interpolates_and_rejects_edges_and_holes():
    # A tilted plane: depth is linear in u, so bilinear sampling is exact at sub-pixel positions.
    u = np.arange(640, dtype=np.float32)
    depth = np.tile(1.0 + 0.001 * u, (480, 1)).astype(np.float32)
    depth[:, 400:] = 3.0                         # a depth edge between u=399 and u=400
    depth[100:110, 100:110] = 0.0                # a hole
    uv = np.array([[200.25, 50.5], [399.5, 50.0], [105.0, 105.0], [99.5, 99.5], [639.5, 10.0], [-0.5, 10.0]])
    pts, valid = lift_keypoints(uv, depth, INTR)
    assert valid.tolist() == [True, False, False, False, False, False]
    z = 1.0 + 0.001 * 200.25
    assert pts[0, 2] == pytest.approx(z, abs=1e-5)
    assert pts[0, 0] == pytest.approx((200.25 - 320) * z / 585, abs=1e-6)
    assert pts[0, 1] == pytest.approx((50.5 - 240) * z / 585, abs=1e-6)
    assert np.all(pts[~valid] == 0) or np.all(pts[~valid, 2] == 0)


def test_kabsch_handles_reflection_and_weights():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(50, 3))
    T = random_pose(rng)
    Q = transform(T, P)
    R, t = kabsch(P, Q)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R, T[:3, :3], atol=1e-9) and np.allclose(t, T[:3, 3], atol=1e-9)
    # Points of a mirror image: the best proper rotation, never a reflection.
    M = P * np.array([1, 1, -1])
    R2, _ = kabsch(P, M)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    # Zero weight on corrupted points ignores them.
    Qc = Q.copy()
    Qc[:10] += 5.0
    w = np.ones(50)
    w[:10] = 0
    R3, t3 = kabsch(P, Qc, w)
    assert np.allclose(R3, T[:3, :3], atol=1e-9) and np.allclose(t3, T[:3, 3], atol=1e-9)


def test_ransac_iteration_count():
    assert ransac_iterations(1.0, 0.999) == 1.0
    # 50 % inliers, 3-point samples: log(0.001)/log(1-0.125) = 51.7
    assert ransac_iterations(0.5, 0.999) == pytest.approx(51.73, abs=0.01)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), outlier_ratio=st.floats(0.0, 0.7), n=st.integers(60, 400))
def test_ransac_kabsch_recovers_pose_under_noise_and_outliers(seed, outlier_ratio, n):
    """Random rigid motion, 5 mm Gaussian noise, up to 70 % outliers: within 5 mm and 0.1 deg of the
    least-squares fit on the true correspondences alone (the best these points allow; where few
    of them are left, that fit is itself off by more than the noise at the camera centre, far
    from the points' centroid), and within 3 cm and 1 deg of the truth."""
    rng = np.random.default_rng(seed)
    T = random_pose(rng)
    P = rng.uniform([-2, -1.5, 0.5], [2, 1.5, 5.0], size=(n, 3))   # a room-sized cloud in a camera frame
    Q = transform(T, P) + rng.normal(0, 0.005, size=(n, 3))
    n_out = int(round(outlier_ratio * n))
    out = rng.choice(n, n_out, replace=False)
    Q[out] = transform(T, rng.uniform([-2, -1.5, 0.5], [2, 1.5, 5.0], size=(n_out, 3)))  # wrong matches
    res = ransac_kabsch(P, Q, threshold=0.03, confidence=0.999, seed=seed)
    assert res is not None
    T_est = res.T
    truth = np.ones(n, bool)
    truth[out] = False
    R, t = geometry.kabsch(P[truth], Q[truth])
    T_fit = np.eye(4)
    T_fit[:3, :3], T_fit[:3, 3] = R, t
    assert translation_error(T_est, T_fit) < 0.005 and rotation_error_deg(T_est, T_fit) < 0.1
    assert translation_error(T_est, T) < 0.03 and rotation_error_deg(T_est, T) < 1.0
    # Nearly every true correspondence is an inlier; few wrong ones slip in.
    assert (res.inliers & truth).sum() >= 0.9 * truth.sum()


def test_ransac_is_seeded_and_fails_cleanly():
    rng = np.random.default_rng(5)
    P = rng.normal(size=(100, 3))
    Q = rng.normal(size=(100, 3))      # no consistent motion at all
    a = ransac_kabsch(P, Q, threshold=0.01, seed=7)
    b = ransac_kabsch(P, Q, threshold=0.01, seed=7)
    assert (a is None and b is None) or np.array_equal(a.inliers, b.inliers)
    assert ransac_kabsch(P[:2], Q[:2]) is None


def _ransac_batch_by_batch(P, Q, threshold, confidence, max_iterations, seed, batch=64, min_iterations=10,
                           min_spread=0.01):
    """The hypothesis search of ransac_kabsch as its definition reads: one batch at a time, each
    hypothesis's residual vectors formed in float64; (best count, iterations, best R, best t)."""
    n = len(P)
    rng = np.random.default_rng(seed)
    best, best_R, best_t, needed, it = 0, None, None, float(max_iterations), 0
    while (it < min(needed, max_iterations) or it < min_iterations) and it < max_iterations:
        b = int(min(batch, max_iterations - it))
        idx = np.stack([rng.choice(n, 3, replace=False) for _ in range(b)]) if n < 16 else \
            geometry._three_distinct(rng, n, b)
        Ps, Qs = P[idx], Q[idx]
        area2 = np.linalg.norm(np.cross(Ps[:, 1] - Ps[:, 0], Ps[:, 2] - Ps[:, 0]), axis=1)
        longest = np.max(np.linalg.norm(Ps - np.roll(Ps, 1, axis=1), axis=2), axis=1)
        ok = area2 > min_spread * np.maximum(longest, 1e-12)
        it += b
        if not ok.any():
            continue
        R, t = geometry._kabsch_batch(Ps[ok], Qs[ok])
        r = np.einsum("bij,nj->bni", R, P) + t[:, None, :] - Q[None]
        counts = ((r * r).sum(2) < threshold ** 2).sum(1)
        k = int(np.argmax(counts))
        if counts[k] > best:
            best, best_R, best_t = int(counts[k]), R[k], t[k]
            needed = ransac_iterations(best / n, confidence)
    return best, it, best_R, best_t


@pytest.mark.parametrize("n,good,cap", [(12, 8, 2000), (300, 100, 2000), (900, 90, 2000), (2000, 400, 500),
                                        (1500, 1300, 2000), (400, 120, 100)])
def test_ransac_groups_of_batches_find_what_batch_by_batch_finds(n, good, cap):
    """The batches scored in groups (and by the expanded residuals) draw the same samples, keep the
    same best hypothesis and stop after the same number of iterations as one batch at a time."""
    rng = np.random.default_rng(n + good)
    P = rng.normal(size=(n, 3)) * 1.5 + [2.0, -1.0, 3.0]
    R, t = rotvec_to_R([0.2, -0.4, 0.3]), np.array([0.5, 4.0, -1.0])
    Q = P @ R.T + t + rng.normal(size=(n, 3)) * 0.6
    Q[:good] = P[:good] @ R.T + t + rng.normal(size=(good, 3)) * 0.004
    for seed in range(4):       # (300, 100) with seed 1 finds a better hypothesis within a group
        _same_search(P, Q, cap, seed)


def _same_search(P, Q, cap, seed):
    res = ransac_kabsch(P, Q, threshold=0.03, confidence=0.9999, max_iterations=cap, seed=seed)
    best, it, best_R, best_t = _ransac_batch_by_batch(P, Q, 0.03, 0.9999, cap, seed)
    assert res.iterations == it, seed
    inl = ((P @ best_R.T + best_t - Q) ** 2).sum(1) < 0.03 ** 2
    assert int(inl.sum()) == best
    # the refit starts from the same hypothesis, so it ends on the same inliers
    for _ in range(2):
        Rr, tr = kabsch(P[inl], Q[inl])
        new = ((P @ Rr.T + tr - Q) ** 2).sum(1) < 0.03 ** 2
        if np.array_equal(new, inl):
            break
        inl = new
    assert np.array_equal(res.inliers, inl), seed


def test_rotation_error_of_a_slightly_non_orthonormal_matrix_is_zero_against_itself():
    R = rotvec_to_R([0.3, -0.2, 0.5]) * 0.9999          # det ~0.9997, as 7-Scenes stores its poses
    T = se3(R, [1, 2, 3])
    assert rotation_error_deg(T, T) < 1e-6
    assert rotation_error_deg(T, se3(rotvec_to_R([0.3, -0.2, 0.5]) @ rotvec_to_R([0, 0, np.radians(3)]),
                                     [1, 2, 3])) == pytest.approx(3.0, abs=0.01)
