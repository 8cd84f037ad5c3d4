"""Wrong poses at a repeated texture: is the error a slide along the translation the depth leaves free?

    python scripts/pose_dev/copy_slides.py SUITE RUNS [--run default-alpha-auto-openvino] [--engine openvino]
    python scripts/pose_dev/copy_slides.py SUITE RUNS --near-truth PROTOCOL:QUERY [...]

SUITE: a ``reloc-synth suite`` folder; RUNS: the ``--out`` of ``reloc-bench suite`` on it (one
folder a protocol, ``--run`` inside each). For every reported pose, at that pose against its
retrieved keyframes (the depth check's association):

- ``eig``: the smallest eigenvalue of the depth's translation information (mean n n^T of the
  associated points' normals; 1/3 each for three orthogonal planes, 0 along a direction the
  surfaces leave free), and the angle between the pose's error and that free direction;
- ``repeats``: pairs of the query's own keypoints that are each other's nearest descriptor, lifted
  by the query's depth, at least 0.1 x the map's scale apart and within 10 deg of the free
  direction, counted in the most common length (bins of 0.05 x scale, with the two next to it),
  and that length over the scale (a texture that repeats along the free direction);
- ``shifted``: the guided support of the pose moved along the free direction by the most common
  offset (farther than ``rival_distance``) between each lifted query keypoint at the pose and its
  five nearest map descriptors among the candidates' 3D points, over the support of the pose
  itself (support: query keypoints with one of those five within the RANSAC threshold).

A pose whose error is over 0.3 x scale is listed as a copy; the summary gives how many poses
within 0.3 x scale share a copy's figures. ``--near-truth``: for one query, the retrieval ranks
of the five keyframes nearest its true pose, and the pose from matching those alone, the
candidates alone and both (BENCHMARKS.md, "Session 27").
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.bench.suite import read_results, read_suite
from rgbd_reloc.runtime.eval.metrics import _pose_errors
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.mapping.cache import default_cache_dir, resolve_map
from rgbd_reloc.runtime.pose import icp as I
from rgbd_reloc.runtime.pose.estimate import estimate_pose


def free_direction(loc: Localizer, depth, intr, views, T) -> tuple[float, np.ndarray]:
    """The smallest eigenvalue of the depth's translation information at T and its direction (world)."""
    conf = loc.pose_config.icp
    sc = I._scene(depth, intr, views, conf, None)
    src = I._subsample(sc.points(conf.strides[-1]), conf.check_points, np.random.default_rng(conf.seed))
    Pw = I.transform(T, src)
    assoc = I._associate(Pw, sc.stack, conf.inlier_distance, sc.stack.project(Pw))
    _, H, _ = I._gn_step(Pw, assoc, 1e9, Pw.mean(0))
    w, V = np.linalg.eigh(H[3:, 3:] / max(len(assoc[0]), 1))
    return float(w[0]), V[:, 0]


def _lifted(feats, depth, intr) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints with depth at their nearest pixel, in the camera frame, and which those are.
    (Not ``geometry.lift_keypoints``, whose sub-pixel sampling the figures of BENCHMARKS.md
    "Session 27" were not made with.)"""
    uv = feats.keypoints
    px = np.clip(np.round(uv).astype(int), 0, [intr.width - 1, intr.height - 1])
    z = depth[px[:, 1], px[:, 0]]
    ok = z > 0
    return np.stack([(uv[:, 0] - intr.cx) / intr.fx * z, (uv[:, 1] - intr.cy) / intr.fy * z, z], 1)[ok], ok


def repeats(feats, depth, intr, u_cam, scale: float) -> tuple[int, float]:
    """(pairs, length over scale) of the query's texture repeating along ``u_cam``."""
    P, ok = _lifted(feats, depth, intr)
    D = feats.descriptors[ok].astype(np.float32)
    S = D @ D.T
    np.fill_diagonal(S, -np.inf)
    nn = S.argmax(1)
    i = np.flatnonzero((nn[nn] == np.arange(len(nn))) & (np.arange(len(nn)) < nn))
    d = P[nn[i]] - P[i]
    L = np.linalg.norm(d, axis=1)
    along = (L > 0.1 * scale) & (np.abs(d @ u_cam) > np.cos(np.radians(10)) * L)
    if not along.any():
        return 0, 0.0
    hist = np.bincount(np.round(L[along] / (0.05 * scale)).astype(int))
    k = int(hist.argmax())
    return int(hist[max(k - 1, 0):k + 2].sum()), 0.05 * k


def shifted_support(loc: Localizer, feats, depth, intr, views, T, u) -> tuple[float, float]:
    """(support ratio, shift over scale) of T moved along ``u`` (world) against T (``shifted``)."""
    conf = loc.pose_config
    P, ok = _lifted(feats, depth, intr)
    X = np.concatenate([np.asarray(v.points_w, np.float64)[v.with_points()[0]] for v in views])
    S = feats.descriptors[ok] @ np.concatenate([v.with_points()[1] for v in views]).T
    top = np.argpartition(-S, 5, axis=1)[:, :5]
    thr = conf.threshold

    def support(H):
        W = P @ H[:3, :3].T + H[:3, 3]
        return int((np.linalg.norm(X[top] - W[:, None, :], axis=2).min(1) < thr).sum())

    dd = X[top] - (P @ T[:3, :3].T + T[:3, 3])[:, None, :]
    along = dd @ u
    perp = np.linalg.norm(dd - along[..., None] * u, axis=2)
    offsets = along[(perp < thr) & (np.abs(along) > conf.rival_distance)]
    best, shift = 0, 0.0
    if len(offsets):
        bins, counts = np.unique(np.round(offsets / thr).astype(int), return_counts=True)
        for b in bins[np.argsort(-counts)][:3]:
            H = T.copy()
            H[:3, 3] += b * thr * u
            n = support(H)
            if n > best:
                best, shift = n, b * thr
    return best / max(support(T), 1), shift / conf.scale


def survey(a) -> None:
    rows = []
    for p in read_suite(a.suite):
        loc = Localizer.from_map(resolve_map(p.map, None, None, a.cache_dir, engine=a.engine), engine=a.engine)
        frames = {f.name: f for f in open_frames(p.query)}
        for r in read_results(a.runs / p.name / a.run):
            if not r.get("ok"):
                continue
            f = frames[r["name"]]
            color, depth = f.rgbd()
            T, s = np.asarray(r["pose"]), float(r["decision"]["scale"])
            t, ang = _pose_errors(T, f.pose)
            views = [loc.view(loc.map.index_of(k)) for k in r["retrieved"]]
            eig, u = free_direction(loc, depth, f.intrinsics, views, T)
            feats = loc._timed_features(color)[0]
            off = T[:3, 3] - f.pose[:3, 3]
            slide = float(np.degrees(np.arccos(min(1.0, abs(u @ off) / max(np.linalg.norm(off), 1e-12)))))
            n, length = repeats(feats, depth, f.intrinsics, T[:3, :3].T @ u, s)
            ratio, shift = shifted_support(loc, feats, depth, f.intrinsics, views, T, u)
            rows.append(dict(protocol=p.name, query=r["name"], error_over_scale=t / s, rot=ang, eig=eig,
                             slide_deg=slide, repeats=n, repeat_length=length, shifted=ratio, shift=shift))
        loc.close()
    copies = [r for r in rows if r["error_over_scale"] > 0.3]
    good = [r for r in rows if r["error_over_scale"] <= 0.3]
    print("| protocol | query | error / scale | rotation deg | eig | error to free direction, deg | repeats | "
          "repeat / scale | shifted support | shift / scale |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in copies:
        print(f"| {r['protocol']} | {r['query']} | {r['error_over_scale']:.3f} | {r['rot']:.2f} | {r['eig']:.4f} | "
              f"{r['slide_deg']:.1f} | {r['repeats']} | {r['repeat_length']:.2f} | {r['shifted']:.2f} | {r['shift']:+.2f} |")
    if copies:
        top = max(c["eig"] for c in copies)
        low = [g for g in good if g["eig"] <= top]
        rep = [g for g in low if g["repeats"] >= min(c["repeats"] for c in copies)]
        print(f"{len(rows)} reported poses, {len(copies)} copies; of the {len(good)} within 0.3 x scale, "
              f"{len(low)} have eig <= {top:.4f} (the copies' largest), {len(rep)} of those also >= "
              f"{min(c['repeats'] for c in copies)} repeats: "
              + ", ".join(f"{g['protocol']} {g['query']} ({g['repeats']})" for g in rep))
        for cut in (0.7, 1.0):
            c = sum(r["shifted"] >= cut for r in copies)
            g = [x for x in good if x["shifted"] >= cut]
            print(f"shifted support >= {cut}: {c} of the {len(copies)} copies, {len(g)} correct: "
                  + ", ".join(f"{x['protocol']} {x['query']} ({x['shifted']:.2f})" for x in g))


def near_truth(a) -> None:
    by = {p.name: p for p in read_suite(a.suite)}
    for spec in a.near_truth:
        name, _, q = spec.partition(":")
        p = by[name]
        loc = Localizer.from_map(resolve_map(p.map, None, None, a.cache_dir, engine=a.engine), engine=a.engine)
        f = next(f for f in open_frames(p.query) if f.name == q)
        color, depth = f.rgbd()
        idx, _, alpha, _, _ = loc.retrieve(color, depth)
        d_all, i_all = loc.index.search(loc.global_rgb(color), loc.global_depth(depth), alpha, len(loc.index))
        rank = {int(j): k for k, j in enumerate(i_all)}
        C = np.asarray(loc.map.T_wc)[:, :3, 3]
        near = np.argsort(np.linalg.norm(C - f.pose[:3, 3], axis=1))[:5]
        print(f"{spec}: candidates {[int(i) for i in idx]}; nearest the truth (keyframe, rank, fused distance) "
              + ", ".join(f"({int(k)}, {rank[int(k)]}, {float(d_all[rank[int(k)]]):.3f})" for k in near))
        feats = loc._timed_features(color)[0]
        for label, ids in (("candidates", idx), ("nearest the truth", near), ("both", np.concatenate([idx, near]))):
            est = estimate_pose(feats, depth, f.intrinsics, [loc.view(int(i)) for i in ids], loc.pose_config,
                                neighbours=loc.views_near)
            T = est.T_wc if est.T_wc is not None else est.T_attempt
            t, ang = _pose_errors(np.asarray(T), f.pose) if T is not None else (float("nan"),) * 2
            print(f"  {label}: reported {est.ok}, {est.inliers} inliers of {est.num_correspondences}, "
                  f"{100 * t:.1f} cm / {ang:.2f} deg {est.reason or ''}")
        loc.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("suite", type=Path)
    ap.add_argument("runs", type=Path)
    ap.add_argument("--run", default="default-alpha-auto-openvino")
    ap.add_argument("--engine", default="openvino")
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--near-truth", nargs="+", metavar="PROTOCOL:QUERY")
    a = ap.parse_args(argv)
    a.cache_dir = a.cache_dir or default_cache_dir()
    near_truth(a) if a.near_truth else survey(a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
