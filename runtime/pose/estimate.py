"""Pose from retrieved keyframes: pooled matches, RANSAC-Kabsch (or PnP), refinement, an honest gate.

``estimate_pose(query_feats, query_depth, intrinsics, candidates, conf)`` turns the query's local
features and depth plus the top-k retrieved keyframes (``KeyframeView``: features with world-frame
3D points, and optionally a small depth image for ICP) into a ``PoseEstimate``:

1. match the query against each of the first ``conf.topk`` candidates (mutual NN + ratio test),
   keep matches whose keyframe point has valid 3D, pool them;
2. lift the matched query keypoints with the query depth (keypoints on depth edges or holes are
   rejected by ``geometry.lift_keypoints``); with enough 3D points: RANSAC-Kabsch with a metric
   threshold and least-squares refit, giving T_wc (query camera -> world); otherwise PnP-RANSAC
   (``cv2.solvePnPRansac``) on the 2D-3D matches;
3. optional refinement (``conf.refine``): Levenberg-Marquardt on the reprojection error of the
   inliers (``"pnp"``) and/or point-to-plane ICP of the query depth against the candidates' depth
   (``"icp"``);
4. the gate: a pose is reported (``ok``) only when its evidence passes every test of
   ``conf`` (inliers, inlier ratio, spread of the inliers, residual, agreement with the candidate
   keyframes); otherwise ``ok`` is False and ``reason`` says which test failed;
5. when colour features give nothing usable and the query has depth, depth-only ICP against the
   candidates' depth (``icp.localize_depth``) with its own fitness gate (``method == "icp"``).

All thresholds are data (``PoseConfig``); their defaults and how they were calibrated (on the map
frames, never on benchmark queries) are in docs/pose.md.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ..core.budget import NO_DEADLINE, Deadline
from ..core.camera import Intrinsics
from ..core.errors import InputError
from ..core.geometry import (
    inv_se3,
    lift_keypoints,
    project,
    ransac_iterations,
    ransac_kabsch,
    rotation_error_deg,
    se3,
    transform,
    translation_error,
)
from ..features.base import Features
from .config import PoseConfig, for_query
from .covariance import pixel_information, point_information
from .icp import (
    DepthQuery,
    depth_evidence,
    depth_pose_at,
    localize_depth,
    refine_joint,
    refine_pose,
)
from .matching import match_descriptors


@dataclass
class PoseEstimate:
    ok: bool
    T_wc: np.ndarray | None              # the reported pose (None unless ok)
    reason: str = ""                     # "" when ok, otherwise why not
    confidence: float = 0.0
    inliers: int = 0                     # unique query keypoints in the inlier set (ICP: inlier points)
    num_correspondences: int = 0
    method: str = ""                     # kabsch | pnp | icp
    T_attempt: np.ndarray | None = None  # the pose that was tested, also when the gate rejected it
    inlier_ratio: float = 0.0
    rmse: float = float("nan")           # metres (kabsch, icp) or pixels (pnp)
    spread: float = 0.0
    support: dict = field(default_factory=dict)    # keyframe name -> inlier count
    timings: dict = field(default_factory=dict)    # stage -> milliseconds
    details: dict = field(default_factory=dict)
    # the 6x6 information of the evidence the pose was fitted on (``covariance``), uncalibrated;
    # None unless ok
    information: np.ndarray | None = None
    # the depth refinement's pose minus the features' (``covariance.disagreement_variance``)
    disagreement: np.ndarray | None = None


def pool_correspondences(query_feats: Features, candidates, conf: PoseConfig, which=None, executor=None,
                         rows: np.ndarray | None = None):
    """Matches against each candidate (or those numbered in ``which``), pooled: (query index, world
    point, candidate index) arrays. ``executor``: a worker thread for half of each matching.
    ``rows``: the query keypoints with depth that take part (``_liftable``), and then only the
    keyframes' keypoints with a 3D point; None: all of both (matches to keyframe keypoints without
    a 3D point are dropped after matching)."""
    qi, Xw, ci = [], [], []
    ratio = conf.ratio_binary if query_feats.binary else conf.ratio
    dq = query_feats.descriptors if rows is None else query_feats.descriptors[rows]
    for c, kf in enumerate(candidates):
        if which is not None and c not in which:
            continue
        if len(kf.features) == 0:
            continue
        kidx, dk = kf.with_points() if rows is not None else (None, kf.features.descriptors)
        m = match_descriptors(dq, dk, ratio=ratio, executor=executor)
        if len(m) == 0:
            continue
        if rows is None:
            m = m[np.asarray(kf.valid, bool)[m[:, 1]]]
        else:
            m[:, 0], m[:, 1] = rows[m[:, 0]], kidx[m[:, 1]]
        qi.append(m[:, 0])
        Xw.append(np.asarray(kf.points_w, np.float64)[m[:, 1]])
        ci.append(np.full(len(m), c))
    if not qi:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(qi), np.concatenate(Xw), np.concatenate(ci)


def inlier_spread(points: np.ndarray) -> float:
    """Second principal standard deviation (metres): small for a point blob or a line of points."""
    if len(points) < 3:
        return 0.0
    ev = np.linalg.eigvalsh(np.cov(np.asarray(points, np.float64).T))
    return float(math.sqrt(max(ev[1], 0.0)))


def _keyframe_agreement(T_wc: np.ndarray, candidates, support_idx) -> tuple[float, float]:
    """Distance (m) and angle (deg) from T_wc to the nearest keyframe that supplied inliers."""
    best_d, best_a = float("inf"), float("inf")
    for c in support_idx:
        Tk = candidates[c].T_wc
        d = float(np.linalg.norm(Tk[:3, 3] - T_wc[:3, 3]))
        if d < best_d:
            best_d, best_a = d, rotation_error_deg(T_wc, Tk)
    return best_d, best_a


def _confidence_from_evidence(inliers: int, inlier_ratio: float, spread: float, conf: PoseConfig,
                             min_spread: float | None = None) -> float:
    """A score in [0, 1) that grows with the inlier count, the inlier ratio and the spread.

    Each term is 1 - exp(-x / scale) with its scale at the gate threshold, so a pose just at every
    threshold scores about 0.25 and one with three times the evidence on each about 0.86.
    ``min_spread``: the spread threshold at the inliers' range (None: ``conf.min_spread``).
    """
    a = 1.0 - math.exp(-inliers / max(conf.min_inliers, 1))
    b = 1.0 - math.exp(-inlier_ratio / max(conf.min_inlier_ratio, 1e-6))
    s = 1.0 - math.exp(-spread / max(conf.min_spread if min_spread is None else min_spread, 1e-6))
    return float(a * b * s)


def _solve_kabsch(P, Q, conf: PoseConfig):
    res = ransac_kabsch(P, Q, threshold=conf.threshold, confidence=conf.ransac_confidence,
                        max_iterations=conf.max_iterations, seed=conf.seed, refit_rounds=conf.refit_rounds,
                        min_spread=0.01 * (conf.scale or 1.0))
    if res is None:
        return None, None, float("nan")
    return res.T, res.inliers, res.rmse


def _solve_pnp(Xw, uv, intr: Intrinsics, conf: PoseConfig):
    if len(Xw) < 6:
        return None, None, float("nan")
    K = intr.K
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(Xw, np.float64), np.ascontiguousarray(uv, np.float64), K, None,
        iterationsCount=conf.pnp_iterations, reprojectionError=conf.pnp_reprojection_px,
        confidence=0.9999, flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < 4:
        return None, None, float("nan")
    mask = np.zeros(len(Xw), bool)
    mask[inl.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(Xw[mask], uv[mask], K, None, rvec, tvec)
    T_cw = se3(cv2.Rodrigues(rvec)[0], tvec.ravel())
    err = _reprojection_errors(T_cw, Xw, uv, intr)
    mask = err < conf.pnp_reprojection_px
    rmse = float(np.sqrt(np.mean(err[mask] ** 2))) if mask.any() else float("nan")
    return inv_se3(T_cw), mask, rmse


def _reprojection_errors(T_cw, Xw, uv, intr: Intrinsics) -> np.ndarray:
    Xc = transform(T_cw, Xw)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * Xc[:, 0] / z + intr.cx
        v = intr.fy * Xc[:, 1] / z + intr.cy
    e = np.hypot(u - uv[:, 0], v - uv[:, 1])
    return np.where(z > 1e-6, e, np.inf)


def _refine_pnp(T_wc, Xw, uv, intr: Intrinsics):
    """LM on the reprojection error of the inlier 2D-3D matches, from T_wc."""
    T_cw = inv_se3(T_wc)
    rvec = cv2.Rodrigues(T_cw[:3, :3])[0]
    tvec = T_cw[:3, 3].reshape(3, 1).copy()
    rvec, tvec = cv2.solvePnPRefineLM(np.ascontiguousarray(Xw, np.float64),
                                      np.ascontiguousarray(uv, np.float64), intr.K, None, rvec, tvec)
    return inv_se3(se3(cv2.Rodrigues(rvec)[0], tvec.ravel()))


def estimate_pose(query_feats: Features | None, query_depth: np.ndarray | None, intrinsics: Intrinsics,
                  candidates, conf: PoseConfig | None = None, scene: DepthQuery | None = None,
                  executor=None, deadline: Deadline = NO_DEADLINE, neighbours=None) -> PoseEstimate:
    """The query camera's pose T_wc from its features/depth and the retrieved keyframes (see module doc).

    ``scene``: the query depth against these candidates already prepared (``icp.DepthQuery``, e.g.
    built while the features were extracted); it changes no result. ``executor``: a
    ``concurrent.futures`` executor whose free worker takes half of each descriptor matching.
    ``deadline`` (``core.budget``) is asked before the refinement, the depth check and the
    depth-only fallback start; once it is spent it raises ``BudgetExceeded``. ``neighbours(T, n)``:
    the ``n`` map keyframe views that best see a camera at T, for the depth check of a feature pose
    the candidates' depth refuses (``PoseConfig.depth_check_views``) and the depth-only fallback's
    rival (``icp.localize_depth``); None: the candidates alone judge them."""
    conf = conf or PoseConfig()
    if conf.method not in ("auto", "features", "icp"):
        raise InputError(f"PoseConfig.method must be auto, features or icp, got {conf.method!r}")
    if conf.gate not in ("full", "inliers"):
        raise InputError(f"PoseConfig.gate must be full or inliers, got {conf.gate!r}")
    if conf.refused_refinement not in ("rotation", "pnp", "kabsch"):
        raise InputError(f"PoseConfig.refused_refinement must be rotation, pnp or kabsch, got {conf.refused_refinement!r}")
    if conf.disagreement not in ("refuse", "features"):
        raise InputError(f"PoseConfig.disagreement must be refuse or features, got {conf.disagreement!r}")
    if conf.disagreement_fallback not in ("refinement", "search"):
        raise InputError("PoseConfig.disagreement_fallback must be refinement or search, got "
                         f"{conf.disagreement_fallback!r}")
    if conf.refine_targets not in ("support", "all"):
        raise InputError(f"PoseConfig.refine_targets must be support or all, got {conf.refine_targets!r}")
    cands = list(candidates)[: max(conf.topk, 1)]
    timings: dict = {}
    if query_depth is not None:
        query_depth = np.asarray(query_depth, np.float32)
        if query_depth.shape != (intrinsics.height, intrinsics.width):
            raise InputError(f"query depth is {query_depth.shape[1]}x{query_depth.shape[0]}, "
                             f"intrinsics say {intrinsics.width}x{intrinsics.height}")
    if not cands:
        return PoseEstimate(False, None, reason="no candidate keyframes", timings=timings)
    conf = for_query(conf, query_depth)

    est = None
    # the query depth and the candidates' ICP targets, prepared once for refinement, depth check
    # and depth-only ICP (lazily: nothing is built unless one of them runs)
    if scene is None or scene.depth is not query_depth or len(scene.candidates) != len(cands) \
            or scene.max_range != conf.icp.max_range or any(a is not b for a, b in zip(scene.candidates, cands)):
        scene = DepthQuery(query_depth, intrinsics, cands, conf.icp)
    if conf.method in ("auto", "features") and query_feats is not None and len(query_feats) > 0:
        est = _feature_pose(query_feats, query_depth, intrinsics, cands, conf, timings, scene, executor, deadline,
                            neighbours)
        if est.ok:
            return est
    if conf.method in ("auto", "icp") and scene.usable:
        deadline.check("the depth-only fallback")
        t0 = time.perf_counter()
        init = None
        if est is not None and est.T_attempt is not None and est.inliers >= conf.icp.min_feature_inliers_as_seed:
            init = [est.T_attempt]
        # colour and depth disagreed at a place the colour's keypoints settled: the depth's own pose
        # there (the refinement) is gated as a depth-only pose first, without a search over places;
        # only when it fails does the search run
        T_dep = (est.details.get("T_depth") if est is not None and conf.disagreement_fallback == "refinement"
                 else None)
        r = depth_pose_at(query_depth, intrinsics, cands, T_dep, conf.icp, scene=scene) if T_dep is not None else None
        if r is None or not r.ok:
            r = localize_depth(query_depth, intrinsics, cands, conf.icp, extra_hypotheses=init, scene=scene,
                               deadline=deadline, neighbours=neighbours)
        timings["icp"] = (time.perf_counter() - t0) * 1e3
        icp_est = PoseEstimate(
            r.ok, r.T_wc if r.ok else None, reason=r.reason, confidence=r.confidence,
            inliers=r.inliers, num_correspondences=r.num_points, method="icp", T_attempt=r.T_wc,
            inlier_ratio=r.fitness, rmse=r.rmse, timings=timings, details=r.details,
            information=r.details.get("information"))
        why = _colour_contradicts(icp_est.T_wc, est, intrinsics, conf) if icp_est.ok else ""
        if why:
            icp_est.ok, icp_est.T_wc, icp_est.information, icp_est.reason = False, None, None, why
        if icp_est.ok or est is None:
            if not icp_est.ok and est is None and query_feats is not None and len(query_feats) == 0:
                icp_est.reason = f"no local features; depth-only: {r.reason}"
            return icp_est
        est.reason = f"{est.reason}; depth-only: {icp_est.reason}"
        est.details["icp"] = r.details
        return est
    if est is None:
        if query_feats is None or len(query_feats) == 0:
            why = "no local features in the query"
        else:
            why = "no usable method"
        if conf.method != "features" and not scene.usable:
            why += " and no depth for depth-only ICP"
        return PoseEstimate(False, None, reason=why, timings=timings)
    return est


def _colour_contradicts(T_wc, est: PoseEstimate | None, intr: Intrinsics, conf: PoseConfig) -> str:
    """Why the colour refutes a depth-only pose T_wc, or "": a refused feature attempt with at least
    the gate's inlier count whose inliers, seen from T_wc, are less than ``depth_only_colour_in_view``
    in front of the camera and inside the image (the colour image shows what the camera looks at;
    a depth-only pose turned away from it fits the depth of another view)."""
    got = None if est is None else est.details.get("colour_inliers")
    if got is None or conf.depth_only_colour_in_view <= 0 or T_wc is None:
        return ""
    need = conf.min_inliers if est.method == "kabsch" else conf.pnp_min_inliers
    if est.inliers < need:
        return ""
    Xc = transform(inv_se3(T_wc), got[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = project(Xc, intr).T
    seen = float(np.mean((Xc[:, 2] > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)))
    if seen >= conf.depth_only_colour_in_view:
        return ""
    return (f"the colour contradicts the depth-only pose: {100 * seen:.0f} % of the feature attempt's "
            f"{est.inliers} inliers in view from it (< {100 * conf.depth_only_colour_in_view:.0f} %)")


def _solve(query_feats, lifted, intr, qi, Xw, conf: PoseConfig):
    """(T, inlier mask over the correspondences, rmse, method, query pixels) from pooled matches.
    ``lifted``: ``lift_keypoints`` of every query keypoint (None without query depth)."""
    n = len(qi)
    uv = query_feats.keypoints[qi].astype(np.float64)
    use_3d = False
    if lifted is not None:
        Pq, vq = lifted[0][qi], lifted[1][qi]
        use_3d = int(vq.sum()) >= conf.min_depth_points
    if use_3d:
        T, inl_sub, rmse = _solve_kabsch(Pq[vq], Xw[vq], conf)
        inl = np.zeros(n, bool)
        if T is not None:
            inl[np.flatnonzero(vq)[inl_sub]] = True
        return T, inl, rmse, "kabsch", uv
    T, inl, rmse = _solve_pnp(Xw, uv, intr, conf)
    return T, inl, rmse, "pnp", uv


def _strong_alone(query_feats, lifted, intr, qi, Xw, conf: PoseConfig):
    """The 3D-3D solution of the first candidate's matches when it passes the early-exit bar, else None."""
    if len(qi) < max(conf.min_correspondences, conf.early_inliers):
        return None
    T, inl, rmse, method, uv = _solve(query_feats, lifted, intr, qi, Xw, conf)
    if T is None or method != "kabsch":
        return None
    uniq = len(np.unique(qi[inl]))
    if uniq >= conf.early_inliers and uniq / max(len(np.unique(qi)), 1) >= conf.early_ratio:
        return T, inl, rmse, method, uv
    return None


def _retrieval_agrees(cands, conf: PoseConfig) -> bool:
    """Whether the first two candidates show the same place (within ``max_keyframe_distance`` and
    ``max_keyframe_angle`` of each other): only then may the first alone decide (the early exit).
    Where they do not, a repeated texture or object may have put the first one at its copy, and
    the others must be heard."""
    A, B = cands[0].T_wc, cands[1].T_wc
    return (float(np.linalg.norm(A[:3, 3] - B[:3, 3])) <= conf.max_keyframe_distance
            and rotation_error_deg(A, B) <= conf.max_keyframe_angle)


def _add_ms(timings: dict, key: str, t0: float) -> float:
    """Add the milliseconds since ``t0`` to ``timings[key]``; returns now."""
    t = time.perf_counter()
    timings[key] = timings.get(key, 0.0) + (t - t0) * 1e3
    return t


def _liftable(lifted, conf: PoseConfig) -> np.ndarray | None:
    """The query keypoints to match (``conf.depth_only_share``): those with depth when they are at
    least that share of all and ``min_depth_points``; None (all) otherwise."""
    if conf.depth_only_share > 1.0 or lifted is None:
        return None
    ok = lifted[1]
    rows = np.flatnonzero(ok)
    if len(rows) < max(conf.min_depth_points, conf.depth_only_share * len(ok)):
        return None
    return rows


def _feature_pose(query_feats, query_depth, intr, cands, conf: PoseConfig, timings, scene: DepthQuery,
                  executor=None, deadline: Deadline = NO_DEADLINE, neighbours=None) -> PoseEstimate:
    t0 = time.perf_counter()
    solved = None
    # every query keypoint lifted once: the matching's choice, the solvers and the gate index it
    lifted = (None if query_depth is None else
              lift_keypoints(query_feats.keypoints.astype(np.float64), query_depth, intr))
    rows = _liftable(lifted, conf)
    if conf.early_inliers > 0 and len(cands) >= 2 and query_depth is not None and _retrieval_agrees(cands, conf):
        # early exit: the first candidate alone; when it is not enough, its matches are kept and
        # pooled with the others'
        qi, Xw, ci = pool_correspondences(query_feats, cands, conf, which={0}, executor=executor, rows=rows)
        t0 = _add_ms(timings, "match", t0)
        solved = _strong_alone(query_feats, lifted, intr, qi, Xw, conf)
        t0 = _add_ms(timings, "kabsch", t0)
        if solved is None:
            rest = pool_correspondences(query_feats, cands, conf, which=set(range(1, len(cands))),
                                        executor=executor, rows=rows)
            qi, Xw, ci = (np.concatenate([a, b]) for a, b in zip((qi, Xw, ci), rest))
    else:
        qi, Xw, ci = pool_correspondences(query_feats, cands, conf, executor=executor, rows=rows)
    if rows is not None and solved is None and len(qi) < conf.min_depth_points:
        # too few 3D-3D matches: every query keypoint, for the 2D-3D (PnP) path
        qi, Xw, ci = pool_correspondences(query_feats, cands, conf, executor=executor)
    t1 = _add_ms(timings, "match", t0)
    n = len(qi)
    base = dict(num_correspondences=n, timings=timings)
    if n < conf.min_correspondences:
        return PoseEstimate(False, None, reason=f"too few matches ({n} < {conf.min_correspondences})",
                            method="kabsch" if query_depth is not None else "pnp", **base)
    T, inl, rmse, method, uv = solved if solved is not None else _solve(query_feats, lifted, intr, qi, Xw, conf)
    t2 = _add_ms(timings, method, t1)
    if T is None:
        return PoseEstimate(False, None, reason="no consistent pose (RANSAC found no inlier set)",
                            method=method, **base)
    if "pnp" in conf.refine and inl.sum() >= 6:
        T = _refine_pnp(T, Xw[inl], uv[inl], intr)
    counted = _inlier_stats(T, inl, qi, Xw, method, lifted, conf)
    refusal = _count_refusal(counted, rmse, method, conf)
    if refusal and _spread_waivable(counted, rmse, method, conf, scene):
        refusal = ""        # the depth check decides (``_gate``)
    rival = None
    if (conf.max_rival_ratio > 0 and conf.gate == "full" and method == "kabsch" and solved is None
            and not refusal):
        rival = _rival(T, inl, qi, Xw, ci, lifted, cands, counted.uniq, conf, query_depth, intr, scene)
        t2 = _add_ms(timings, "rival", t2)
    if rival is not None and not rival.get("ruled_out"):
        # another place explains the colour's matches almost as well, and the depth cannot tell
        # them apart either: neither is trusted
        est = _gate(T, inl, rmse, qi, uv, Xw, ci, method, query_depth, intr, lifted, cands, conf, base, scene,
                    counted=counted, check_depth=False)
        est.ok, est.T_wc, est.information = False, None, None
        depth = (f"; the depth fits there too (fitness {rival['fitness']:.2f}, free-space violation "
                 f"{rival['violation']:.2f})" if "fitness" in rival else "")
        est.reason = (f"ambiguous: keyframe {rival['keyframe']}'s matches alone put the camera elsewhere "
                      f"({rival['distance']:.2f} m, {rival['angle']:.0f} deg away) with {rival['inliers']} inliers "
                      f"({rival['ratio']:.2f} of {counted.uniq} >= {conf.max_rival_ratio:.2f}){depth}")
        est.details["rival"] = rival
        est.details["early_exit"] = 0
        return est
    if refusal:
        # refused whatever the depth says (the counts, the spread and the residual do not change
        # with the depth refinement): neither the refinement nor the depth check runs
        est = _gate(T, inl, rmse, qi, uv, Xw, ci, method, query_depth, intr, lifted, cands, conf, base, scene,
                    counted=counted, check_depth=False)
        est.details["early_exit"] = int(solved is not None)
        return est
    refined = {}
    T_depth = None          # the pose that fits the query depth: what the depth check tests
    if ("icp" in conf.refine or "joint" in conf.refine) and method == "kabsch" and scene.usable:
        deadline.check("the depth refinement")
        rs = scene if conf.refine_targets == "all" else scene.subset(np.unique(ci[inl]))
        rc = rs.candidates
        if "joint" in conf.refine:
            Pq_in = lifted[0][qi[inl]]
            r = refine_joint(query_depth, intr, rc, T, Pq_in, Xw[inl], conf.icp, scene=rs)
        else:
            r = refine_pose(query_depth, intr, rc, T, conf.icp, scene=rs)
        if r is not None:
            shift = float(np.linalg.norm(r[:3, 3] - T[:3, 3]))
            turn = rotation_error_deg(r, T)
            refined = {"icp_shift": shift, "icp_turn": turn, "icp_refined": 0,
                       # the depth's pose minus the features' (position, rotation vector): two fits
                       # on different evidence; their disagreement enters the covariance
                       "icp_delta": np.concatenate([r[:3, 3] - T[:3, 3],
                                                    cv2.Rodrigues(r[:3, :3] @ T[:3, :3].T)[0].ravel()])}
            if shift <= conf.icp.max_refine_shift and turn <= conf.icp.max_refine_turn:
                T_depth = r
                T_new, decided = _refined_pose(T, r, Xw[inl], uv[inl], intr, conf)
                refined.update(decided)
                if T_new is not T:
                    refined["T_unrefined"], refined["icp_refined"], T = T, 1, T_new
            else:
                refined["refine_why"] = (f"refused: it moved the pose {shift:.3f} m / {turn:.1f} deg (more than "
                                         f"{conf.icp.max_refine_shift:.3f} m / {conf.icp.max_refine_turn:.1f} deg)")
                refined["disagree"] = True
    if conf.refine:
        timings["refine"] = (time.perf_counter() - t2) * 1e3
    if conf.depth_check and method == "kabsch" and scene.usable:
        deadline.check("the depth check")
    est = _gate(T, inl, rmse, qi, uv, Xw, ci, method, query_depth, intr, lifted, cands, conf, base, scene,
                T_check=T_depth, refined=bool(refined.get("icp_refined")), counted=counted, neighbours=neighbours)
    est.details.update(refined)
    if rival is not None:
        est.details["rival"] = rival
    if est.ok and refined.get("disagree") and conf.disagreement == "refuse":
        # no pose fits both the colour's keypoints and the depth: neither is trusted on its own
        est.ok, est.T_wc, est.information = False, None, None
        est.reason = f"colour and depth disagree about the pose (the depth refinement {refined['refine_why']})"
        if T_depth is not None:
            est.details["T_depth"] = T_depth      # the depth's own pose at the colour's place
    est.disagreement = refined.get("icp_delta")
    est.details["early_exit"] = int(solved is not None)
    return est


def _depth_refuses(dev: dict | None, conf: PoseConfig) -> bool:
    """Whether depth evidence (``depth_evidence``) fails the gate's fitness or free-space bound."""
    return dev is not None and (dev["fitness"] < conf.min_depth_fitness or dev["violation"] > conf.max_depth_violation)


def _depth_check(query_depth, intr, cands, T, conf: PoseConfig, scene: DepthQuery, information: bool, neighbours,
                 details: dict) -> dict | None:
    """The depth check's evidence of pose T (``depth_evidence``) against the candidates; where it
    refuses T and ``neighbours`` is given, against the candidates and up to
    ``conf.depth_check_views`` map keyframes not among them that best see a camera at T: the map's
    surfaces where the camera is, not only where the candidates looked. Writes ``depth_fitness``,
    ``depth_violation``, ``depth_rmse`` and, after a second judgement, ``depth_views`` (the
    keyframes added and the candidates' own figures) into ``details``."""
    dev = depth_evidence(query_depth, intr, cands, T, conf.icp, scene=scene, information=information)
    if _depth_refuses(dev, conf) and neighbours is not None and conf.depth_check_views > 0:
        names = {c.name for c in cands}
        extra = [v for v in neighbours(T, conf.depth_check_views + len(cands))
                 if v.name not in names][: conf.depth_check_views]
        if extra:
            more = list(cands) + extra
            dev2 = depth_evidence(query_depth, intr, more, T, conf.icp, scene=scene.against(more),
                                  information=information)
            if dev2 is not None:
                details["depth_views"] = {"keyframes": [v.name for v in extra],
                                          "candidates_fitness": round(float(dev["fitness"]), 4),
                                          "candidates_violation": round(float(dev["violation"]), 4)}
                dev = dev2
    if dev is not None:
        details.update({"depth_fitness": dev["fitness"], "depth_violation": dev["violation"],
                        "depth_rmse": dev["rmse"]})
    return dev


def _rival(T, inl, qi, Xw, ci, lifted, cands, uniq: int, conf: PoseConfig, query_depth=None, intr=None,
           scene: DepthQuery | None = None) -> dict | None:
    """A pose elsewhere that one candidate keyframe's matches alone support with at least
    ``max_rival_ratio`` of T's ``uniq`` unique inlier keypoints, as {"keyframe", "inliers",
    "ratio" (over ``uniq``), "distance", "angle"[, "fitness", "violation", "ruled_out"]} (the
    strongest found), or None.

    Pooled matches of several keyframes can gather at a repeated structure's copy (a room's two
    symmetric halves) as many inliers as at the query's place; a rival of comparable count says the
    colour cannot tell the two apart. Each keyframe that gave T under a quarter of its inliers is
    searched by RANSAC-Kabsch alone, for as many iterations as finding such a rival among its
    matches needs (99 %; a keyframe with fewer matches than the rival count is not searched); a
    pose within ``rival_distance`` and ``rival_angle`` of T is T's place, not a rival. With the
    depth check on and the query's depth usable, the rival is tested as the gate tests a pose
    (``depth_evidence``: fitness and free-space violation at the rival's pose); one the depth
    refuses is ``ruled_out``: the depth tells the places apart where the colour cannot."""
    need = max(int(math.ceil(conf.max_rival_ratio * uniq)), conf.min_inliers)
    Pq, vq = lifted[0][qi], lifted[1][qi]
    own = np.bincount(ci[inl], minlength=len(cands))
    best, T_best = None, None
    for g in np.unique(ci):
        m = vq & (ci == g)
        k = int(m.sum())
        if k < need or own[g] >= 0.25 * inl.sum():
            continue
        its = int(min(math.ceil(ransac_iterations(need / k, 0.99)), conf.max_iterations))
        T2, inl2, _ = _solve_kabsch(Pq[m], Xw[m], replace(conf, max_iterations=its))
        if T2 is None:
            continue
        n2 = int(len(np.unique(qi[m][inl2])))
        d, a = translation_error(T2, T), rotation_error_deg(T2, T)
        if n2 < need or (d <= conf.rival_distance and a <= conf.rival_angle):
            continue
        if best is None or n2 > best["inliers"]:
            best = {"keyframe": cands[int(g)].name, "inliers": n2, "ratio": round(n2 / max(uniq, 1), 4),
                    "distance": round(float(d), 4), "angle": round(float(a), 2)}
            T_best = T2
    if best is not None and conf.depth_check and scene is not None and scene.usable:
        dev = depth_evidence(query_depth, intr, cands, T_best, conf.icp, scene=scene)
        if dev is not None:
            best.update(fitness=round(float(dev["fitness"]), 4), violation=round(float(dev["violation"]), 4),
                        ruled_out=_depth_refuses(dev, conf))
    return best


def colour_rotation(T_wc: np.ndarray, Xw: np.ndarray, uv: np.ndarray, intr: Intrinsics,
                    rounds: int = 2) -> np.ndarray:
    """``T_wc`` with its rotation replaced by the one that best points the camera's rays through the
    keypoints ``uv`` at the world points ``Xw``, its centre kept (Wahba's problem, by SVD; a second
    round without the rays more than 3x the median angle off)."""
    C = np.asarray(T_wc, np.float64)[:3, 3]
    d = np.asarray(Xw, np.float64) - C
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    b = np.stack([(uv[:, 0] - intr.cx) / intr.fx, (uv[:, 1] - intr.cy) / intr.fy, np.ones(len(uv))], 1)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    keep = np.ones(len(b), bool)
    R = np.asarray(T_wc, np.float64)[:3, :3]
    for _ in range(max(rounds, 1)):
        if keep.sum() < 3:
            break
        U, _, Vt = np.linalg.svd(b[keep].T @ d[keep])          # d ~ R b
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
        R = Vt.T @ D @ U.T
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", b @ R.T, d), -1.0, 1.0))
        keep = ang <= 3.0 * max(float(np.median(ang)), 1e-9)
    return se3(R, C)


def _median_reprojection(T_wc, Xw, uv, intr: Intrinsics) -> float:
    """Median reprojection error (px) of world points ``Xw`` at keypoints ``uv`` for the pose T_wc."""
    return float(np.median(_reprojection_errors(inv_se3(T_wc), Xw, uv, intr)))


def _refined_pose(T_feat, T_ref, Xw, uv, intr: Intrinsics, conf: PoseConfig):
    """The pose to report after the depth refinement, and what results.jsonl says of it: (pose,
    {"refine_why", "reprojection_px", "reprojection_refined_px"[, "reprojection_mixed_px"]}).

    The reported pose is the colour image's (the frame's timestamp and its keypoints are the
    colour's); a depth image taken a few milliseconds apart while the camera turns pulls the ICP
    refinement towards the depth's instant. The feature inliers' reprojection in the colour image
    is evidence the ICP was not fitted on: the refinement is kept when it leaves that error no
    worse than ``refine_rel`` of it plus ``refine_px``. Otherwise ``refused_refinement`` says what
    stands instead: the refined centre with the colour's rotation (``colour_rotation``), the
    reprojection minimised from the refined pose (PnP), or the feature pose, the first two only
    when they meet the same bound and the refinement moved the error by at most
    ``mixed_max_growth`` times (no mixed pose otherwise: colour and depth disagree). A map whose
    poses are the depth camera's (``refine_check`` False) takes the refinement unchecked."""
    e0, e1 = _median_reprojection(T_feat, Xw, uv, intr), _median_reprojection(T_ref, Xw, uv, intr)
    out = {"reprojection_px": e0, "reprojection_refined_px": e1}
    if conf.refine_check is False:
        return T_ref, {**out, "refine_why": "taken (the map's poses are the depth camera's: not checked)"}
    bound = e0 * (1.0 + conf.refine_rel) + conf.refine_px
    if e1 <= bound:
        return T_ref, {**out, "refine_why": f"taken: reprojection {e0:.2f} -> {e1:.2f} px"}
    why = f"refused: reprojection {e0:.2f} -> {e1:.2f} px (> {bound:.2f})"
    if conf.refused_refinement == "kabsch":
        return T_feat, {**out, "refine_why": why}
    what = "rotation" if conf.refused_refinement == "rotation" else "pose (PnP)"
    grown = conf.mixed_max_growth * e0 + conf.refine_px
    if conf.mixed_max_growth > 0 and e1 > grown:
        return T_feat, {**out, "disagree": True,
                        "refine_why": f"{why}; it moved them more than {conf.mixed_max_growth:g} times "
                                      f"(> {grown:.2f} px): no mixed pose"}
    Tc = colour_rotation(T_ref, Xw, uv, intr) if what == "rotation" else _refine_pnp(T_ref, Xw, uv, intr)
    ec = _median_reprojection(Tc, Xw, uv, intr)
    out["reprojection_mixed_px"] = ec
    if ec <= bound:
        return Tc, {**out, "refine_why": f"{why}; the colour's {what} at the depth's pose: reprojection "
                                         f"{e0:.2f} -> {ec:.2f} px"}
    return T_feat, {**out, "disagree": True,
                    "refine_why": f"{why}; the colour's {what} at the depth's pose: {ec:.2f} px (> {bound:.2f})"}


@dataclass
class _Counted:
    """What the gate counts of an inlier set, before any depth evidence (``_inlier_stats``)."""
    uniq: int                  # unique query keypoints among the inliers
    ratio: float               # ... over those among all correspondences
    Pc: np.ndarray             # the inliers in the query camera's frame
    spread: float              # ``inlier_spread`` of Pc (metres)
    min_spread: float          # the spread the inliers' range asks for
    at_range: float            # the inliers' median range over ``conf.ref_depth``


def _inlier_stats(T, inl, qi, Xw, method, lifted, conf: PoseConfig) -> _Counted:
    uniq = int(len(np.unique(qi[inl])))
    ratio = uniq / max(len(np.unique(qi)), 1)
    Pc = lifted[0][qi[inl]] if method == "kabsch" else transform(inv_se3(T), Xw[inl])
    # the spread the inliers' range asks for (min_spread holds at ref_depth)
    at_range = float(np.median(Pc[:, 2])) / conf.ref_depth if len(Pc) else 1.0
    min_spread = (conf.min_spread if method == "kabsch" else conf.pnp_min_spread) * at_range
    return _Counted(uniq, ratio, Pc, inlier_spread(Pc), min_spread, at_range)


def _count_refusal(c: _Counted, rmse: float, method: str, conf: PoseConfig, spread: bool = True) -> str:
    """The gate's reason to refuse an inlier set on its counts, spread and residual alone (no depth
    evidence, nothing the depth refinement changes), or "" when these pass. ``spread`` False: the
    spread is not tested (``_spread_waivable``)."""
    kab = method == "kabsch"
    min_inl = conf.min_inliers if kab else conf.pnp_min_inliers
    min_ratio = conf.min_inlier_ratio if kab else conf.pnp_min_inlier_ratio
    if c.uniq < min_inl:
        return f"low inliers ({c.uniq} < {min_inl})"
    if conf.gate == "inliers":
        return ""
    if c.ratio < min_ratio:
        return f"low inlier ratio ({c.ratio:.2f} < {min_ratio:.2f})"
    if spread and c.spread < c.min_spread:
        return f"inliers too concentrated ({c.spread:.3f} m < {c.min_spread:.3f} m)"
    if kab and not rmse <= conf.max_rmse:
        return f"high residual ({rmse * 100:.1f} cm > {conf.max_rmse * 100:.1f} cm)"
    if not kab and not rmse <= conf.pnp_max_rmse_px:
        return f"high reprojection error ({rmse:.1f} px > {conf.pnp_max_rmse_px:.1f} px)"
    return ""


def _spread_waivable(c: _Counted, rmse: float, method: str, conf: PoseConfig, scene: DepthQuery) -> bool:
    """Whether an inlier set refused by its spread alone goes on to the depth refinement and the
    depth check, which may report it (``PoseConfig.concentrated_max_violation``)."""
    return (conf.concentrated_max_violation is not None and method == "kabsch" and conf.depth_check
            and conf.gate == "full" and scene is not None and scene.usable and c.spread < c.min_spread
            and not _count_refusal(c, rmse, method, conf, spread=False))


def _gate(T, inl, rmse, qi, uv, Xw, ci, method, query_depth, intr, lifted, cands, conf: PoseConfig, base,
          scene: DepthQuery, T_check=None, refined: bool = False, counted: _Counted | None = None,
          check_depth: bool = True, neighbours=None) -> PoseEstimate:
    """The gate (module doc). ``T_check``: the pose that fits the query depth (its ICP refinement)
    for the depth check, when it differs from the reported ``T``; None: ``T``. ``refined``: the
    reported pose is the depth refinement's (its information then includes the depth's).
    ``counted``: ``_inlier_stats`` of these inliers, when already made; ``check_depth`` False: no
    depth check (for an inlier set ``_count_refusal`` refuses anyway). ``neighbours``: as
    ``estimate_pose``'s, for ``_depth_check``."""
    cnt = counted if counted is not None else _inlier_stats(T, inl, qi, Xw, method, lifted, conf)
    uniq, ratio, Pc, spread, min_spread, at_range = (cnt.uniq, cnt.ratio, cnt.Pc, cnt.spread, cnt.min_spread,
                                                     cnt.at_range)
    support_idx, counts = np.unique(ci[inl], return_counts=True)
    support = {cands[c].name: int(k) for c, k in zip(support_idx, counts)}
    d_kf, a_kf = _keyframe_agreement(T, cands, support_idx)
    confidence = _confidence_from_evidence(uniq, ratio, spread, conf, min_spread=min_spread)
    details = {"keyframe_distance": d_kf, "keyframe_angle": a_kf, "inlier_range": at_range * conf.ref_depth,
               # the inliers' world points and query pixels: what a depth-only pose is checked against
               "colour_inliers": (Xw[inl], uv[inl])}
    dev = None
    kab = method == "kabsch"
    if conf.depth_check and kab and scene.usable and check_depth:
        t0 = time.perf_counter()
        dev = _depth_check(query_depth, intr, cands, T if T_check is None else T_check, conf, scene, refined,
                           neighbours, details)
        base["timings"]["depth_check"] = (time.perf_counter() - t0) * 1e3
    est = PoseEstimate(False, None, confidence=confidence, inliers=uniq, method=method, T_attempt=T,
                       inlier_ratio=ratio, rmse=rmse, spread=spread, support=support,
                       details=details, **base)
    refusal = _count_refusal(cnt, rmse, method, conf)
    if (refusal and dev is not None and _spread_waivable(cnt, rmse, method, conf, scene)
            and dev["violation"] <= conf.concentrated_max_violation):
        # the depth confirms the concentrated pose; the tests below still apply
        details["spread_waived"] = {"spread": round(float(spread), 4), "bound": round(float(min_spread), 4),
                                    "violation": round(float(dev["violation"]), 4)}
        refusal = ""
    if refusal:
        est.reason = refusal
    elif conf.gate == "inliers":
        est.ok = True
        est.T_wc = T
    elif d_kf > conf.max_keyframe_distance or a_kf > conf.max_keyframe_angle:
        est.reason = (f"pose disagrees with its supporting keyframes ({d_kf:.2f} m, {a_kf:.0f} deg from "
                      f"the nearest)")
    elif dev is not None and dev["fitness"] < conf.min_depth_fitness:
        est.reason = (f"query depth does not fit the keyframes at this pose (fitness {dev['fitness']:.2f} < "
                      f"{conf.min_depth_fitness:.2f})")
    elif dev is not None and dev["violation"] > conf.max_depth_violation:
        est.reason = (f"query depth crosses keyframe free space at this pose ({dev['violation']:.2f} > "
                      f"{conf.max_depth_violation:.2f})")
    else:
        est.ok = True
        est.T_wc = T
    if est.ok:                          # what the covariance is made of, for a reported pose only
        est.information = (point_information(Pc, Xw[inl], T) if kab else pixel_information(Xw[inl], uv[inl], T,
                                                                                              intr))[0]
        if refined and dev is not None:     # the refinement fitted the pose to the depth too
            est.information = est.information + dev["information"]
    return est
