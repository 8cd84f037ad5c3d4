"""The pose covariance: its Jacobians against Monte Carlo, a flat wall's free axes, the body frame."""
from __future__ import annotations

import cv2
import numpy as np
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.geometry import kabsch, se3
from rgbd_reloc.runtime.pose.covariance import (
    CHI2_3_95,
    UNKNOWN_VARIANCE,
    calibrated,
    disagreement_variance,
    in_body,
    mahalanobis,
    plane_information,
    point_information,
    raw_covariance,
)
from rgbd_reloc.runtime.pose.icp import points_and_normals


def _pose(rng) -> np.ndarray:
    R = cv2.Rodrigues(rng.normal(size=3) * 0.5)[0]
    return se3(R, rng.normal(size=3))


def _delta(T_est: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The 6-vector (dt, w) with T_est = (exp(w) R, t + dt): the covariance's parametrisation."""
    w = cv2.Rodrigues(T_est[:3, :3] @ T[:3, :3].T)[0].ravel()
    return np.concatenate([T_est[:3, 3] - T[:3, 3], w])


def test_kabsch_covariance_matches_monte_carlo():
    """Noisy 3D-3D correspondences fitted by Kabsch: the spread of the estimates is the raw
    covariance of ``point_information`` (same order, same frame), within 25 % per variance."""
    rng = np.random.default_rng(3)
    T = _pose(rng)
    P = rng.uniform([-1, -0.8, 1.0], [1, 0.8, 3.0], size=(60, 3))        # camera frame
    X = P @ T[:3, :3].T + T[:3, 3]
    sigma = 0.01
    deltas = []
    for _ in range(3000):
        R, t = kabsch(P, X + rng.normal(scale=sigma, size=X.shape))
        deltas.append(_delta(se3(R, t), T))
    emp = np.cov(np.array(deltas).T)
    # the information at the true pose with the residuals' true sigma
    H, _ = point_information(P, X + rng.normal(scale=sigma, size=X.shape), T)
    C = raw_covariance(H)
    d_emp, d_raw = np.diag(emp), np.diag(C)
    assert np.all(np.abs(d_raw / d_emp - 1) < 0.25), (d_raw, d_emp)
    # the cross terms too: correlation of position with rotation where the points sit off-centre
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))  # noqa: E731
    assert np.abs(corr(C) - corr(emp)).max() < 0.1


def test_flat_wall_leaves_its_plane_free():
    """Point-to-plane evidence of a flat wall (depth only) constrains the distance to it and the two
    tilts; the two in-plane translations and the turn about its normal get the unknown variance."""
    H, W = 60, 80
    intr = Intrinsics(W, H, 70.0, 70.0, W / 2, H / 2)
    depth = np.full((H, W), 2.0, np.float32)
    P, N, valid = points_and_normals(depth, intr)
    pts, nrm = P[valid], N[valid]
    T = np.eye(4)
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.002, size=len(pts))
    info, sigma = plane_information(pts, nrm, r, T)
    assert 0.0015 < sigma < 0.0025
    C = raw_covariance(info)
    var = np.diag(C)
    # x, y (in the wall's plane) and yaw (about its normal, z): free
    for axis in (0, 1, 5):
        assert var[axis] >= 0.5 * UNKNOWN_VARIANCE, (axis, var)
    # z (towards the wall), roll and pitch: constrained to well below a millimetre / milliradian
    for axis in (2, 3, 4):
        assert var[axis] < 1e-6, (axis, var)
    # a textured wall (features: 3D-3D points) constrains every axis
    Hp, _ = point_information(pts[::7], pts[::7] + rng.normal(scale=0.002, size=pts[::7].shape), T)
    assert np.all(np.diag(raw_covariance(Hp)) < 1e-4)


def test_body_covariance_matches_sampling():
    """``in_body`` against poses sampled from the camera's covariance and moved to the body."""
    rng = np.random.default_rng(5)
    T_wc = _pose(rng)
    T_cb = se3(cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0], np.array([0.05, 0.4, -0.3]))  # body in camera
    A = rng.normal(size=(6, 6)) * 0.01
    cov = A @ A.T + np.diag([1e-4] * 3 + [1e-5] * 3)
    L = np.linalg.cholesky(cov)
    samples = []
    for _ in range(4000):
        d = L @ rng.normal(size=6)
        T = se3(cv2.Rodrigues(d[3:])[0] @ T_wc[:3, :3], T_wc[:3, 3] + d[:3])
        samples.append(_delta(T @ T_cb, T_wc @ T_cb))
    emp = np.cov(np.array(samples).T)
    got = in_body(cov, T_wc, T_cb)
    assert np.abs(got - emp).max() < 0.08 * np.abs(emp).max(), (got, emp)
    # a body at the camera's origin has the camera's covariance
    assert np.allclose(in_body(cov, T_wc, se3(np.eye(3), np.zeros(3))), cov)


def test_calibration_terms():
    raw = np.diag([1e-6] * 3 + [1e-7] * 3)
    cal = {"scale": 10.0, "floor_m2": 1e-4, "floor_rad2": 1e-5}
    C = calibrated(raw, cal)
    assert np.allclose(np.diag(C), [1e-5 + 1e-4] * 3 + [1e-6 + 1e-5] * 3)
    delta = np.array([0.03, 0.0, 0.04, 0.0, 0.0, 0.01])
    assert np.allclose(disagreement_variance(delta), [0.05 ** 2 / 3] * 3 + [1e-4 / 3] * 3)
    C2 = calibrated(raw, cal, delta)
    assert np.allclose(np.diag(C2) - np.diag(C), disagreement_variance(delta))
    # variances stay finite and capped
    big = calibrated(np.eye(6) * UNKNOWN_VARIANCE, cal)
    assert np.all(np.diag(big) <= UNKNOWN_VARIANCE * (1 + 1e-9))
    e = np.array([0.01, 0.0, 0.0])
    assert abs(mahalanobis(np.diag([1e-4] * 6)[:3, :3], e) - 1.0) < 1e-9
    assert CHI2_3_95 > 7.8


def test_fit_finds_the_scale_of_known_errors():
    """Errors drawn from 50x the raw covariances: the fit's scale lands within one grid step of 50
    and puts 95 % of them inside; a floor is added only where the errors have one."""
    from rgbd_reloc.runtime.mapping.calibrate import COVARIANCE_SCALES, fit_covariance
    rng = np.random.default_rng(11)
    raw, errors = [], []
    for _ in range(400):
        A = rng.normal(size=(6, 6)) * 1e-3
        C = A @ A.T + np.diag([1e-7] * 3 + [1e-8] * 3)
        e = np.linalg.cholesky(50.0 * C) @ rng.normal(size=6)
        raw.append(C)
        errors.append((e[:3], e[3:]))
    fit = fit_covariance(raw, errors, median_depth=2.0)
    step = COVARIANCE_SCALES[1] / COVARIANCE_SCALES[0]
    assert 50.0 / step <= fit["scale"] <= 50.0 * step, fit
    assert fit["floor_m2"] <= (0.002 * 2.0) ** 2 and 0.93 <= fit["inside_95_position"] <= 0.99, fit
    # errors with a constant 1 cm part on top: the floor takes it
    errors2 = [(e + rng.normal(scale=0.01, size=3), w) for e, w in errors]
    fit2 = fit_covariance(raw, errors2, median_depth=2.0)
    assert fit2["floor_m2"] >= (0.0025 * 2.0) ** 2 and fit2["inside_95_position"] >= 0.95, fit2
