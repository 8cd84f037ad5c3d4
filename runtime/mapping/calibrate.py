"""What a map's own frames say about how to read its poses: calibrated at ``reloc-map build``.

``calibrate_refinement`` holds keyframes out as queries and asks which pose agrees with the map's
own poses: the colour image's (RANSAC-Kabsch on the features, refined by ICP only where the
feature inliers' reprojection agrees: ``PoseConfig.refine_check``), or the one that fits the
query's depth (always the ICP refinement). A map's trajectory may come from visual SLAM or motion
capture of the colour camera, so that its poses agree with the colour image; or from depth SLAM on
a sensor whose colour and depth are not registered (7-Scenes: KinectFusion poses, colour and depth
from two cameras), so that its poses agree with the depth. Where the depth's pose is clearly the
closer (``DEPTH_RULE``), the map is read as the depth camera's and the runtime reports the refined
pose; otherwise it reports the colour image's pose (the frame's timestamp is the colour's; a depth
image taken a few milliseconds apart while the camera turns pulls ICP towards another instant).

Held-out keyframes meet candidates farther than ``EXCLUDE_REL`` of the map's median depth (their
sequence neighbours left out), so that they are as far from their candidates as queries are.
Seeded; the figures it was chosen on go into the map header.
"""
from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np

from ..core.geometry import rotation_error_deg, translation_error
from ..pose.view import keyframe_view

# The map's poses are read as the depth camera's when the always-refined pose's median rotation
# error against them is below this share of the colour-checked pose's.
DEPTH_RULE = 0.8


MIN_KEYFRAMES = 20          # fewer: not calibrated, the shipped default (colour) applies


MIN_POSES = 10              # held-out keyframes that must give a pose


EXCLUDE_REL = 0.05          # candidates nearer than this share of the map's median depth are left out


def calibrate(rmap, frame_of, extractor, seed: int = 0, progress=None, conf=None) -> dict:
    """A map's calibration on its own keyframes: ``{"pose_reference": ..., "pose_gate": ...,
    "pose_covariance": ...}`` for its header (``calibrate_refinement``, then ``calibrate_gate`` and
    ``calibrate_covariance`` with the refinement check that reference implies). ``frame_of(k)``: keyframe k's source frame (``frames.Frame``, full
    resolution); ``extractor``: the map's local features; ``conf``: the shipped pose configuration
    (None: ``PoseConfig()``), scaled here to the map's median depth."""
    from ..pose.config import PoseConfig, scale_factor, scaled
    # the depth-only search where colour and depth disagree, as when these calibrations were chosen
    # (PoseConfig.disagreement_fallback)
    conf = replace(conf or PoseConfig(), disagreement_fallback="search")
    med = rmap.median_depth() or conf.ref_depth
    conf = scaled(conf, scale_factor(med, conf.ref_depth))
    views = [keyframe_view(rmap, k) for k in range(len(rmap))]
    ref = calibrate_refinement(views, lambda k: frame_of(k).depth(), rmap.intrinsics, conf, med, seed=seed,
                               progress=progress)
    conf = replace(conf, refine_check=ref.get("instant") != "depth")
    gate = calibrate_gate(views, lambda k: frame_of(k).rgbd(), rmap.intrinsics, extractor, conf, med, seed=seed,
                          progress=progress)
    cov = calibrate_covariance(views, lambda k: frame_of(k).rgbd(), rmap.intrinsics, extractor, conf, med,
                               seed=seed, progress=progress)
    return {"pose_reference": ref, "pose_gate": gate, "pose_covariance": cov}


def _offsets(T: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) and angle (deg) of every keyframe pose from keyframe k's."""
    return (np.linalg.norm(T[:, :3, 3] - T[k, :3, 3], axis=1),
            np.array([rotation_error_deg(Tj, T[k]) for Tj in T]))


def _candidates(T: np.ndarray, k: int, radius: float, n: int = 5) -> list[int]:
    """The n keyframes nearest to keyframe k in pose, farther than ``radius`` and within 60 degrees,
    its sequence neighbours (k-1, k+1) left out."""
    d, ang = _offsets(T, k)
    score = d + ang / 100.0
    idx = np.arange(len(T))
    score[np.abs(idx - k) <= 1] = np.inf
    score[ang > 60] = np.inf
    far = score.copy()
    far[d < radius] = np.inf
    if np.isfinite(far).sum() >= 3:          # a walk that turns on the spot has no far candidates
        score = far
    return [int(j) for j in np.argsort(score)[:n] if np.isfinite(score[j])]


def calibrate_refinement(views: list, depths, intrinsics, conf, median_depth: float, frames: int = 20,
                         seed: int = 0, progress=None) -> dict:
    """``{"instant": "colour" | "depth" | None, ...}`` with its figures (module doc).

    ``views``: every keyframe's ``pose.KeyframeView``; ``depths(k)``: keyframe k's full-resolution
    depth (metres); ``conf``: the pose configuration at the map's scale."""
    from ..pose.estimate import estimate_pose

    K = len(views)
    if K < MIN_KEYFRAMES:
        return {"instant": None, "reason": f"{K} keyframes (< {MIN_KEYFRAMES}): not calibrated"}
    T = np.stack([np.asarray(v.T_wc, np.float64) for v in views])
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(K, size=min(frames, K), replace=False))
    radius = EXCLUDE_REL * median_depth
    checked, unchecked = replace(conf, refine_check=True), replace(conf, refine_check=False)
    rows = []
    it = pick if progress is None else progress(pick, desc="calibrate pose", total=len(pick))
    for k in it:
        k = int(k)
        cands = [views[j] for j in _candidates(T, k, radius)]
        if not cands:
            continue
        depth = depths(k)
        col = estimate_pose(views[k].features, depth, intrinsics, cands, checked)
        dep = estimate_pose(views[k].features, depth, intrinsics, cands, unchecked)
        if not (col.ok and dep.ok and dep.details.get("icp_refined")):
            continue
        rows.append((rotation_error_deg(col.T_wc, T[k]), rotation_error_deg(dep.T_wc, T[k]),
                     translation_error(col.T_wc, T[k]), translation_error(dep.T_wc, T[k])))
    if len(rows) < MIN_POSES:
        return {"instant": None, "reason": f"{len(rows)} held-out keyframes gave a pose (< {MIN_POSES}): not calibrated"}
    a = np.array(rows)
    med = np.median(a, axis=0)
    depth = med[1] < DEPTH_RULE * med[0]
    return {"instant": "depth" if depth else "colour", "keyframes": len(rows),
            "rotation_deg_colour_checked": round(float(med[0]), 3), "rotation_deg_refined": round(float(med[1]), 3),
            "translation_m_colour_checked": round(float(med[2]), 4), "translation_m_refined": round(float(med[3]), 4),
            "rule": f"depth when the refined pose's median rotation error is below {DEPTH_RULE:g} x the "
                    f"colour-checked pose's"}


# The gate's thresholds that a map's calibration may make stricter, and the multipliers of the
# shipped value it tries (1 = shipped; never looser: a few dozen held-out keyframes can show that a
# threshold lets wrong poses through, not that a looser one would keep them out elsewhere).
# The feature gate's counts and ratios are left out: they fall with the query's image (blur, dark,
# fast motion), which a map's carefully recorded keyframes do not show, so they would be tightened
# against the wrong frames; its depth evidence depends on the scene's geometry, which they do show.
GATE_GRID = {
    "kabsch": {"min_depth_fitness": (1.0, 1.15, 1.3, 1.6), "max_depth_violation": (1.0, 0.75, 0.5, 0.35)},
    "icp": {"min_fitness": (1.0, 1.1, 1.2, 1.4), "max_rmse": (1.0, 0.8, 0.6), "max_violation": (1.0, 0.75, 0.5),
            "min_constraint": (1.0, 1.5, 2.0), "min_rival_margin": (1.0, 2.0, 4.0)},
}


GATE_FRAMES = 16            # held-out keyframes of the gate calibration


# A threshold is made stricter only as far as every correct held-out attempt that the shipped gate
# passes still clears it by this factor (a minimum at most 1/GATE_MARGIN of their weakest value, a
# maximum at least GATE_MARGIN times their largest). Held-out keyframes meet candidates from nearer
# than queries do (EXCLUDE_REL is a floor, queries are typically farther), so their depth evidence
# is better than a correct query's, and a threshold at their edge refuses correct queries
# (measured: BENCHMARKS.md, "Session 11").
GATE_MARGIN = 2.0


# Bounds the margin does not apply to: the depth-only pose's constraint is the smallest eigenvalue of
# the query's own point-to-plane Hessian at the pose, a property of the geometry the query sees,
# not of how near it is to its keyframes.
GATE_MARGIN_FREE = ("min_constraint",)


FAR_REL = 0.8               # wrong-place candidates: farther than this share of the map's median depth ...


FAR_DEG = 90.0              # ... or turned more than this


def _open_gate(conf):
    """``conf`` with every test of the gate switched off (the evidence is still computed)."""
    icp = replace(conf.icp, min_fitness=0.0, max_rmse=1e9, max_violation=1.0, min_constraint=0.0,
                  min_constraint_rot=0.0, min_rival_margin=-1e9)
    return replace(conf, min_correspondences=4, min_inliers=3, min_inlier_ratio=0.0, min_spread=0.0,
                   max_rmse=1e9, min_depth_fitness=0.0, max_depth_violation=1.0, max_keyframe_distance=1e9,
                   max_keyframe_angle=360.0, icp=icp)


def _evidence(est, conf) -> dict | None:
    """What the gate tests of one attempt, or None when no pose was formed."""
    if est.T_attempt is None:
        return None
    d = est.details
    if est.method == "kabsch":
        return {"min_inliers": est.inliers, "min_inlier_ratio": est.inlier_ratio,
                "spread": est.spread / max(d.get("inlier_range", conf.ref_depth) / conf.ref_depth, 1e-9),
                "rmse": est.rmse, "kf_distance": d.get("keyframe_distance", 0.0), "kf_angle": d.get("keyframe_angle", 0.0),
                "min_depth_fitness": d.get("depth_fitness", 1.0), "max_depth_violation": d.get("depth_violation", 0.0)}
    if est.method == "icp":
        return {"min_fitness": d.get("fitness", 0.0), "max_rmse": d.get("rmse", float("inf")),
                "max_violation": d.get("violation", 1.0), "min_constraint": d.get("constraint", 0.0),
                "constraint_rot": d.get("constraint_rot", 0.0), "min_rival_margin": d.get("rival_margin", 0.0)}
    return None


def _passes(ev: dict, method: str, conf, mult: dict) -> bool:
    """Whether an attempt's evidence passes the gate of ``conf`` with these multipliers."""
    if method == "kabsch":
        return (ev["min_inliers"] >= conf.min_inliers * mult.get("min_inliers", 1.0)
                and ev["min_inlier_ratio"] >= conf.min_inlier_ratio * mult.get("min_inlier_ratio", 1.0)
                and ev["spread"] >= conf.min_spread and ev["rmse"] <= conf.max_rmse
                and ev["kf_distance"] <= conf.max_keyframe_distance and ev["kf_angle"] <= conf.max_keyframe_angle
                and ev["min_depth_fitness"] >= conf.min_depth_fitness * mult.get("min_depth_fitness", 1.0)
                and ev["max_depth_violation"] <= conf.max_depth_violation * mult.get("max_depth_violation", 1.0))
    c = conf.icp
    return (ev["min_fitness"] >= c.min_fitness * mult.get("min_fitness", 1.0)
            and ev["max_rmse"] <= c.max_rmse * mult.get("max_rmse", 1.0)
            and ev["max_violation"] <= c.max_violation * mult.get("max_violation", 1.0)
            and ev["min_constraint"] >= c.min_constraint * mult.get("min_constraint", 1.0)
            and ev["constraint_rot"] >= c.min_constraint_rot
            and ev["min_rival_margin"] >= c.min_rival_margin * mult.get("min_rival_margin", 1.0))


def _clears(kept: list[dict], method: str, conf, mult: dict) -> bool:
    """Whether every one of these (correct) attempts' evidence clears the thresholds that ``mult``
    makes stricter by ``GATE_MARGIN`` (those in ``GATE_MARGIN_FREE`` need only be passed)."""
    for name, v in mult.items():
        if v == 1.0 or not kept or name in GATE_MARGIN_FREE:
            continue
        thr = float(getattr(conf if method == "kabsch" else conf.icp, name)) * v
        vals = [float(ev[name]) for ev in kept]
        if name.startswith("min_") and min(vals) < GATE_MARGIN * thr:
            return False
        if name.startswith("max_") and GATE_MARGIN * max(vals) > thr:
            return False
    return True


def _choose_gate(attempts: list[tuple[str, dict, bool]], conf) -> dict:
    """Per method, the multipliers (``GATE_GRID``) under which the fewest wrong attempts pass with the
    most correct ones passing, among those that the correct attempts clear by ``GATE_MARGIN``
    (``_clears``; the shipped gate when it already lets no wrong one through), and the
    figures: attempts, correct, passing the shipped gate and the chosen one (correct, wrong)."""
    out = {}
    for method, grid in GATE_GRID.items():
        rows = [(ev, good) for m, ev, good in attempts if m == method]
        if not rows:
            continue
        keys = list(grid)

        def score(mult):
            ok = [(good, _passes(ev, method, conf, mult)) for ev, good in rows]
            return sum(g and p for g, p in ok), sum((not g) and p for g, p in ok)

        shipped = score({})
        kept = [ev for ev, good in rows if good and _passes(ev, method, conf, {})]
        best, best_key = {}, None
        for vals in itertools.product(*(grid[k] for k in keys)):
            mult = dict(zip(keys, vals))
            if not _clears(kept, method, conf, mult):
                continue
            good, wrong = score(mult)
            # fewest wrong, then most correct, then the least change from the shipped gate
            change = sum(abs(np.log(v)) for v in vals)
            key = (wrong, -good, change)
            if best_key is None or key < best_key:
                best, best_key = {k: v for k, v in mult.items() if v != 1.0}, key
        out[method] = {"multipliers": best, "attempts": len(rows), "correct": sum(g for _, g in rows),
                       "shipped": {"correct": shipped[0], "wrong": shipped[1]},
                       "chosen": {"correct": -best_key[1], "wrong": best_key[0]}}
    return out


def calibrate_gate(views: list, frames, intrinsics, extractor, conf, median_depth: float,
                   n: int = GATE_FRAMES, seed: int = 0, progress=None) -> dict:
    """The gate of a map, chosen on its own keyframes (``_choose_gate``). ``views``: every keyframe's
    ``KeyframeView``; ``frames(k)``: keyframe k's (colour, depth) at full resolution; ``conf``: the
    pose configuration at the map's scale. Each held-out keyframe is a query against its nearest
    other keyframes (its sequence neighbours and those nearer than ``EXCLUDE_REL`` of the map's
    median depth left out) with its colour as it is and darkened (``illumination.dark_modify``),
    by depth alone (as a blind colour camera would leave it), and against keyframes from elsewhere
    (``FAR_REL``, ``FAR_DEG``) where any pose is wrong. A pose is correct within 5 cm (at the map's
    scale) and 5 degrees of the keyframe's own pose."""
    from ..io.illumination import dark_modify
    from ..pose.estimate import estimate_pose

    K = len(views)
    if K < MIN_KEYFRAMES:
        return {"calibrated": False, "reason": f"{K} keyframes (< {MIN_KEYFRAMES}): the shipped gate applies"}
    s = conf.scale or 1.0
    T = np.stack([v.T_wc for v in views])
    rng = np.random.default_rng([seed, 31])
    pick = np.sort(rng.choice(K, size=min(n, K), replace=False))
    open_f = replace(_open_gate(conf), method="features")
    open_i = replace(_open_gate(conf), method="icp")
    attempts = []
    it = pick if progress is None else progress(pick, desc="calibrate gate", total=len(pick))
    for k in it:
        k = int(k)
        near = [views[j] for j in _candidates(T, k, EXCLUDE_REL * median_depth)]
        d, ang = _offsets(T, k)
        pool = np.flatnonzero((d > FAR_REL * median_depth) | (ang > FAR_DEG))
        far = [views[int(j)] for j in rng.choice(pool, 5, replace=False)] if len(pool) >= 5 else []
        color, depth = frames(k)
        dark = extractor(dark_modify(color, rng)[0])
        for feats, cands, conf_k in ((views[k].features, near, open_f), (dark, near, open_f),
                                     (views[k].features, far, open_f), (None, near, open_i), (None, far, open_i)):
            if not cands:
                continue
            est = estimate_pose(feats, depth, intrinsics, cands, conf_k)
            ev = _evidence(est, conf)
            if ev is None:
                continue
            good = (cands is near and translation_error(est.T_attempt, T[k]) <= 0.05 * s
                    and rotation_error_deg(est.T_attempt, T[k]) <= 5.0)
            attempts.append((est.method, ev, bool(good)))
    out = _choose_gate(attempts, conf)
    return {"calibrated": True, "held_out": len(pick), "methods": out}


COVARIANCE_FRAMES = 32      # held-out keyframes of the covariance calibration


# The covariance's scale and floor (``pose.covariance``) tried: the scale on a log grid, the floor's
# standard deviation as a share of the map's median depth, the rotation floor's in degrees.
COVARIANCE_SCALES = tuple(float(x) for x in np.geomspace(1.0, 3000.0, 36))
COVARIANCE_FLOORS_REL = (0.0, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015)
COVARIANCE_FLOORS_DEG = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0)


MIN_COVARIANCE_POSES = 12   # held-out poses the fit needs; fewer: the shipped calibration applies


def fit_covariance(raw: list, errors: list, median_depth: float, coverage: float = 0.95,
                   deltas: list | None = None) -> dict:
    """The tightest ``scale * raw + floor`` (``pose.covariance.calibrated``) under which at least
    ``coverage`` of the held-out position errors, and alike of the rotation errors, lie inside their
    95 % ellipsoid: of the grid's (scale, floor) pairs that reach it, the one with the smallest median
    ellipsoid volume. ``raw``: 6x6 raw covariances; ``errors``: (position error, rotation vector)
    pairs in the map frame; ``deltas``: each pose's disagreement of its two fits (or None), whose
    variance is added unscaled. Where nothing on the grid reaches it, the pair that covers most."""
    from ..pose.covariance import CHI2_3_95, disagreement_variance, mahalanobis
    C = np.array(raw, np.float64)
    D = np.array([disagreement_variance(d) for d in (deltas or [None] * len(C))], np.float64)
    E = np.array([e for e, _ in errors], np.float64)
    W = np.array([w for _, w in errors], np.float64)

    def share(block, V, s, f):
        S = s * C[:, block, block] + (D[:, block] + f)[:, :, None] * np.eye(3)
        return float(np.mean(mahalanobis(S, V) <= CHI2_3_95)), float(np.median(np.linalg.det(S)))

    # the position decides the scale (one for the whole matrix: its cross terms are the
    # alignment's) and its floor; the rotation then takes the smallest floor that reaches the
    # coverage at that scale (the largest where none does)
    pos = slice(0, 3)
    best = None
    for s in COVARIANCE_SCALES:
        for f in [(r * median_depth) ** 2 for r in COVARIANCE_FLOORS_REL]:
            inside, vol = share(pos, E, s, f)
            key = (inside < coverage, vol if inside >= coverage else -inside)
            if best is None or key < best[0]:
                best = (key, s, f, inside)
    _, scale, floor_p, inside_p = best
    rot = slice(3, 6)
    floors_r = [np.radians(d) ** 2 for d in COVARIANCE_FLOORS_DEG]
    floor_r = next((f for f in floors_r if share(rot, W, scale, f)[0] >= coverage), floors_r[-1])
    return {"scale": scale, "floor_m2": floor_p, "floor_rad2": float(floor_r),
            "floor_rel": float(np.sqrt(floor_p) / median_depth), "held_out_poses": len(C),
            "inside_95_position": round(inside_p, 3), "inside_95_rotation": round(share(rot, W, scale, floor_r)[0], 3)}


def calibrate_covariance(views: list, frames, intrinsics, extractor, conf, median_depth: float,
                         n: int = COVARIANCE_FRAMES, seed: int = 0, progress=None) -> dict:
    """The covariance's scale and floor of a map (``fit_covariance``) for each kind of pose
    (``pose.covariance.pose_kind``): held-out keyframes localized as queries against their nearest
    other keyframes (as in ``calibrate_gate``), colour as recorded and darkened, by the shipped pose
    stage (feature poses refined by the depth: ``refined``), by it without the refinement
    (``features``, as ``--refine none`` and the baseline report them) and by depth alone
    (``depth``, as a blind colour camera gives them). The errors are against the keyframes' own
    poses; poses outside 5 cm (at the map's scale) and 5 degrees are left out of the fit. A kind
    with fewer than ``MIN_COVARIANCE_POSES`` poses keeps the shipped calibration, and says so."""
    from ..io.illumination import dark_modify
    from ..pose.covariance import pose_kind, raw_covariance
    from ..pose.estimate import estimate_pose

    K = len(views)
    if K < MIN_KEYFRAMES:
        return {"calibrated": False, "reason": f"{K} keyframes (< {MIN_KEYFRAMES}): the shipped covariance applies"}
    T = np.stack([v.T_wc for v in views])
    rng = np.random.default_rng([seed, 47])
    pick = np.sort(rng.choice(K, size=min(n, K), replace=False))
    unrefined = replace(conf, refine="", method="features")
    depth_only = replace(conf, method="icp")
    samples: dict = {kind: ([], [], []) for kind in ("refined", "features", "depth")}
    wrong = 0
    s = conf.scale or 1.0
    it = pick if progress is None else progress(pick, desc="calibrate covariance", total=len(pick))
    for k in it:
        k = int(k)
        near = [views[j] for j in _candidates(T, k, EXCLUDE_REL * median_depth)]
        if not near:
            continue
        color, depth = frames(k)
        dark = extractor(dark_modify(color, rng)[0])
        for feats, c in ((views[k].features, conf), (dark, conf), (views[k].features, unrefined),
                         (dark, unrefined), (None, depth_only)):
            est = estimate_pose(feats, depth, intrinsics, near, c)
            if not est.ok or est.information is None:
                continue
            dt = est.T_wc[:3, 3] - T[k][:3, 3]
            dw = _rotvec(est.T_wc[:3, :3] @ T[k][:3, :3].T)
            if np.linalg.norm(dt) > 0.05 * s or np.degrees(np.linalg.norm(dw)) > 5.0:
                wrong += 1          # a wrong pose is the gate's business, not the covariance's
                continue
            raw, errors, deltas = samples[pose_kind(est.method, est.disagreement)]
            raw.append(raw_covariance(est.information))
            errors.append((dt, dw))
            deltas.append(est.disagreement)
    kinds = {}
    for kind, (raw, errors, deltas) in samples.items():
        if len(raw) < MIN_COVARIANCE_POSES:
            kinds[kind] = {"calibrated": False, "held_out_poses": len(raw),
                           "reason": f"{len(raw)} held-out poses (< {MIN_COVARIANCE_POSES}): the shipped covariance"}
        else:
            kinds[kind] = {"calibrated": True, **fit_covariance(raw, errors, median_depth, deltas=deltas)}
    if not any(v["calibrated"] for v in kinds.values()):
        return {"calibrated": False, "reason": "too few held-out poses of every kind: the shipped covariance applies",
                "kinds": kinds}
    return {"calibrated": True, "kinds": kinds, "wrong_poses_left_out": wrong}


def _rotvec(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, radians) of a rotation matrix."""
    import cv2
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()
