"""A reported pose's 6x6 covariance, from the information of the alignment that produced it.

Order and frame follow ROS (``geometry_msgs/PoseWithCovariance``): x, y, z of the camera's centre
in the map frame, then rotations about the map's fixed x, y and z axes (a small rotation ``w``
applied on the left: ``R = exp([w]x) R_hat``, ``t = t_hat + dt``). Units: m^2, rad^2, m rad.

The information of each kind of evidence is ``J^T J / sigma^2`` over its residuals, ``sigma`` their
own RMS:
- 3D-3D feature inliers (RANSAC-Kabsch): residual ``R p + t - X``; ``J = [I, -[R p]x]``;
- 2D-3D feature inliers (PnP): the reprojection error in pixels;
- the query depth against the keyframes' surfaces (point-to-plane; ICP refinement or the depth-only
  fallback): ``J = [n, (p - t) x n]``. A flat wall leaves two translations and one rotation with no
  information, and their variance is then that of ``UNKNOWN_VARIANCE``.

These residuals are not independent (neighbouring keypoints share a keyframe's pose error, depth
points a surface's bias), so the raw inverse is far too confident, and it cannot see a bias that
all of them share (colour and depth taken at two instants while the camera turns). Two terms
stand for what it misses: where the pose was also fitted to the depth (the ICP refinement), the
disagreement of the two fits (``disagreement_variance``), and a floor. The map's own held-out
keyframes choose the raw covariance's ``scale`` and the ``floor`` (m^2, rad^2)
(``mapping.calibrate.calibrate_covariance``) so that 95 % of their errors lie inside the 95 %
ellipsoid, separately for each kind of pose (``pose_kind``: refined by the depth, features alone,
depth alone), whose residuals miss different things. Without a calibration the shipped
``DEFAULT_CALIBRATION`` applies.
"""
from __future__ import annotations

import numpy as np

from ..core.camera import Intrinsics

# The variance (m^2 or rad^2) given to a direction the evidence leaves unconstrained; ROS drivers
# use a large diagonal value the same way (robot_localization treats it as "unknown").
UNKNOWN_VARIANCE = 1.0e4

# The 95 % quantile of chi-square with 3 degrees of freedom: a position error e is inside the 95 %
# ellipsoid of its covariance S when e^T S^-1 e <= CHI2_3_95.
CHI2_3_95 = 7.814727903251178

# The calibration of a map too small to calibrate (see module doc; how these were chosen:
# docs/pose.md, "Covariance").
# The floor's position part is a share of the map's median depth (a map of a desk and one of a hall
# differ in scale, not in the shape of their errors).
DEFAULT_CALIBRATION = {"scale": 40.0, "floor_rel": 0.005, "floor_rad2": 3.0e-5}


def skew(a: np.ndarray) -> np.ndarray:
    """(N, 3) vectors -> (N, 3, 3) cross-product matrices."""
    a = np.atleast_2d(np.asarray(a, np.float64))
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1), np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], 1)


def point_information(P_cam: np.ndarray, X_world: np.ndarray, T_wc: np.ndarray) -> tuple[np.ndarray, float]:
    """(6x6 information, residual RMS per axis in metres) of 3D-3D correspondences at pose T_wc:
    query camera points ``P_cam`` against world points ``X_world``."""
    T = np.asarray(T_wc, np.float64)
    a = np.asarray(P_cam, np.float64) @ T[:3, :3].T          # R p: the point from the camera centre
    r = a + T[:3, 3] - np.asarray(X_world, np.float64)
    n = len(a)
    if n < 3:
        return np.zeros((6, 6)), float("nan")
    sigma = float(np.sqrt(np.mean(r * r)))                    # per axis
    S = skew(a)
    H = np.zeros((6, 6))
    H[:3, :3] = n * np.eye(3)
    H[:3, 3:] = -S.sum(0)
    H[3:, :3] = H[:3, 3:].T
    H[3:, 3:] = -np.einsum("nij,njk->ik", S, S)
    return H / max(sigma * sigma, 1e-12), sigma


def pixel_information(X_world: np.ndarray, uv: np.ndarray, T_wc: np.ndarray,
                      intr: Intrinsics) -> tuple[np.ndarray, float]:
    """(6x6 information, reprojection RMS per axis in pixels) of 2D-3D correspondences at T_wc."""
    T = np.asarray(T_wc, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    X = np.asarray(X_world, np.float64)
    d = X - t
    pc = d @ R                                                # R^T (X - t)
    z = pc[:, 2]
    keep = z > 1e-6
    d, pc, z, uv = d[keep], pc[keep], z[keep], np.asarray(uv, np.float64)[keep]
    if len(z) < 3:
        return np.zeros((6, 6)), float("nan")
    proj = np.stack([intr.fx * pc[:, 0] / z + intr.cx, intr.fy * pc[:, 1] / z + intr.cy], 1)
    r = proj - uv
    sigma = float(np.sqrt(np.mean(r * r)))
    P = np.zeros((len(z), 2, 3))                              # d(pixel) / d(camera point)
    P[:, 0, 0] = intr.fx / z
    P[:, 0, 2] = -intr.fx * pc[:, 0] / z ** 2
    P[:, 1, 1] = intr.fy / z
    P[:, 1, 2] = -intr.fy * pc[:, 1] / z ** 2
    # d(camera point) = R^T (-dt + [X - t]x w)
    D = np.concatenate([-np.broadcast_to(R.T, (len(z), 3, 3)), np.einsum("ij,njk->nik", R.T, skew(d))], 2)
    J = np.einsum("nij,njk->nik", P, D).reshape(-1, 6)
    return J.T @ J / max(sigma * sigma, 1e-12), sigma


def plane_information(Pw: np.ndarray, normals: np.ndarray, residuals: np.ndarray,
                      T_wc: np.ndarray) -> tuple[np.ndarray, float]:
    """(6x6 information, residual RMS in metres) of point-to-plane residuals: the query's depth
    points ``Pw`` (world frame, at T_wc) against planes with unit ``normals``."""
    Pw = np.asarray(Pw, np.float64)
    n = np.asarray(normals, np.float64)
    r = np.asarray(residuals, np.float64)
    if len(r) < 6:
        return np.zeros((6, 6)), float("nan")
    sigma = float(np.sqrt(np.mean(r * r)))
    J = np.concatenate([n, np.cross(Pw - np.asarray(T_wc, np.float64)[:3, 3], n)], 1)
    return J.T @ J / max(sigma * sigma, 1e-12), sigma


def raw_covariance(information: np.ndarray) -> np.ndarray:
    """The inverse of a 6x6 information matrix, with ``UNKNOWN_VARIANCE`` along the directions it
    leaves (numerically) unconstrained."""
    H = 0.5 * (np.asarray(information, np.float64) + np.asarray(information, np.float64).T)
    w, V = np.linalg.eigh(H)
    top = float(w[-1]) if len(w) else 0.0
    if top <= 0:
        return UNKNOWN_VARIANCE * np.eye(6)
    inv = np.where(w > top * 1e-10, 1.0 / np.maximum(w, 1e-300), UNKNOWN_VARIANCE)
    C = (V * np.minimum(inv, UNKNOWN_VARIANCE)) @ V.T
    return 0.5 * (C + C.T)


KINDS = ("refined", "features", "depth")


def pose_kind(method: str, disagreement) -> str:
    """Which calibration a pose takes: ``depth`` (the depth-only fallback), ``refined`` (a feature
    pose the depth refinement ran on, so that it has a disagreement, whether the refined pose or
    the colour's was reported), else ``features``."""
    if method == "icp":
        return "depth"
    return "refined" if disagreement is not None else "features"


def covariance_calibration(header: dict, median_depth: float) -> dict:
    """``{kind: {"scale", "floor_m2", "floor_rad2", "calibrated"}}`` for each of ``KINDS``: the map
    header's calibration (``pose_covariance``, ``mapping.calibrate.calibrate_covariance``) where it
    has one for that kind, else ``DEFAULT_CALIBRATION`` at the map's median depth (metres)."""
    d = DEFAULT_CALIBRATION
    shipped = {"scale": d["scale"], "floor_m2": (d["floor_rel"] * median_depth) ** 2, "floor_rad2": d["floor_rad2"],
               "calibrated": False}
    kinds = ((header or {}).get("pose_covariance") or {}).get("kinds") or {}
    out = {}
    for kind in KINDS:
        c = kinds.get(kind) or {}
        out[kind] = ({"scale": float(c["scale"]), "floor_m2": float(c["floor_m2"]),
                      "floor_rad2": float(c["floor_rad2"]), "calibrated": True} if c.get("calibrated") else shipped)
    return out


def disagreement_variance(delta) -> np.ndarray:
    """The 6 variances that the disagreement of two fits of one pose adds (``delta``: the depth
    refinement's pose minus the features', position then rotation vector, or None): each block's
    length squared over 3, on every axis of that block (the two fits used different evidence, so
    the error is at least of the size by which they differ)."""
    if delta is None:
        return np.zeros(6)
    d = np.asarray(delta, np.float64)
    return np.array([d[:3] @ d[:3] / 3.0] * 3 + [d[3:] @ d[3:] / 3.0] * 3)


def calibrated(raw: np.ndarray, calibration: dict, delta=None) -> np.ndarray:
    """``scale * raw + diag(disagreement_variance(delta)) + diag(floor)`` (module doc), each
    variance capped at ``UNKNOWN_VARIANCE``."""
    c = calibration
    C = float(c["scale"]) * np.asarray(raw, np.float64)
    C[np.diag_indices(6)] += disagreement_variance(delta) + np.array([c["floor_m2"]] * 3 + [c["floor_rad2"]] * 3)
    d = np.sqrt(np.minimum(np.diag(C), UNKNOWN_VARIANCE) / np.maximum(np.diag(C), 1e-300))
    return C * np.outer(d, d)


def in_body(cov: np.ndarray, T_wc: np.ndarray, T_cam_body: np.ndarray) -> np.ndarray:
    """The covariance of ``T_wc @ T_cam_body`` (e.g. base_link's pose from the camera's): the body's
    origin is ``t + R c``, so its position moves by ``dt - [R c]x w``; the rotation moves alike."""
    T = np.asarray(T_wc, np.float64)
    c = T[:3, :3] @ np.asarray(T_cam_body, np.float64)[:3, 3]
    A = np.eye(6)
    A[:3, 3:] = -skew(c)[0]
    return A @ np.asarray(cov, np.float64) @ A.T


def mahalanobis(S: np.ndarray, e: np.ndarray) -> np.ndarray:
    """e^T S^-1 e of errors ``e`` (..., k) under covariances ``S`` (..., k, k), batched; compare it
    with ``CHI2_3_95`` for a 3-vector inside the 95 % ellipsoid."""
    e = np.asarray(e, np.float64)
    return np.einsum("...i,...i->...", e, np.linalg.solve(np.asarray(S, np.float64), e[..., None])[..., 0])
