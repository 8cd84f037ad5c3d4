"""Calibrate the pose gate on the map's own frames (never on benchmark queries).

    python scripts/pose_dev/calibrate_gate.py collect --features xfeat --out /tmp/calib_xfeat.jsonl
    python scripts/pose_dev/calibrate_gate.py fit /tmp/calib_xfeat.jsonl [--precision 0.995]

collect: every ``--every``-th keyframe of the kitchen-hard map becomes a query; its candidates are the
ground-truth nearest other keyframes with every keyframe within GAP frame numbers of it removed (GAP
drawn from 10..40, seeded: the nearest candidate is then a median 13 cm away, as for the benchmark
queries). Each such query is tried under five conditions (unmodified, dark: illumination's dark
preset, black: 2-6 % brightness with noise, nocolor: noise only, all with their depth; and nodepth:
unmodified colour without depth, for PnP), and once more
against five keyframes from elsewhere in the map (more than 1.5 m or 90 degrees away), where any
reported pose is wrong. The gate is turned off while collecting (every attempt is recorded with its
evidence and its error against the ground truth).

fit: per method, the thresholds that keep precision (within 5 cm, 5 deg) of the poses passing the
gate at or above ``--precision`` with the largest share passing, by grid search.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_eval import build_views, make_extractor, parse_set  # noqa: E402
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error  # noqa: E402
from rgbd_reloc.runtime.io.frames import open_frames  # noqa: E402
from rgbd_reloc.runtime.io.illumination import dark_modify  # noqa: E402
from rgbd_reloc.runtime.pose.config import PoseConfig, with_overrides
from rgbd_reloc.runtime.pose.estimate import estimate_pose  # noqa: E402

OPEN_GATE = dict(min_correspondences=4, min_inliers=3, min_inlier_ratio=0.0, min_spread=0.0, max_rmse=1.0,
                 pnp_min_inliers=4, pnp_min_inlier_ratio=0.0, pnp_min_spread=0.0, pnp_max_rmse_px=100.0,
                 min_depth_fitness=0.0, max_depth_violation=1.0, max_keyframe_distance=1e9, max_keyframe_angle=360.0,
                 icp=dict(min_fitness=0.0, max_rmse=1.0, max_violation=1.0, min_constraint=0.0,
                          min_constraint_rot=0.0, min_rival_margin=0.0))


def black_modify(img, rng):
    b = rng.uniform(0.02, 0.06)
    x = img.astype(np.float32) * b
    x = rng.poisson(np.maximum(x, 0) * 4.0) / 4.0 + rng.normal(0, 1.5, x.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


def nocolor(img, rng):
    return np.clip(rng.normal(4, 3, img.shape), 0, 255).astype(np.uint8)


def collect(a):
    root = Path("/tmp/splits/kitchen-hard/map")
    views = build_views(root, a.features, a.max_features)
    src = open_frames(root)
    ext = make_extractor(a.features, a.max_features)
    idx = np.array([int(f.name) for f in src])
    T = np.array([v.T_wc for v in views])
    rng = np.random.default_rng(a.seed)            # gaps and far sets: the same whatever conditions run
    img_rng = np.random.default_rng(a.seed + 1)    # image modifications
    base = with_overrides(PoseConfig(topk=5, threshold=a.threshold), **parse_set(a.set))
    open_conf = with_overrides(base, **OPEN_GATE)
    conditions = {"normal": lambda im, r: im, "dark": lambda im, r: dark_modify(im, r)[0],
                  "black": black_modify, "nocolor": nocolor, "nodepth": lambda im, r: im}
    out = open(a.out, "w")
    for k in range(a.start, len(src), a.every):
        fr = src[k]
        gt = fr.pose
        gap = int(rng.integers(a.gap[0], a.gap[1] + 1))
        if rng.random() < a.other_pass:
            gap = 100          # only keyframes from other passes of the camera through the room
        d = np.linalg.norm(T[:, :3, 3] - gt[:3, 3], axis=1)
        ang = np.array([rotation_error_deg(t, gt) for t in T])
        score = d + ang / 100.0
        score[np.abs(idx - idx[k]) <= gap] = np.inf
        near = list(np.argsort(score)[:5])
        far_pool = np.flatnonzero((d > 1.5) | (ang > 90))
        far = list(rng.choice(far_pool, 5, replace=False)) if len(far_pool) >= 5 else []
        color, depth = fr.color(), fr.depth()
        for cond, fn in conditions.items():
            if a.conditions and cond not in a.conditions:
                continue
            img = fn(color, img_rng)
            feats = ext(img)
            qdepth = None if cond == "nodepth" else depth
            for kind, cands in (("near", near), ("far", far if cond in ("normal", "nocolor", "nodepth") else [])):
                if not cands:
                    continue
                cv = [views[i] for i in cands]
                methods = ("features", "icp") if cond == "nocolor" else ("features",)
                for m in methods:
                    est = estimate_pose(feats, qdepth, fr.intrinsics, cv, with_overrides(open_conf, method=m))
                    Ta = est.T_attempt
                    te = translation_error(Ta, gt) if Ta is not None else float("inf")
                    re = rotation_error_deg(Ta, gt) if Ta is not None else float("inf")
                    row = dict(frame=fr.name, gap=gap, cond=cond, kind=kind, method=est.method, asked=m,
                               te=te, re=re, good=bool(te <= 0.05 and re <= 5), inliers=est.inliers,
                               ncorr=est.num_correspondences, ratio=est.inlier_ratio, rmse=est.rmse,
                               spread=est.spread, reason=est.reason, nearest_kf=float(d[near[0]]),
                               details={k2: v for k2, v in est.details.items() if isinstance(v, (int, float))})
                    out.write(json.dumps(row) + "\n")
                    out.flush()
        print(f"{k + 1}/{len(src)}", file=sys.stderr)


GRIDS = {
    "kabsch": dict(inliers=[6, 8, 10, 12, 15, 20, 25, 30, 40], ratio=[0.0, 0.05, 0.1, 0.15, 0.2, 0.25],
                   spread=[0.0, 0.05, 0.1, 0.15, 0.2], rmse=[0.018, 0.02, 0.022, 0.025, 1.0],
                   depth_fitness=[0.0, 0.3, 0.4, 0.5, 0.6], depth_violation=[0.02, 0.03, 0.05, 0.1, 1.0]),
    "pnp": dict(inliers=[10, 15, 20, 30, 40, 60], ratio=[0.0, 0.1, 0.2, 0.3],
                spread=[0.0, 0.1, 0.2], rmse=[2.0, 3.0, 4.0, 100.0]),
    "icp": dict(fitness=[0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85], rmse=[0.006, 0.007, 0.008, 0.009, 0.01, 1.0],
                violation=[0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 1.0], constraint=[0.0, 0.03, 0.05, 0.08, 0.1]),
}


def fit(a):
    rows = [json.loads(s) for s in open(a.jsonl)]
    for method, grid in GRIDS.items():
        rs = [r for r in rows if r["method"] == method and r["asked"] == ("icp" if method == "icp" else "features")
              and np.isfinite(r["te"])]
        if not rs:
            continue
        good = np.array([r["good"] for r in rs])
        if method == "icp":
            feats = {"fitness": np.array([r["details"].get("fitness", 0) for r in rs]),
                     "rmse": np.array([r["rmse"] for r in rs]),
                     "violation": np.array([r["details"].get("violation", 1) for r in rs]),
                     "constraint": np.array([r["details"].get("constraint", 0) for r in rs])}
        else:
            feats = {"inliers": np.array([r["inliers"] for r in rs]), "ratio": np.array([r["ratio"] for r in rs]),
                     "spread": np.array([r["spread"] for r in rs]), "rmse": np.array([r["rmse"] for r in rs]),
                     "depth_fitness": np.array([r["details"].get("depth_fitness", 1.0) for r in rs]),
                     "depth_violation": np.array([r["details"].get("depth_violation", 0.0) for r in rs])}
        best = None
        keys = list(grid)
        for vals in itertools.product(*(grid[k] for k in keys)):
            th = dict(zip(keys, vals))
            ok = np.ones(len(rs), bool)
            for k2, v in th.items():
                if k2 in ("rmse", "violation", "depth_violation"):
                    ok &= feats[k2] <= v
                else:
                    ok &= feats[k2] >= v
            n_ok = int(ok.sum())
            if n_ok == 0:
                continue
            prec = float((ok & good).sum() / n_ok)
            kept = int((ok & good).sum())
            # among thresholds keeping the most good poses at the precision, prefer the strictest
            # (the largest margin for frames unlike the calibration set)
            strict = sum(grid[k2].index(v) / max(len(grid[k2]) - 1, 1) *
                         (-1 if k2 in ("rmse", "violation", "depth_violation") else 1) for k2, v in th.items())
            if prec >= a.precision and (best is None or (kept, strict) > (best[0], best[4])):
                best = (kept, th, prec, n_ok, strict)
        n_near = sum(1 for r in rs if r["kind"] == "near")
        n_good = int(good.sum())
        print(f"{method}: {len(rs)} attempts ({n_near} near-place), {n_good} within 5 cm / 5 deg")
        if best:
            print(f"  thresholds {best[1]}: pass {best[3]}, precision {100 * best[2]:.2f} %, "
                  f"keeps {best[0]} of {n_good} good")
        else:
            print("  no thresholds reach the precision")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--features", default="xfeat")
    c.add_argument("--max-features", type=int, default=2048)
    c.add_argument("--every", type=int, default=3)
    c.add_argument("--gap", type=int, nargs=2, default=(10, 40), help="removed neighbours (frame numbers)")
    c.add_argument("--other-pass", type=float, default=0.0,
                   help="share of queries whose candidates come only from other passes (gap 100)")
    c.add_argument("--start", type=int, default=0, help="first keyframe (with --every: a disjoint subset)")
    c.add_argument("--threshold", type=float, default=0.03)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--conditions", nargs="*", help="a subset of normal dark black nocolor nodepth")
    c.add_argument("--set", nargs="*", help="PoseConfig overrides key=json (icp.key for IcpConfig)")
    c.add_argument("--out", required=True)
    f = sub.add_parser("fit")
    f.add_argument("jsonl")
    f.add_argument("--precision", type=float, default=0.995)
    a = ap.parse_args(argv)
    collect(a) if a.cmd == "collect" else fit(a)


if __name__ == "__main__":
    main()
