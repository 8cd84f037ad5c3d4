"""Development benchmark of the pose stage alone: oracle retrieval (ground-truth nearest keyframes).

    python scripts/pose_dev/oracle_eval.py kitchen-hard --features sift [--every 2] [--topk 5]
        [--set key=value ...] [--out results.jsonl]

Splits come from ../shared/tools/make_split.py written under /tmp/splits/PROTOCOL (run it first).
Map keyframe features are cached under /tmp/pose_dev_cache. Prints full success (5 cm, 5 deg),
precision of reported poses, the share reported, and per-stage milliseconds.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.geometry import lift_keypoints, rotation_error_deg, transform, translation_error
from rgbd_reloc.runtime.features.base import Features
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig, with_overrides
from rgbd_reloc.runtime.pose.estimate import estimate_pose
from rgbd_reloc.runtime.pose.icp import downsample_depth
from rgbd_reloc.runtime.pose.view import KeyframeView

CACHE = Path("/tmp/pose_dev_cache")


def make_extractor(name: str, max_features: int):
    if name == "xfeat":
        from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
        root = Path(__file__).resolve().parents[2]
        return OnnxLocalExtractor(root / "models" / "xfeat.onnx", top_k=max_features, threads=1)
    from rgbd_reloc.runtime.features.opencv import make_opencv_extractor
    return make_opencv_extractor(name, max_features)


def build_views(map_dir: Path, features: str, max_features: int, depth_factor: int = 4, tag: str = ""):
    src = open_frames(map_dir)
    CACHE.mkdir(exist_ok=True)
    cache = CACHE / f"{map_dir.parent.name.split('-')[0]}-{map_dir.parent.name.split('-')[1]}-{features}-{max_features}{tag}.npz"
    ext = None
    if cache.exists():
        z = np.load(cache, allow_pickle=False)
    else:
        z = None
        ext = make_extractor(features, max_features)
    views, store = [], {}
    for i, fr in enumerate(src):
        depth = fr.depth()
        if z is not None:
            kp, de, sc = z[f"k{i}"], z[f"d{i}"], z[f"s{i}"]
        else:
            f = ext(fr.color())
            kp, de, sc = f.keypoints, f.descriptors, f.scores
            store.update({f"k{i}": kp, f"d{i}": de, f"s{i}": sc})
        feats = Features(kp, de, sc)
        P, valid = lift_keypoints(kp, depth, fr.intrinsics)
        small, sintr = downsample_depth(depth, fr.intrinsics, depth_factor)
        T = fr.pose
        views.append(KeyframeView(fr.name, T, feats, transform(T, P), valid, small, sintr))
    if z is None:
        np.savez(cache, **store)
    return views


def oracle(T_q: np.ndarray, views, k: int, exclude=()) -> list[int]:
    t = np.array([v.T_wc[:3, 3] for v in views])
    d = np.linalg.norm(t - T_q[:3, 3], axis=1)
    a = np.array([rotation_error_deg(v.T_wc, T_q) for v in views])
    score = d + a / 100.0          # 1 deg ~ 1 cm
    score[list(exclude)] = np.inf
    return list(np.argsort(score)[:k])


def parse_set(items):
    kw, icp = {}, {}
    for it in items or []:
        key, val = it.split("=", 1)
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        if isinstance(v, list):
            v = tuple(v)
        if key.startswith("icp."):
            icp[key[4:]] = v
        else:
            kw[key] = v
    if icp:
        kw["icp"] = icp
    return kw


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("protocol")
    ap.add_argument("--features", default="sift")
    ap.add_argument("--max-features", type=int, default=2048)
    ap.add_argument("--every", type=int, default=1, help="use every n-th query")
    ap.add_argument("--topk", type=int, default=5)
    ap.add_argument("--set", nargs="*", help="PoseConfig overrides key=json (icp.key for IcpConfig)")
    ap.add_argument("--drop-depth", action="store_true", help="remove query depth (PnP)")
    ap.add_argument("--no-gate", action="store_true", help="report every attempt (the gate's thresholds opened)")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    root = Path("/tmp/splits") / a.protocol
    views = build_views(root / "map", a.features, a.max_features)
    conf = with_overrides(PoseConfig(topk=a.topk), **parse_set(a.set))
    if a.no_gate:
        from calibrate_gate import OPEN_GATE
        conf = with_overrides(conf, **OPEN_GATE)
    ext = make_extractor(a.features, a.max_features)
    q = open_frames(root / "query")
    rows = []
    t_ext = []
    for fr in list(q)[:: a.every]:
        col = fr.color()
        t0 = time.perf_counter()
        f = ext(col)
        t_ext.append((time.perf_counter() - t0) * 1e3)
        depth = None if a.drop_depth else fr.depth()
        cands = [views[i] for i in oracle(fr.pose, views, a.topk)]
        t0 = time.perf_counter()
        est = estimate_pose(f, depth, fr.intrinsics, cands, conf)
        dt = (time.perf_counter() - t0) * 1e3
        T = est.T_attempt
        gt = fr.pose
        te = translation_error(T, gt) if T is not None else float("inf")
        re = rotation_error_deg(T, gt) if T is not None else float("inf")
        rows.append(dict(name=fr.name, ok=est.ok, reason=est.reason, method=est.method, te=te, re=re,
                         inliers=est.inliers, ncorr=est.num_correspondences, ratio=est.inlier_ratio,
                         rmse=est.rmse, spread=est.spread, conf=est.confidence, ms=dt, timings=est.timings,
                         details={k: v for k, v in est.details.items() if isinstance(v, (int, float))}))
    good = np.array([r["te"] <= 0.05 and r["re"] <= 5 for r in rows])
    ok = np.array([r["ok"] for r in rows])
    n = len(rows)
    print(f"{a.protocol} {a.features} n={n}: success(reported) {100 * (good & ok).mean():.1f} %  "
          f"attempt-good {100 * good.mean():.1f} %  reported {100 * ok.mean():.1f} %  "
          f"precision {100 * (good & ok).sum() / max(ok.sum(), 1):.1f} %  "
          f"wrong-reported {int((ok & ~good).sum())}")
    ms = np.array([r["ms"] for r in rows])
    print(f"  pose ms median {np.median(ms):.1f}  p90 {np.percentile(ms, 90):.1f}; extract ms median {np.median(t_ext):.1f}")
    meth = {}
    for r in rows:
        meth.setdefault(r["method"], []).append(r)
    for m, rs in meth.items():
        print(f"  method {m}: {len(rs)} ok {sum(r['ok'] for r in rs)}")
    reasons = {}
    for r in rows:
        if not r["ok"]:
            reasons[r["reason"].split(" (")[0]] = reasons.get(r["reason"].split(" (")[0], 0) + 1
    print("  reasons:", reasons)
    if a.out:
        with open(a.out, "w") as fo:
            for r in rows:
                fo.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    sys.exit(main())
