"""Geometry core: pinhole lifting, SE(3) and quaternions, Kabsch, RANSAC-Kabsch, pose errors.

Conventions (DESIGN.md): metres and radians; camera frame x right, y down, z forward; poses are
camera-to-world ``T_wc`` 4x4; quaternions are ``(qx, qy, qz, qw)`` as TUM writes them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .camera import Intrinsics
from .errors import FrameError, InputError


def backproject_depth(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """HxWx3 camera-frame points of a whole depth image (metres, 0 = invalid gives the origin)."""
    h, w = depth.shape
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)
    z = depth.astype(np.float32, copy=False)
    x = (u[None, :] - intr.cx) * z / intr.fx
    y = (v[:, None] - intr.cy) * z / intr.fy
    return np.stack([x, y, z], axis=-1)


def sample_depth(depth: np.ndarray, uv: np.ndarray, max_jump_rel: float = 0.03,
                 max_jump_abs: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Depth at sub-pixel keypoints by bilinear interpolation of the four neighbours.

    A keypoint is rejected (valid False, depth 0) when any neighbour is invalid or outside the
    image, or when the neighbours disagree by more than ``max_jump_abs + max_jump_rel * z``:
    that is a depth edge, and interpolating across it would smear foreground into background.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    u0 = np.floor(uv[:, 0]).astype(np.int64)
    v0 = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < w) & (v0 + 1 < h)
    u0c = np.clip(u0, 0, w - 2)
    v0c = np.clip(v0, 0, h - 2)
    d00 = depth[v0c, u0c]
    d01 = depth[v0c, u0c + 1]
    d10 = depth[v0c + 1, u0c]
    d11 = depth[v0c + 1, u0c + 1]
    nb = np.stack([d00, d01, d10, d11], axis=1).astype(np.float64)
    lo, hi = nb.min(axis=1), nb.max(axis=1)
    valid = inside & (lo > 0) & np.isfinite(hi) & (hi - lo <= max_jump_abs + max_jump_rel * lo)
    fu = uv[:, 0] - u0c
    fv = uv[:, 1] - v0c
    z = (d00 * (1 - fu) * (1 - fv) + d01 * fu * (1 - fv) + d10 * (1 - fu) * fv + d11 * fu * fv)
    z = np.where(valid, z, 0.0)
    return z, valid


def lift_keypoints(uv: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                   **jump) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame 3D points (N x 3) of sub-pixel keypoints and their validity mask."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z, valid = sample_depth(depth, uv, **jump)
    pts = np.stack([(uv[:, 0] - intr.cx) * z / intr.fx, (uv[:, 1] - intr.cy) * z / intr.fy, z], axis=1)
    return pts, valid


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixel coordinates (N x 2) of camera-frame points (N x 3)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([intr.fx * p[:, 0] / p[:, 2] + intr.cx, intr.fy * p[:, 1] / p[:, 2] + intr.cy], axis=1)


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation matrix closest to M in the Frobenius norm (SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def inv_se3(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return se3(R.T, -R.T @ t)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to N x 3 points."""
    p = np.asarray(points)
    return p @ T[:3, :3].T + T[:3, 3]


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw) with qw >= 0 of a rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def R_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


def rotvec_to_R(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrix of an axis-angle vector."""
    rv = np.asarray(rv, dtype=np.float64)
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def pose_from_tum(vals) -> np.ndarray:
    """4x4 T_wc of 'tx ty tz qx qy qz qw'."""
    v = np.asarray(vals, dtype=np.float64)
    return se3(R_from_quat(v[3:7]), v[:3])


def parse_pose7(value, what: str = "pose") -> np.ndarray:
    """'tx ty tz qx qy qz qw' (a string, spaces or commas, or 7 numbers) -> 4x4; ``InputError``
    naming ``what`` otherwise."""
    try:
        vals = [float(v) for v in (value.replace(",", " ").split() if isinstance(value, str) else value)]
    except (TypeError, ValueError):
        vals = []
    if len(vals) != 7 or not np.all(np.isfinite(vals)) or np.linalg.norm(vals[3:]) < 1e-9:
        raise InputError(f"{what}: expected 'tx ty tz qx qy qz qw', got {value!r}")
    return pose_from_tum(vals)


def tum_line(timestamp: float, T: np.ndarray) -> str:
    q = quat_from_R(T[:3, :3])
    t = T[:3, 3]
    return (f"{timestamp:.6f} {t[0]:.9f} {t[1]:.9f} {t[2]:.9f} "
            f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")


def read_tum_trajectory(path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and poses (N, 4, 4) of a TUM trajectory file; '#' lines are comments."""
    ts, Ts = [], []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise FrameError(f"{path}:{n}: expected 'timestamp tx ty tz qx qy qz qw', got {len(parts)} fields")
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                raise FrameError(f"{path}:{n}: not a number in {s!r}") from None
            if not np.isfinite(vals).all() or np.linalg.norm(vals[4:8]) < 1e-9:
                raise FrameError(f"{path}:{n}: non-finite value or zero quaternion")
            ts.append(vals[0])
            Ts.append(pose_from_tum(vals[1:]))
    return np.array(ts), np.array(Ts).reshape(-1, 4, 4)


def write_tum_trajectory(path, timestamps, poses) -> None:
    with open(path, "w") as f:
        for t, T in zip(timestamps, poses):
            f.write(tum_line(float(t), T) + "\n")


def interpolate_pose(timestamps: np.ndarray, poses: np.ndarray, t: float,
                     max_gap: float = 0.1) -> np.ndarray | None:
    """Pose at time t: linear in translation, slerp in rotation, between the two samples around t.

    None when t lies outside the trajectory or the bracketing samples are more than max_gap apart.
    """
    ts = np.asarray(timestamps)
    if len(ts) == 0:
        return None
    j = int(np.searchsorted(ts, t))
    if j < len(ts) and abs(ts[j] - t) < 1e-9:
        return poses[j].copy()
    if j == 0 or j == len(ts):
        return None
    t0, t1 = ts[j - 1], ts[j]
    if t1 - t0 > max_gap:
        return None
    s = (t - t0) / (t1 - t0)
    T0, T1 = poses[j - 1], poses[j]
    q = slerp(quat_from_R(T0[:3, :3]), quat_from_R(T1[:3, :3]), s)
    return se3(R_from_quat(q), (1 - s) * T0[:3, 3] + s * T1[:3, 3])


def translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Distance between the two camera centres (metres)."""
    return float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Angle of the relative rotation (degrees).

    The relative rotation is projected onto SO(3) first: stored ground truth is not always
    orthonormal (7-Scenes matrices have det ~0.9997, which alone reads as 1.4 degrees).
    """
    R = nearest_rotation(T_est[:3, :3].T @ T_gt[:3, :3])
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(math.acos(min(1.0, max(-1.0, c)))))


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid transform (R, t) with Q ~ R P + t, reflection-safe."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    w = np.ones(len(P)) if w is None else np.asarray(w, dtype=np.float64)
    ws = w.sum()
    if len(P) < 3 or ws <= 0:
        raise ValueError("kabsch needs at least 3 points with positive total weight")
    cp = (w[:, None] * P).sum(0) / ws
    cq = (w[:, None] * Q).sum(0) / ws
    H = (w[:, None] * (P - cp)).T @ (Q - cq)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    return R, cq - R @ cp


def _kabsch_batch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unweighted Kabsch for a stack of samples: P, Q are (B, n, 3); returns (B,3,3), (B,3)."""
    cp = P.mean(1)
    cq = Q.mean(1)
    H = np.swapaxes(P - cp[:, None], 1, 2) @ (Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    d[d == 0] = 1.0
    V = V.copy()
    V[:, :, 2] *= d[:, None]
    R = V @ np.swapaxes(U, 1, 2)
    t = cq - (R @ cp[:, :, None])[:, :, 0]
    return R, t


@dataclass
class RansacResult:
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray      # bool mask over the correspondences
    iterations: int
    rmse: float              # of the inliers after refit (metres)

    @property
    def T(self) -> np.ndarray:
        return se3(self.R, self.t)

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_iterations(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Iterations needed to draw one all-inlier sample with the given confidence."""
    w = min(max(inlier_ratio, 1e-9), 1.0)
    p_good = w ** sample_size
    if p_good >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log(1.0 - p_good)


def ransac_kabsch(P: np.ndarray, Q: np.ndarray, threshold: float = 0.05, confidence: float = 0.999,
                  max_iterations: int = 2000, min_iterations: int = 10, seed: int = 0,
                  batch: int = 64, min_spread: float = 0.01,
                  refit_rounds: int = 2) -> RansacResult | None:
    """Robust rigid transform Q ~ R P + t from 3D-3D correspondences with outliers.

    Three-point samples (nearly collinear samples, spread below ``min_spread`` metres, are
    skipped), an inlier is a correspondence whose residual is under ``threshold`` metres, the
    iteration count adapts to the best inlier ratio so far for the given ``confidence``, and the
    best hypothesis is refit by least squares on its inliers (and inliers re-evaluated)
    ``refit_rounds`` times. Seeded. Returns None when fewer than 3 correspondences or no sample
    yields 3 inliers.
    """
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(Q, dtype=np.float64).reshape(-1, 3)
    n = len(P)
    if n < 3 or len(Q) != n:
        return None
    rng = np.random.default_rng(seed)
    thr2 = threshold * threshold
    # hypotheses are scored as one matrix product per group of batches (``_Residuals``)
    res = _Residuals(P, Q)
    best_count, best_R, best_t = 0, None, None
    needed, it = float(max_iterations), 0

    def going_on() -> bool:
        return (it < min(needed, max_iterations) or it < min_iterations) and it < max_iterations

    # After a first batch, the batches go in groups of as many as the best hypothesis so far says
    # are still needed (at most GROUP_MAX): a group's samples are drawn as the batches one by one
    # would draw them and scored together (fewer, larger array operations), then taken batch by
    # batch in order, stopping where the batches one by one would have stopped. The result is the
    # same as batch by batch; a better hypothesis found within a group wastes the rest of it.
    group = 1
    while going_on():
        sizes, j = [], it
        while len(sizes) < group and j < max_iterations:
            sizes.append(int(min(batch, max_iterations - j)))
            j += sizes[-1]
        idx = np.concatenate([np.stack([rng.choice(n, 3, replace=False) for _ in range(b)]) if n < 16 else
                              _three_distinct(rng, n, b) for b in sizes])
        Ps, Qs = P[idx], Q[idx]
        # Skip degenerate (nearly collinear) samples: the smallest triangle height below min_spread.
        area2 = np.linalg.norm(np.cross(Ps[:, 1] - Ps[:, 0], Ps[:, 2] - Ps[:, 0]), axis=1)
        longest = np.max(np.linalg.norm(Ps - np.roll(Ps, 1, axis=1), axis=2), axis=1)
        ok = area2 > min_spread * np.maximum(longest, 1e-12)
        if ok.any():
            R, t = _kabsch_batch(Ps[ok], Qs[ok])
            counts = res.inliers(R, t, thr2)
        # the ok samples of each batch: a slice of the scored ones
        ends = np.cumsum(ok)[np.cumsum(sizes) - 1]
        for q, b in enumerate(sizes):
            if q and not going_on():
                break
            it += b
            lo, hi = (int(ends[q - 1]) if q else 0), int(ends[q])
            if hi == lo:
                continue
            k = lo + int(np.argmax(counts[lo:hi]))
            if counts[k] > best_count:
                best_count, best_R, best_t = int(counts[k]), R[k], t[k]
                needed = ransac_iterations(best_count / n, confidence)
        group = int(min(max(math.ceil((min(needed, max_iterations) - it) / batch), 1), GROUP_MAX))
    if best_R is None or best_count < 3:
        return None
    R, t = best_R, best_t
    inl = ((P @ R.T + t - Q) ** 2).sum(1) < thr2
    for _ in range(max(refit_rounds, 0)):
        if inl.sum() < 3:
            break
        R, t = kabsch(P[inl], Q[inl])
        new = ((P @ R.T + t - Q) ** 2).sum(1) < thr2
        if np.array_equal(new, inl):
            break
        inl = new
    if inl.sum() < 3:
        return None
    r = P[inl] @ R.T + t - Q[inl]
    return RansacResult(R, t, inl, it, float(np.sqrt((r * r).sum(1).mean())))


# Batches of hypotheses that ``ransac_kabsch`` scores together at most: 256 hypotheses, 4 MB of squared
# residuals against 2000 correspondences (a bound on the memory, not tuned; BENCHMARKS.md, "Session 9").
GROUP_MAX = 4


class _Residuals:
    """Squared residuals |R p + t - q|^2 of many hypotheses against one set of correspondences, as
    one matrix product: with p and q centred, the square expands into a bilinear form of the
    rotation, a linear one of the translation and constants, so a (B, 15) coefficient matrix times a
    (15, n) table of the correspondences' products gives all B x n of them (float64: the expansion
    cancels terms of the scene's size, and the product is small). Faster than forming the B x n x 3
    residual vectors (BENCHMARKS.md, "Session 9"); the same inliers but for residuals within rounding
    of the threshold."""

    def __init__(self, P: np.ndarray, Q: np.ndarray):
        self.cp, self.cq = P.mean(0), Q.mean(0)
        p, q = P - self.cp, Q - self.cq
        self.F = np.concatenate([(q[:, :, None] * p[:, None, :]).reshape(-1, 9), p, q], axis=1).T.copy()
        self.base = (p * p).sum(1) + (q * q).sum(1)

    def inliers(self, R: np.ndarray, t: np.ndarray, thr2: float) -> np.ndarray:
        """Inliers of each of B hypotheses (R (B, 3, 3), t (B, 3)): residuals under sqrt(thr2)."""
        B = len(R)
        tc = np.einsum("bij,j->bi", R, self.cp) + t - self.cq        # the translation between the centred sets
        C = np.empty((B, 15))
        C[:, :9] = -2.0 * R.reshape(B, 9)
        C[:, 9:12] = 2.0 * np.einsum("bji,bj->bi", R, tc)
        C[:, 12:] = -2.0 * tc
        r2 = C @ self.F
        r2 += self.base
        r2 += (tc * tc).sum(1)[:, None]
        return (r2 < thr2).sum(1)


def _three_distinct(rng: np.random.Generator, n: int, b: int) -> np.ndarray:
    """b samples of three distinct indices in [0, n)."""
    i = rng.integers(0, n, size=b)
    j = rng.integers(0, n - 1, size=b)
    j = j + (j >= i)
    k = rng.integers(0, n - 2, size=b)
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    k = k + (k >= lo)
    k = k + (k >= hi)
    return np.stack([i, j, k], axis=1)
