"""Depth-only pose: point-to-plane ICP of the query's depth against the retrieved keyframes' depth.

For when the colour image carries nothing (a blind or dark camera): the query depth is lifted to 3D
points, and each hypothesis (every candidate keyframe's pose, plus any pose the caller adds) is
aligned coarse-to-fine against all candidates' small depth images at once. Data association is
projective (a query point is looked up at the pixel it projects to in a keyframe), the update is a
damped Gauss-Newton step of the point-to-plane error with Huber weights, in the world frame. The
winner must pass a fitness gate: the share of query points lying on a keyframe surface, their RMS
distance to it, the share of query points that a keyframe saw as free space (a wrong pose puts
points where a keyframe looked through), how well the geometry constrains all six degrees of
freedom, and agreement between hypotheses.

Pure NumPy; a keyframe's target (points and normals in the world frame) is computed once and kept
in ``KeyframeView.cache``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ..core.budget import NO_DEADLINE, Deadline
from ..core.camera import Intrinsics
from ..core.geometry import inv_se3, rotation_error_deg, rotvec_to_R, se3, transform
from .covariance import plane_information


@dataclass(frozen=True)
class IcpConfig:
    strides: tuple = (16, 8, 8)          # query depth subsampling per level (full-resolution pixels)
    thresholds: tuple = (0.25, 0.10, 0.04)   # association distance per level (metres)
    iterations: tuple = (10, 10, 8)
    # source points per level (seeded subsample beyond this) and the hypotheses kept after the coarse
    # level: the fewest that lost no query on the protocols (BENCHMARKS.md, "Session 7")
    max_points: int = 1200
    keep_after_coarse: int = 2
    coarse_rounds: int = 3               # the coarse iterations in rounds, halving the hypotheses after each
    search_step: float = 0.15            # metres: translation grid around candidate poses (0: off)
    search_candidates: int = 2           # ... around the first this many candidates
    search_keep: int = 4                 # ... best grid hypotheses (by a quick score) that go to ICP
    # ... and the six offsets along the camera's axes at this many steps, beyond the 3x3x3 cube (1 or
    # less: none, the cube has them): a query seen from further off the map's walk than one step
    # (BENCHMARKS.md, "Session 14")
    search_reach: float = 2.0
    search_points: int = 300             # points of the quick score of the grid hypotheses
    check_points: int = 2500             # source points of the depth check (depth_evidence)
    max_range: float = 6.0               # query depth beyond this is ignored (metres)
    noise_weights: bool = True           # weight residuals by 1/sigma(z)^2 of a Kinect-like sensor
    huber: float = 0.02                  # metres
    inlier_distance: float = 0.03        # fitness: a point within this of a keyframe surface
    # free space: a query point lies in a keyframe's free space when it is nearer than the surface
    # that keyframe saw along its ray by more than free_space_margin + free_space_rel * that depth
    free_space_margin: float = 0.05      # metres
    free_space_rel: float = 0.03
    seed: int = 0
    # gate (calibrated on the map frames with scripts/pose_dev/calibrate_gate.py, docs/pose.md)
    min_fitness: float = 0.50            # share of query points on a keyframe surface
    max_rmse: float = 0.015              # metres, of those points (point-to-plane)
    max_violation: float = 0.04          # share of visible query points in a keyframe's free space
    min_constraint: float = 0.03         # smallest eigenvalue of the normalised translation Hessian
    min_constraint_rot: float = 0.03     # ... of the rotation block, normalised by the points' extent
    # a hypothesis that converged elsewhere scoring within this of the winner (fitness minus
    # violation) makes the depth-only pose ambiguous
    min_rival_margin: float = 0.05
    # keep the best hypothesis at another place than the leader through the coarse rounds, as a
    # rival to the pose they settle on (``_keep``)
    second_opinion: bool = True
    min_feature_inliers_as_seed: int = 6 # a rejected feature pose with this many inliers is also tried
    refine_levels: int = 2               # refine_pose runs the last this many levels
    max_refine_shift: float = 0.15       # metres: a refinement that moves the pose further is refused
    max_refine_turn: float = 6.0         # degrees
    # source points per level in refine_pose / refine_joint: the ICP's error lies mostly along the
    # depth's weakest direction and falls with the points (BENCHMARKS.md "Session 18")
    refine_points: int = 3000
    tolerance: float = 5e-4              # an ICP level stops once an update moves < this (rad and m)


# The IcpConfig fields that are lengths (metres at the reference range ``PoseConfig.ref_depth``);
# ``pose.for_query`` multiplies them by the query's range over that reference, so that a desk at
# 0.7 m and a hall at 8 m meet the same relative tolerances as the kitchen they were calibrated on.
ICP_LENGTHS = ("thresholds", "search_step", "max_range", "huber", "inlier_distance", "max_rmse",
               "max_refine_shift", "free_space_margin")


# The depth-only pose is not attempted when the query's own surfaces constrain the translation less
# than this share of the map's ``min_constraint``: the gate's constraint is that of the surfaces the
# query's points meet at the final pose, the same surfaces seen by the keyframes, and no alignment
# makes a wall or two planes pin down three translations. A ratio of the map's own bound, so
# scale-free (the data behind it: BENCHMARKS.md "Session 12").
OWN_CONSTRAINT_SHARE = 0.6


def scaled_icp(conf: IcpConfig, s: float) -> IcpConfig:
    """``conf`` with every length of ``ICP_LENGTHS`` multiplied by ``s``."""
    kw = {}
    for k in ICP_LENGTHS:
        v = getattr(conf, k)
        kw[k] = tuple(float(x) * s for x in v) if isinstance(v, tuple) else float(v) * s
    return replace(conf, **kw)


@dataclass
class IcpResult:
    ok: bool
    T_wc: np.ndarray | None
    reason: str = ""
    confidence: float = 0.0
    fitness: float = 0.0
    rmse: float = float("nan")
    violation: float = 1.0
    constraint: float = 0.0
    inliers: int = 0
    num_points: int = 0
    agreeing: int = 0                    # hypotheses that converged to the winner
    details: dict = field(default_factory=dict)


def downsample_depth(depth: np.ndarray, intr: Intrinsics, factor: int = 4,
                     max_jump_rel: float = 0.03) -> tuple[np.ndarray, Intrinsics]:
    """A small depth image for ICP targets: each output pixel is the mean of the 2x2 pixels at the
    centre of its ``factor`` x ``factor`` block (exactly the block's centre), invalid when any of
    them is invalid or they disagree by more than ``max_jump_rel`` of the depth (a depth edge).
    Returns the float32 image and its intrinsics (``Intrinsics.scaled``)."""
    d = np.asarray(depth, np.float32)
    f = int(factor)
    if f < 2 or f % 2:
        raise ValueError(f"downsample factor must be an even integer >= 2, got {factor}")
    h, w = d.shape
    hs, ws = h // f, w // f
    if hs == 0 or ws == 0:
        raise ValueError(f"depth image {w}x{h} too small for factor {f}")
    c = f // 2 - 1
    blk = d[: hs * f, : ws * f].reshape(hs, f, ws, f)[:, c:c + 2, :, c:c + 2].reshape(hs, 2, ws, 2)
    blk = blk.transpose(0, 2, 1, 3).reshape(hs, ws, 4)
    lo, hi = blk.min(-1), blk.max(-1)
    ok = (lo > 0) & (hi - lo <= max_jump_rel * lo)
    small = np.where(ok, blk.mean(-1), 0.0).astype(np.float32)
    # pixel i of the small image is centred on f*i + f/2 - 0.5: Intrinsics.scaled's convention
    return small, Intrinsics(ws, hs, intr.fx / f, intr.fy / f, (intr.cx + 0.5) / f - 0.5, (intr.cy + 0.5) / f - 0.5)


def _planes(depth: np.ndarray, intr: Intrinsics, max_jump_rel: float = 0.05):
    """``points_and_normals`` by coordinate planes in float32: points (3, h, w), normals (3, h, w),
    validity (h, w). Float32 is a direction to ~1e-7 and a point to ~0.5 um at 5 m; by planes there
    is half the memory traffic of the (h, w, 3) float64 layout and no np.cross."""
    d = np.asarray(depth, np.float32)
    h, w = d.shape
    Q = np.empty((3, h, w), np.float32)
    np.multiply(((np.arange(w, dtype=np.float64) - intr.cx) / intr.fx).astype(np.float32)[None, :], d, out=Q[0])
    np.multiply(((np.arange(h, dtype=np.float64) - intr.cy) / intr.fy).astype(np.float32)[:, None], d, out=Q[1])
    Q[2] = d
    valid = np.zeros((h, w), bool)
    N = np.zeros((3, h, w), np.float32)
    if h < 3 or w < 3:
        return Q, N, valid
    c = d[1:-1, 1:-1]
    tol = max_jump_rel * c
    ok = c > 0
    for x in (d[1:-1, 2:], d[1:-1, :-2], d[2:, 1:-1], d[:-2, 1:-1]):
        ok &= (x > 0) & (np.abs(x - c) <= tol)
    dx = Q[:, 1:-1, 2:] - Q[:, 1:-1, :-2]
    dy = Q[:, 2:, 1:-1] - Q[:, :-2, 1:-1]
    n = N[:, 1:-1, 1:-1]                            # dx x dy, written into N
    np.subtract(dx[1] * dy[2], dx[2] * dy[1], out=n[0])
    np.subtract(dx[2] * dy[0], dx[0] * dy[2], out=n[1])
    np.subtract(dx[0] * dy[1], dx[1] * dy[0], out=n[2])
    nn = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    ok &= nn > 1e-12
    n /= np.maximum(nn, 1e-12)
    c3 = Q[:, 1:-1, 1:-1]
    flip = (n[0] * c3[0] + n[1] * c3[1] + n[2] * c3[2]) > 0      # make normals face the camera
    np.negative(n, out=n, where=flip)     # in place on the strided view: no copy as n[:, flip] *= -1 makes
    valid[1:-1, 1:-1] = ok
    return Q, N, valid


def points_and_normals(depth: np.ndarray, intr: Intrinsics, max_jump_rel: float = 0.05):
    """Camera-frame points (h,w,3), unit normals facing the camera (h,w,3), validity (h,w).

    Normals from central differences; a pixel is valid when it and its four neighbours have depth
    that agrees within ``max_jump_rel``."""
    Q, N, valid = _planes(depth, intr, max_jump_rel)
    return (np.moveaxis(Q, 0, -1).astype(np.float64), np.moveaxis(N, 0, -1).astype(np.float64), valid)


@dataclass
class _Target:
    T_cw: np.ndarray
    intr: Intrinsics
    depth: np.ndarray        # (h, w) metres
    PN: np.ndarray           # (h*w, 6) float32 world point and normal of each pixel, NaN where the normal is invalid
    T_wc: np.ndarray


def _target(kf) -> _Target:
    t = kf.cache.get("icp_target") if hasattr(kf, "cache") else None
    if t is not None:
        return t
    Q, N, valid = _planes(kf.depth, kf.depth_intrinsics)
    T = np.asarray(kf.T_wc, np.float64)
    R = T[:3, :3].astype(np.float32)
    PN = np.empty((6, valid.size), np.float32)       # world points and normals, by rows
    np.matmul(R, Q.reshape(3, -1), out=PN[:3])
    PN[:3] += T[:3, 3].astype(np.float32)[:, None]
    np.matmul(R, N.reshape(3, -1), out=PN[3:])
    PN = PN.T.copy()
    PN[~valid.reshape(-1)] = np.nan
    t = _Target(inv_se3(T), kf.depth_intrinsics, np.asarray(kf.depth, np.float64), PN, T)
    if hasattr(kf, "cache"):
        kf.cache["icp_target"] = t
    return t


def query_points(depth: np.ndarray, intr: Intrinsics, stride: int, max_range: float = 6.0,
                 max_jump_rel: float = 0.05) -> np.ndarray:
    """Camera-frame points of the query depth on a regular grid of ``stride`` pixels, off depth edges."""
    d = np.asarray(depth, np.float32)
    s = max(int(stride), 1)
    off = s // 2
    z = d[off::s, off::s]
    vv, uu = np.mgrid[off:d.shape[0]:s, off:d.shape[1]:s]
    ok = (z > 0) & (z < max_range)
    # reject pixels on depth edges: compare with the neighbours one pixel away at full resolution
    h, w = d.shape
    for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        nv = np.clip(vv + dv, 0, h - 1)
        nu = np.clip(uu + du, 0, w - 1)
        zn = d[nv, nu]
        ok &= (zn > 0) & (np.abs(zn - z) <= max_jump_rel * z)
    z, uu, vv = z[ok].astype(np.float64), uu[ok], vv[ok]
    return np.stack([(uu - intr.cx) * z / intr.fx, (vv - intr.cy) * z / intr.fy, z], axis=1)


class _Stack:
    """The targets of one query stacked, so that association is one set of array operations."""

    def __init__(self, targets):
        self.targets = list(targets)
        self.R = np.stack([t.T_cw[:3, :3] for t in self.targets])           # (K, 3, 3) world -> keyframe
        self.t = np.stack([t.T_cw[:3, 3] for t in self.targets])            # (K, 3)
        # the same as one (3K, 3) matrix, row i*K + k = row i of keyframe k's rotation, so that
        # projecting N points into every keyframe is one matrix product
        self._M = self.R.transpose(1, 0, 2).reshape(-1, 3)
        self._Mt = self.t.T.reshape(-1, 1)
        col = lambda f: np.array([f(t.intr) for t in self.targets], np.float64)[:, None]  # noqa: E731
        self.fx, self.fy = col(lambda i: i.fx), col(lambda i: i.fy)
        self.cx, self.cy = col(lambda i: i.cx), col(lambda i: i.cy)
        self.w, self.h = col(lambda i: i.width), col(lambda i: i.height)
        sizes = [t.intr.width * t.intr.height for t in self.targets]
        self.off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)[:, None]
        # every target pixel's world point and normal in one (L, 6) table, NaN where the normal is
        # invalid, so that association is one gather and a distance test (NaN compares False)
        self.PN = np.concatenate([t.PN for t in self.targets])
        self._wi = self.w.astype(np.int64)
        self.depth = np.concatenate([t.depth.reshape(-1) for t in self.targets])

    def __len__(self):
        return len(self.targets)

    def project(self, Pw: np.ndarray):
        """Depth in each keyframe (K, N), whether the point falls inside its image, and the pixel index."""
        K = len(self.targets)
        pc = self._M @ Pw.T                                                # (3K, N)
        pc += self._Mt
        x, y, z = pc[:K], pc[K:2 * K], pc[2 * K:]
        front = z > 1e-3
        zs = np.where(front, z, 1.0)
        u = self.fx * x
        u /= zs
        u += self.cx
        np.rint(u, out=u)
        v = self.fy * y
        v /= zs
        v += self.cy
        np.rint(v, out=v)
        inside = front & (u >= 0) & (v >= 0) & (u < self.w) & (v < self.h)
        pix = v.astype(np.int64)
        pix *= self._wi
        pix += u.astype(np.int64)
        pix += self.off
        pix[~inside] = 0
        return z, inside, pix


def _stack(targets) -> _Stack:
    return targets if isinstance(targets, _Stack) else _Stack(targets)


class DepthQuery:
    """One query's depth against one set of candidates, prepared once for every ICP function that
    meets them in a pose estimate (``refine_pose``, ``depth_evidence``, ``localize_depth``): the
    candidates' stacked targets and the query's points per stride. Passing it as ``scene`` changes
    no result, only the repeated work (``_Stack`` and ``query_points``)."""

    def __init__(self, query_depth: np.ndarray | None, intrinsics: Intrinsics, candidates,
                 conf: IcpConfig | None = None):
        self.depth, self.intrinsics = query_depth, intrinsics
        self.max_range = (conf or IcpConfig()).max_range
        self.candidates = list(candidates)
        self._points: dict[int, np.ndarray] = {}

    @cached_property
    def stack(self) -> _Stack | None:
        """The candidates' targets stacked (None when no candidate has depth), built on first use."""
        targets = [_target(c) for c in self.candidates if _has_depth(c)]
        return _Stack(targets) if targets else None

    def subset(self, which) -> "DepthQuery":
        """The same query against the candidates numbered in ``which`` (its points shared)."""
        return self.against([self.candidates[int(i)] for i in which])

    def against(self, candidates) -> "DepthQuery":
        """The same query against ``candidates`` (its points, made or to be made, shared): the
        points need no candidate, so they can be made before the retrieval has chosen any."""
        other = DepthQuery(self.depth, self.intrinsics, candidates)
        other.max_range, other._points = self.max_range, self._points
        return other

    def prepare(self, strides=()) -> "DepthQuery":
        """Build the targets and the query's points at these strides now (e.g. while another
        thread extracts features); returns self."""
        _ = self.stack
        if self.depth is not None:
            for s in strides:
                self.points(s)
        return self

    @cached_property
    def usable(self) -> bool:
        """Whether ICP can run at all: the query has a valid depth pixel and a candidate has depth
        (computed once: refinement, depth check and the depth-only fallback all ask)."""
        return (self.depth is not None and bool((np.asarray(self.depth) > 0).any())
                and any(_has_depth(c) for c in self.candidates))

    @cached_property
    def own_constraint(self) -> float | None:
        """The query's own surfaces' translation constraint, whatever the pose: the smallest
        eigenvalue of the mean n n^T of its normals, at the candidates' target resolution (the
        normals the keyframes' targets have of the same surfaces). None when there are too few."""
        tg = next((c.depth_intrinsics for c in self.candidates if _has_depth(c)), None)
        if tg is None or self.depth is None:
            return None
        f = max(2, int(round(self.intrinsics.width / tg.width)))
        f -= f % 2
        try:
            small, sintr = downsample_depth(self.depth, self.intrinsics, f)
        except ValueError:          # a query too small for the factor
            return None
        _, N, valid = _planes(small, sintr)
        n = N[:, valid].astype(np.float64)
        if n.shape[1] < 50:
            return None
        return float(np.linalg.eigvalsh(n @ n.T / n.shape[1])[0])

    def points(self, stride: int) -> np.ndarray:
        """``query_points`` of the query depth at this stride (computed once)."""
        s = int(stride)
        if s not in self._points:
            self._points[s] = query_points(self.depth, self.intrinsics, s, self.max_range)
        return self._points[s]


def _has_depth(kf) -> bool:
    """Whether a keyframe view has a depth image for ICP."""
    return kf.depth is not None and kf.depth_intrinsics is not None


def _scene(query_depth, intrinsics, candidates, conf, scene: DepthQuery | None) -> DepthQuery:
    return scene if scene is not None else DepthQuery(query_depth, intrinsics, candidates, conf)


def _associate(Pw: np.ndarray, st: _Stack, thr: float, proj=None, groups: int = 1):
    """Source indices, target points and normals of the projective associations closer than thr
    (a source point may associate in several keyframes). ``groups`` > 1: ``Pw`` is that many
    equal blocks of points (one pose hypothesis each), and the associations come block by block,
    each block's in the order a block alone would give (keyframe, then point)."""
    _, inside, pix = proj if proj is not None else st.project(Pw)
    n = inside.shape[1] // groups
    if groups > 1:
        # (keyframe, block, point) -> (block, keyframe, point)
        K = inside.shape[0]
        inside = inside.reshape(K, groups, n).transpose(1, 0, 2).reshape(groups * K, n)
        pix = pix.reshape(K, groups, n).transpose(1, 0, 2).reshape(groups * K, n)
    # gathers by ``take`` on flat indices: the same rows in the same order as boolean and fancy
    # indexing, in half the time (BENCHMARKS.md, "Session 9")
    flat = np.flatnonzero(inside)
    i = flat % n
    if groups > 1:
        i += flat // (inside.shape[0] // groups * n) * n
    qn = st.PN.take(pix.ravel().take(flat), axis=0)
    d = Pw.take(i, axis=0) - qn[:, :3]
    close = np.einsum("ij,ij->i", d, d) < thr * thr       # False where the target normal is invalid
    qn = qn.compress(close, axis=0)
    return i.compress(close), qn[:, :3], qn[:, 3:]


def _free_space(st: _Stack, proj, margin: float = 0.05, rel: float = 0.03):
    """Per source point: seen by some keyframe (its pixel has depth), and lying in a keyframe's free
    space (in front of the surface that keyframe saw along that ray by more than margin + rel * depth)."""
    z, inside, pix = proj
    zt = np.where(inside, st.depth[pix], 0.0)
    seen = inside & (zt > 0)
    viol = seen & (z < zt - (margin + rel * zt))
    return seen.any(0), viol.any(0)


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise (metres) of a structured-light sensor at range z: 1.2 mm + 1.9 mm (z - 0.4)^2
    (Nguyen, Izadi, Lovell 2012, Kinect v1)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def _jacobian(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(M, 6) point-to-plane Jacobian rows [d x n, n] (the cross product written out: np.cross
    costs more than the rest of a Gauss-Newton step at these sizes)."""
    J = np.empty((len(d), 6))
    J[:, 0] = d[:, 1] * n[:, 2] - d[:, 2] * n[:, 1]
    J[:, 1] = d[:, 2] * n[:, 0] - d[:, 0] * n[:, 2]
    J[:, 2] = d[:, 0] * n[:, 1] - d[:, 1] * n[:, 0]
    J[:, 3:] = n
    return J


def _gn_step(Pw: np.ndarray, assoc, huber: float, center: np.ndarray, zsrc: np.ndarray | None = None):
    """One Gauss-Newton step of the point-to-plane error; returns (delta 6-vector, H, residuals).
    With ``zsrc`` (the source points' ranges) each residual is weighted by (sigma(1 m) / sigma(z))^2."""
    return _gn_steps(Pw, assoc, huber, center[None], zsrc)[0]


def _gn_steps(Pw: np.ndarray, assoc, huber: float, centers: np.ndarray, zsrc: np.ndarray | None = None):
    """``_gn_step`` of each of ``len(centers)`` equal blocks of ``Pw`` (one hypothesis each, the
    associations block by block as ``_associate(..., groups=)`` gives them) in one pass over the
    rows; each block's sums are its own rows' alone, so a block comes out as it would alone.
    ``zsrc``: the ranges of one block's points."""
    idx, q, n = assoc
    G = len(centers)
    N = len(Pw) // G
    p = Pw.take(idx, axis=0)                       # rows by ``take``: the same as Pw[idx], 4x faster
    r = np.einsum("ij,ij->i", p - q, n)
    if G > 1:
        block = idx // N
        J = _jacobian(p - centers.take(block, axis=0), n)
        ends = np.searchsorted(block, np.arange(G + 1))
    else:
        J = _jacobian(p - centers[0], n)
        ends = (0, len(idx))
    a = np.abs(r)
    w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
    if zsrc is not None:
        w = w * (depth_sigma(1.0) / depth_sigma(zsrc.take(idx % N if G > 1 else idx))) ** 2
    Jw = J * w[:, None]
    out = []
    for b in range(G):
        s, e = ends[b], ends[b + 1]
        if e == s:
            out.append((None, None, np.zeros(0)))
            continue
        Jb, Jwb, rb = (J, Jw, r) if G == 1 else (J[s:e], Jw[s:e], r[s:e])
        H = Jwb.T @ Jb
        g = Jwb.T @ rb
        H_d = H + 1e-6 * np.trace(H) / 6 * np.eye(6)
        try:
            delta = -np.linalg.solve(H_d, g)
        except np.linalg.LinAlgError:
            out.append((None, H, rb))
            continue
        out.append((delta, H, rb))
    return out


def _apply(T: np.ndarray, delta: np.ndarray, center: np.ndarray) -> np.ndarray:
    R = rotvec_to_R(delta[:3])
    D = se3(R, center + delta[3:] - R @ center)
    return D @ T


def align(src_cam: np.ndarray, targets, T_init: np.ndarray, threshold: float, iterations: int,
          huber: float = 0.02, noise_weights: bool = False, tolerance: float = 1e-4) -> np.ndarray:
    """Point-to-plane ICP of camera-frame points against the targets from T_init; returns T_wc."""
    return align_many(src_cam, targets, [T_init], threshold, iterations, huber, noise_weights, tolerance)[0]


def align_many(src_cam: np.ndarray, targets, T_inits, threshold: float, iterations: int,
               huber: float = 0.02, noise_weights: bool = False, tolerance: float = 1e-4) -> list:
    """``align`` from each of several starting poses, the hypotheses still moving stepped together
    (one projection and association for all of them a step): each ends where ``align`` alone
    would take it. Returns the T_wc in the order of ``T_inits``."""
    st = _stack(targets)
    Ts = [np.asarray(T, np.float64).copy() for T in T_inits]
    zsrc = np.linalg.norm(src_cam, axis=1) if noise_weights else None
    N = len(src_cam)
    moving = list(range(len(Ts)))
    for _ in range(int(iterations)):
        if not moving:
            break
        G = len(moving)
        Pw = transform(Ts[moving[0]], src_cam) if G == 1 else \
            np.concatenate([transform(Ts[h], src_cam) for h in moving])
        assoc = _associate(Pw, st, threshold, groups=G)
        centers = Pw.mean(0)[None] if G == 1 else np.stack([Pw[b * N:(b + 1) * N].mean(0) for b in range(G)])
        still = []
        for b, (delta, _, r) in enumerate(_gn_steps(Pw, assoc, huber, centers, zsrc)):
            h = moving[b]
            if delta is None or len(r) < 6:
                continue
            Ts[h] = _apply(Ts[h], delta, centers[b])
            if not (np.linalg.norm(delta[:3]) < tolerance and np.linalg.norm(delta[3:]) < tolerance):
                still.append(h)
        moving = still
    return Ts


def _skew(a: np.ndarray) -> np.ndarray:
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1), np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], 1)


def _align_joint(src_cam: np.ndarray, targets, T_init: np.ndarray, threshold: float, iterations: int,
                feat_cam: np.ndarray, feat_world: np.ndarray, huber: float = 0.02,
                feat_huber: float = 0.03) -> np.ndarray:
    """Gauss-Newton on two kinds of evidence at once: point-to-plane distances of the query depth to
    the keyframes' surfaces, and 3D distances of matched feature points (query camera frame) to
    their world points. Each kind gets the same total weight, whatever its count, so that neither
    the ~2000 depth points nor the matched features decide alone. Returns T_wc."""
    st = _stack(targets)
    T = np.asarray(T_init, np.float64).copy()
    fc = np.asarray(feat_cam, np.float64)
    fw = np.asarray(feat_world, np.float64)
    for _ in range(int(iterations)):
        Pw = transform(T, src_cam)
        Fw = transform(T, fc)
        center = Pw.mean(0)
        H = np.zeros((6, 6))
        g = np.zeros(6)
        idx, q, n = _associate(Pw, st, threshold)
        if len(idx) >= 6:
            p = Pw[idx]
            r = np.einsum("ij,ij->i", p - q, n)
            J = np.concatenate([np.cross(p - center, n), n], axis=1)
            a = np.abs(r)
            w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12)) / len(r)
            H += (J * w[:, None]).T @ J
            g += (J * w[:, None]).T @ r
        if len(fc) >= 3:
            rf = Fw - fw                                        # (M, 3)
            e = np.linalg.norm(rf, axis=1)
            wf = np.where(e <= feat_huber, 1.0, feat_huber / np.maximum(e, 1e-12)) / len(rf)
            Jf = np.concatenate([-_skew(Fw - center), np.broadcast_to(np.eye(3), (len(rf), 3, 3))], axis=2)
            H += np.einsum("m,mki,mkj->ij", wf, Jf, Jf)
            g += np.einsum("m,mki,mk->i", wf, Jf, rf)
        if not np.any(H):
            break
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        T = _apply(T, delta, center)
        if np.linalg.norm(delta[:3]) < 1e-5 and np.linalg.norm(delta[3:]) < 1e-5:
            break
    return T


def evaluate(src_cam: np.ndarray, targets, T: np.ndarray, inlier_distance: float,
             free_space: tuple = (0.05, 0.03), information: bool = False) -> dict:
    """Fitness evidence of a pose: fitness, rmse, free-space violation, constraint, inlier count,
    and with ``information`` the point-to-plane information of the associated points
    (``covariance.plane_information``; None without).
    ``free_space``: (margin metres, share of the depth) of ``_free_space``."""
    st = _stack(targets)
    Pw = transform(T, src_cam)
    n = len(Pw)
    proj = st.project(Pw)
    idx, q, nrm = _associate(Pw, st, inlier_distance, proj)
    on_surface = np.zeros(n, bool)
    on_surface[idx] = True
    visible, violating = _free_space(st, proj, *free_space)
    Pa = Pw.take(idx, axis=0)                      # the associated points
    r = np.einsum("ij,ij->i", Pa - q, nrm)
    center = Pw.mean(0) if n else np.zeros(3)
    _, H, _ = _gn_step(Pw, (idx, q, nrm), 1e9, center)
    constraint = constraint_rot = 0.0
    info = plane_information(Pa, nrm, r, T)[0] if information else None
    if H is not None and len(r) > 0:
        constraint = float(np.linalg.eigvalsh(H[3:, 3:] / len(r))[0])
        # rotations, made dimensionless by the associated points' mean squared distance from the
        # centre: 0 for a rotation the geometry leaves free (about a plane's normal, a cylinder's axis)
        L2 = float(np.mean(np.sum((Pa - center) ** 2, axis=1)))
        if L2 > 0:
            constraint_rot = float(np.linalg.eigvalsh(H[:3, :3] / (L2 * len(r)))[0])
    n_vis = int(visible.sum())
    return {
        "fitness": float(on_surface.mean()) if n else 0.0,
        "rmse": float(np.sqrt(np.mean(r * r))) if len(r) else float("nan"),
        "violation": float((violating & ~on_surface).sum() / n_vis) if n_vis else 1.0,
        "constraint": constraint,
        "constraint_rot": constraint_rot,
        "inliers": int(on_surface.sum()),
        "points": n,
        "information": info,        # point-to-plane, in the order of ``covariance``
    }


def _fs(conf: IcpConfig) -> tuple:
    return conf.free_space_margin, conf.free_space_rel


def _subsample(P: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    if len(P) <= k:
        return P
    return P[np.sort(rng.choice(len(P), k, replace=False))]


def _same_pose(A: np.ndarray, B: np.ndarray, t: float = 0.03, deg: float = 2.0) -> bool:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])) < t and rotation_error_deg(A, B) < deg


def _surface_tests(src: np.ndarray, st: _Stack, Ts, thr: float, free_space: tuple) -> tuple:
    """For the points ``src`` seen from each pose of ``Ts`` at once: (on a keyframe surface within
    ``thr``, seen by a keyframe, in a keyframe's free space), each (len(Ts), len(src)) bool."""
    Pw = np.concatenate([transform(T, src) for T in Ts])
    proj = st.project(Pw)
    on = np.zeros(len(Pw), bool)
    on[_associate(Pw, st, thr, proj)[0]] = True
    seen, bad = _free_space(st, proj, *free_space)
    shape = (len(Ts), len(src))
    return on.reshape(shape), seen.reshape(shape), bad.reshape(shape)


def _quick_scores(src: np.ndarray, st: _Stack, Ts, thr: float, free_space: tuple = (0.05, 0.03)) -> list:
    """Per pose: share of points near a keyframe surface minus share in keyframe free space (no ICP)."""
    on, _, bad = _surface_tests(src, st, Ts, thr, free_space)
    return [float(o.mean() - (b & ~o).mean()) for o, b in zip(on, bad)]


def _fit_scores(src: np.ndarray, st: _Stack, Ts, thr: float, free_space: tuple) -> list:
    """Per pose: ``evaluate``'s fitness minus its violation, the ranking of the hypotheses."""
    return _union_scores(src, [st], Ts, thr, free_space)


def _union_scores(src: np.ndarray, stacks, Ts, thr: float, free_space: tuple) -> list:
    """``_fit_scores`` against the keyframes of several stacks at once (their union), without
    stacking them into one: a point is on a surface, seen or in free space when it is so in any
    (one stack: ``_fit_scores`` itself)."""
    on = seen = bad = None
    for st in stacks:
        o, v, b = _surface_tests(src, st, Ts, thr, free_space)
        on, seen, bad = (o, v, b) if on is None else (on | o, seen | v, bad | b)
    out = []
    for o, v, b in zip(on, seen, bad):
        n_vis = int(v.sum())
        out.append(float(o.mean()) - (float((b & ~o).sum() / n_vis) if n_vis else 1.0))
    return out


def _grid_hypotheses(src: np.ndarray, targets, conf: IcpConfig, rng: np.random.Generator) -> list:
    """Translated copies of the first candidates' poses (a 3x3x3 grid of ``search_step`` in each
    candidate's camera frame, and the six offsets along its axes at ``search_reach`` steps), the
    ``search_keep`` best by ``_quick_scores``."""
    if conf.search_step <= 0 or conf.search_keep <= 0:
        return []
    pts = _subsample(src, conf.search_points, rng)
    s = conf.search_step
    offs = [np.array(o) for o in np.stack(np.meshgrid([-s, 0, s], [-s, 0, s], [-s, 0, s]), -1).reshape(-1, 3)
            if np.any(o)]
    if conf.search_reach > 1.0:
        offs += [conf.search_reach * s * np.array(e) for e in np.vstack([np.eye(3), -np.eye(3)])]
    poses = []
    for tg in targets.targets[: conf.search_candidates]:
        for o in offs:
            T = tg.T_wc.copy()
            T[:3, 3] += tg.T_wc[:3, :3] @ o
            poses.append(T)
    if not poses:
        return []
    scored = list(zip(_quick_scores(pts, targets, poses, 2 * conf.thresholds[1], _fs(conf)), poses))
    scored.sort(key=lambda x: -x[0])
    return [T for _, T in scored[: conf.search_keep]]


def _apart_at_coarse(src: np.ndarray, conf: IcpConfig):
    """``f(A, B)``: whether two poses are at different places for the coarse level, i.e. would
    associate the query's points ``src`` with other surfaces: centres more than the coarse
    association distance apart, or rotations that move a point at the points' median range by more
    than it. None when ``conf.second_opinion`` is off."""
    if not conf.second_opinion:
        return None
    thr = float(conf.thresholds[0])
    rng_m = float(np.median(np.linalg.norm(src, axis=1))) if len(src) else 0.0
    deg = math.degrees(thr / rng_m) if rng_m > thr else 180.0
    return lambda A, B: not _same_pose(A, B, thr, deg)


def _keep(scored: list, n: int, apart, replace_last: bool = False) -> list:
    """The ``n`` best of ``scored`` (sorted, best first), and the best one at another place than the
    leader (``apart``) when none of those is: the depth-only search keeps a second opinion to the end,
    so that a pose it settles on is tested against the best alternative it saw (the rival margin),
    and a hypothesis seeded at the right place that scores lower at the coarse level can still win.
    ``replace_last``: the second opinion takes the place of the n-th best (a coarse round's cost
    stays that of n hypotheses) instead of joining them."""
    kept = scored[:n]
    if apart is None or not kept or any(apart(kept[0][1], T) for _, T in kept[1:]):
        return kept
    other = next((x for x in scored[n:] if apart(kept[0][1], x[1])), None)
    if other is None:
        return kept
    return kept[:-1] + [other] if replace_last and n > 1 else kept + [other]


def _levels(sc: DepthQuery, conf: IcpConfig, rng: np.random.Generator) -> list:
    """The query's points per level of ``localize_depth`` (at most ``max_points`` each, seeded)."""
    return [_subsample(sc.points(s), conf.max_points, rng) for s in conf.strides]


def localize_depth(query_depth: np.ndarray, intrinsics: Intrinsics, candidates, conf: IcpConfig | None = None,
                   extra_hypotheses=None, scene: DepthQuery | None = None, deadline: Deadline = NO_DEADLINE,
                   neighbours=None) -> IcpResult:
    """Depth-only pose of the query against the candidates' depth (module doc); gated. ``scene``:
    the same query and candidates already prepared (``DepthQuery``). ``deadline`` is asked before
    the grid, each coarse round and the fine levels (``core.budget``: it raises ``BudgetExceeded``
    once the frame's budget is spent). ``neighbours(T)``: the map's keyframe views that see a camera
    at T; with it, a pose that passes the gate and has a rival that ended elsewhere is judged
    against the rival once more, on the keyframes of both places (``_rejudged``)."""
    conf = conf or IcpConfig()
    sc = _scene(query_depth, intrinsics, candidates, conf, scene)
    if sc.stack is None:
        return IcpResult(False, None, reason="no keyframe depth for ICP")
    if query_depth is None or not (np.asarray(query_depth) > 0).any():
        return IcpResult(False, None, reason="no valid query depth")
    targets = sc.stack
    rng = np.random.default_rng(conf.seed)
    levels = _levels(sc, conf, rng)
    if len(levels[-1]) < 50:
        return IcpResult(False, None, reason=f"too little valid query depth ({len(levels[-1])} points)")
    own = sc.own_constraint
    if own is not None and own < OWN_CONSTRAINT_SHARE * conf.min_constraint:
        return IcpResult(False, None, details={"own_constraint": own},
                         reason=f"geometry leaves the pose unconstrained (the query's own surfaces: {own:.3f} < "
                                f"{OWN_CONSTRAINT_SHARE:g} x {conf.min_constraint:.3f}; not aligned)")
    hyps = [t.T_wc.copy() for t in targets.targets] + [np.asarray(h, np.float64) for h in (extra_hypotheses or [])]
    deadline.check("the depth-only fallback")
    hyps += _grid_hypotheses(levels[0], targets, conf, rng)
    # coarse level for every hypothesis, keep the best few; with ``coarse_rounds`` > 1 the coarse
    # iterations go in rounds, and after each round but the last only the better-scored half goes on
    scored = [(0.0, np.asarray(h, np.float64)) for h in hyps]
    rounds = max(int(conf.coarse_rounds), 1)
    per_round = np.diff(np.linspace(0, conf.iterations[0], rounds + 1).round().astype(int))
    apart = _apart_at_coarse(levels[0], conf)
    for r, its in enumerate(per_round):
        if r:
            scored = _keep(scored, max(conf.keep_after_coarse, (len(scored) + 1) // 2), apart, replace_last=True)
        # the round's hypotheses stepped together (``align_many``: each as it would go alone)
        deadline.check("a depth-only hypothesis")
        Ts = align_many(levels[0], targets, [h for _, h in scored], conf.thresholds[0], int(its), conf.huber,
                        conf.noise_weights, conf.tolerance)
        out = list(zip(_fit_scores(levels[0], targets, Ts, conf.thresholds[-1] * 2, _fs(conf)), Ts))
        scored = sorted(out, key=lambda x: -x[0])
    deadline.check("a depth-only refinement")
    n_fin = max(conf.keep_after_coarse, 1)
    kept = _keep(scored, n_fin, apart)
    # the second opinion (beyond the best few, at another place) stays at its coarse pose: a rival
    # is told apart by the place it fits, which the fine levels do not change; it is aligned further
    # only if it becomes the pose (``_rejudged``)
    second = kept[n_fin][1] if len(kept) > n_fin else None

    def fine(starts):
        for lvl in range(1, len(levels)):
            starts = align_many(levels[lvl], targets, starts, conf.thresholds[lvl], conf.iterations[lvl],
                                conf.huber, conf.noise_weights, conf.tolerance)
        return starts

    Ts = fine([T for _, T in kept[:n_fin]])
    finals = []
    for T in Ts:
        ev = evaluate(levels[-1], targets, T, conf.inlier_distance, _fs(conf), information=True)
        finals.append((ev["fitness"] - ev["violation"], T, ev))
    finals.sort(key=lambda x: -x[0])
    best, T, ev = finals[0]
    same = [_same_pose(T, T2, conf.inlier_distance) for _, T2, _ in finals]
    agreeing = sum(same)
    # the best score among the hypotheses that ended elsewhere: a rival close to the winner means
    # the depth alone cannot tell the two poses apart
    rivals = [(sc, T2) for (sc, T2, _), s in zip(finals, same) if not s]
    rival = max((sc for sc, _ in rivals), default=-1.0)
    res = _gated(T, ev, conf, agreeing, {"agreeing": agreeing, "hypotheses": len(hyps),
                                         "rival_margin": float(best - rival), "own_constraint": own})
    if res.ok and second is not None and not _same_pose(T, second, conf.inlier_distance):
        s2 = _fit_scores(levels[-1], targets, [second], conf.inlier_distance, _fs(conf))[0]
        rivals.append((s2, second))
        res.details["rival_margin"] = float(best - max(rival, s2))
    if res.ok and res.details["rival_margin"] < conf.min_rival_margin:
        res.ok = False
        res.reason = (f"ambiguous: another depth-only pose fits almost as well (margin "
                      f"{res.details['rival_margin']:.3f} < {conf.min_rival_margin:.3f})")
    s_r, T_r = max(rivals, key=lambda x: x[0]) if rivals else (-1.0, None)
    # a rival is judged again only where it fits the depth as well as a reported pose must, on the
    # candidates that include the keyframe it was seeded from (``min_fitness`` on its score)
    if res.ok and neighbours is not None and s_r >= conf.min_fitness:
        deadline.check("the depth-only rival's keyframes")
        res = _rejudged(res, levels[-1], sc, T_r, neighbours, conf,
                        finish=(lambda T2: fine([T2])[0]) if T_r is second else None)
    return res


def _rejudged(res: IcpResult, src: np.ndarray, sc: DepthQuery, T_rival: np.ndarray, neighbours,
              conf: IcpConfig, finish=None) -> IcpResult:
    """The depth-only winner ``res`` and its best rival judged once more, against one set of
    keyframes: the candidates and the map's keyframes that see each of the two poses
    (``neighbours(T)``). Retrieval chose the candidates for the query's look, so they may cover one
    of two places that fit the depth better than the other (a room with two alike walls): judged on
    the candidates alone, the better-covered place wins. Within ``min_rival_margin`` of each other
    the pose is ambiguous and refused; a rival clearly better is the pose, when it passes the gate
    on these keyframes (``rival_margin_near`` is then its margin over the former winner)."""
    T = res.T_wc
    seen = {v.name for v in sc.candidates if _has_depth(v)}
    extra = []
    for v in list(neighbours(T)) + list(neighbours(T_rival)):
        if v.name not in seen and _has_depth(v):
            seen.add(v.name)
            extra.append(v)
    stacks = [sc.stack] + ([_Stack([_target(v) for v in extra])] if extra else [])
    a, b = _union_scores(src, stacks, [T, T_rival], conf.inlier_distance, _fs(conf))
    margin = float(a - b)
    near = {"rival_margin_near": abs(margin), "rival_keyframes": len(seen)}
    if margin <= -conf.min_rival_margin:
        if finish is not None:          # the fine levels, which a second opinion went without
            T_rival = finish(T_rival)
        st = _Stack(sc.stack.targets + stacks[-1].targets) if extra else sc.stack
        ev = evaluate(src, st, T_rival, conf.inlier_distance, _fs(conf), information=True)
        other = _gated(T_rival, ev, conf, 1, {**{k: res.details[k] for k in ("hypotheses", "own_constraint")}, **near,
                                             "agreeing": 1, "rival_margin": res.details["rival_margin"],
                                             "source": "the search's rival, better on the keyframes of both places"})
        if other.ok:
            return other
        res.ok = False
        res.reason = (f"ambiguous: the search's rival fits better on the keyframes that see each pose (margin "
                      f"{-margin:.3f}) but fails the gate there: {other.reason}")
        res.details.update(near)
        return res
    res.details.update(near)
    if margin < conf.min_rival_margin:
        res.ok = False
        res.reason = (f"ambiguous: another depth-only pose fits as well, each judged by the map's keyframes "
                      f"that see it (margin {margin:.3f} < {conf.min_rival_margin:.3f})")
    return res


def _gated(T: np.ndarray, ev: dict, conf: IcpConfig, agreeing: int, details: dict) -> IcpResult:
    """The depth-only gate on ``evaluate``'s evidence ``ev`` of pose T (all but the rival margin,
    which only a search over hypotheses has): fitness, residual, free space, the constraints."""
    res = IcpResult(False, T, fitness=ev["fitness"], rmse=ev["rmse"], violation=ev["violation"],
                    constraint=ev["constraint"], inliers=ev["inliers"], num_points=ev["points"],
                    agreeing=agreeing, details={**ev, **details})
    res.confidence = float(max(0.0, min(1.0, (ev["fitness"] - conf.min_fitness) / max(1 - conf.min_fitness, 1e-6)))
                           * max(0.0, 1.0 - ev["violation"] / max(conf.max_violation, 1e-6) / 2))
    if ev["fitness"] < conf.min_fitness:
        res.reason = f"depth does not fit the keyframes (fitness {ev['fitness']:.2f} < {conf.min_fitness:.2f})"
    elif not ev["rmse"] <= conf.max_rmse:
        res.reason = f"high depth residual ({ev['rmse'] * 100:.1f} cm > {conf.max_rmse * 100:.1f} cm)"
    elif ev["violation"] > conf.max_violation:
        res.reason = f"depth crosses keyframe free space ({ev['violation']:.2f} > {conf.max_violation:.2f})"
    elif ev["constraint"] < conf.min_constraint:
        res.reason = f"geometry leaves the pose unconstrained ({ev['constraint']:.3f} < {conf.min_constraint:.3f})"
    elif ev["constraint_rot"] < conf.min_constraint_rot:
        res.reason = (f"geometry leaves the rotation unconstrained ({ev['constraint_rot']:.4f} < "
                      f"{conf.min_constraint_rot:.4f})")
    else:
        res.ok = True
    return res


def depth_pose_at(query_depth: np.ndarray, intrinsics: Intrinsics, candidates, T: np.ndarray,
                  conf: IcpConfig | None = None, scene: DepthQuery | None = None) -> IcpResult:
    """The depth-only gate on one pose that already fits the query depth, with no search: the depth
    refinement of a feature pose whose place the colour's keypoints settled but whose colour and
    depth disagree (``estimate_pose``). There is no rival margin: the place is not the depth's to
    choose. The evidence is that of ``localize_depth``'s winner: its finest level's points, the same
    draw, so that the information (and the pose's covariance) is on the same footing."""
    conf = conf or IcpConfig()
    sc = _scene(query_depth, intrinsics, candidates, conf, scene)
    if query_depth is None or sc.stack is None:
        return IcpResult(False, None, reason="no depth at the refined pose")
    src = _levels(sc, conf, np.random.default_rng(conf.seed))[-1]
    if len(src) < 50:
        return IcpResult(False, None, reason=f"too little valid query depth ({len(src)} points)")
    ev = evaluate(src, sc.stack, np.asarray(T, np.float64), conf.inlier_distance, _fs(conf), information=True)
    return _gated(np.asarray(T, np.float64), ev, conf, 1, {"agreeing": 1, "hypotheses": 1,
                                                           "source": "the depth refinement"})


def _refine(query_depth, intrinsics, candidates, T_init, conf: IcpConfig, levels, step,
            max_points: int | None = None, scene: DepthQuery | None = None) -> np.ndarray | None:
    """ICP over the given pyramid levels, ``step(src, targets, T, level) -> T`` per level; None
    without usable depth."""
    if query_depth is None:
        return None
    sc = _scene(query_depth, intrinsics, candidates, conf, scene)
    if sc.stack is None:
        return None
    targets = sc.stack
    rng = np.random.default_rng(conf.seed)
    T = np.asarray(T_init, np.float64)
    for i in levels:
        src = _subsample(sc.points(conf.strides[i]), max_points or conf.max_points, rng)
        if len(src) < 50:
            return None
        T = step(src, targets, T, i)
    return T


def _last_levels(conf: IcpConfig) -> range:
    n = len(conf.strides)
    return range(max(n - conf.refine_levels, 0), n)


def refine_pose(query_depth: np.ndarray, intrinsics: Intrinsics, candidates, T_init: np.ndarray,
                conf: IcpConfig | None = None, all_levels: bool = False,
                scene: DepthQuery | None = None) -> np.ndarray | None:
    """Point-to-plane ICP from a pose that is already close (e.g. from features): the last
    ``conf.refine_levels`` levels of ``conf``, or every level coarse-to-fine with ``all_levels``.
    None without usable depth."""
    conf = conf or IcpConfig()
    levels = range(len(conf.strides)) if all_levels else _last_levels(conf)
    return _refine(query_depth, intrinsics, candidates, T_init, conf, levels,
                   lambda src, tg, T, i: align(src, tg, T, conf.thresholds[i], conf.iterations[i], conf.huber,
                                               conf.noise_weights, conf.tolerance),
                   max_points=conf.refine_points, scene=scene)


def refine_joint(query_depth: np.ndarray, intrinsics: Intrinsics, candidates, T_init: np.ndarray,
                 feat_cam: np.ndarray, feat_world: np.ndarray, conf: IcpConfig | None = None,
                 scene: DepthQuery | None = None) -> np.ndarray | None:
    """``_align_joint`` over the last ``conf.refine_levels`` levels; None without usable depth."""
    conf = conf or IcpConfig()
    return _refine(query_depth, intrinsics, candidates, T_init, conf, _last_levels(conf),
                   lambda src, tg, T, i: _align_joint(src, tg, T, conf.thresholds[i], conf.iterations[i],
                                                     feat_cam, feat_world, conf.huber),
                   max_points=conf.refine_points, scene=scene)


def depth_evidence(query_depth: np.ndarray, intrinsics: Intrinsics, candidates, T: np.ndarray,
                   conf: IcpConfig | None = None, scene: DepthQuery | None = None,
                   information: bool = False) -> dict | None:
    """How well the query depth fits the candidates' depth at pose T (``evaluate`` at the finest
    level; with ``information`` its point-to-plane information too)."""
    conf = conf or IcpConfig()
    if query_depth is None:
        return None
    sc = _scene(query_depth, intrinsics, candidates, conf, scene)
    if sc.stack is None:
        return None
    rng = np.random.default_rng(conf.seed)
    src = _subsample(sc.points(conf.strides[-1]), conf.check_points, rng)
    if len(src) < 50:
        return None
    return evaluate(src, sc.stack, T, conf.inlier_distance, _fs(conf), information=information)
