"""Repeatability and matching score of local features on real frames no network was trained on.

    python -m rgbd_reloc.export.keypoint_eval --frames QUERY_DIR \\
        --method xfeat --method sift --method mp=/path/magicpoint/checkpoint.pt --out table.json

Two protocols, each on every method through the runtime's own extractor (``make_local_extractor``
for the installed and OpenCV backends; an ONNX file, or a ``reloc-train superpoint`` checkpoint
exported to a temporary ONNX file):
- ``homography``: each frame and its warp by a random homography (``homography.sample_homography``,
  seeded), both at the frame's size; correspondence by the homography.
- ``neighbours``: frames i and i + ``gap`` of the folder; a keypoint of i with depth is
  back-projected, moved by the ground-truth poses and projected into i + gap; it is visible when it
  lands inside and the depth there agrees (within 5 %).
Per pair (the paper's definitions, keypoints restricted to the part both images see):
repeatability = share of keypoints with a keypoint of the other image within ``eps`` pixels (both
directions pooled); matching score = share of keypoints whose mutual-nearest-neighbour descriptor
match (no ratio test) is correct within ``eps``; match precision = correct / matches.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.choices import LOCAL_FEATURES, ONNX_FEATURES
from rgbd_reloc.runtime.core.progress import progress
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.matching import match_descriptors

from .homography import HomographyConfig, inside, sample_homography, warp_image, warp_points


def make_extractor(spec: str, top_k: int, tmp: Path, max_side: int | None = None, name: str = "model"):
    """A runtime extractor from a backend name, an ONNX file or a SuperPoint checkpoint.pt;
    ``max_side``: the longer side a learned network sees (None: the image's; OpenCV ignores it)."""
    from rgbd_reloc.runtime.features.factory import make_local_extractor
    from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
    if spec in LOCAL_FEATURES:
        learned = spec in ONNX_FEATURES
        return make_local_extractor(spec, max_features=top_k, max_side=max_side if learned else None)
    p = Path(spec)
    if p.suffix == ".pt":
        from .export_superpoint import export_superpoint
        onnx_path = tmp / f"{name}.onnx"
        export_superpoint(p, onnx_path)
        return OnnxLocalExtractor(onnx_path, top_k=top_k, max_side=max_side)
    if p.suffix == ".onnx":
        return OnnxLocalExtractor(p, top_k=top_k, max_side=max_side)
    raise ValueError(f"method {spec!r}: a backend name ({', '.join(LOCAL_FEATURES)}), an .onnx file or a checkpoint.pt")


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each row of a to its nearest row of b (inf when b is empty)."""
    if len(a) == 0:
        return np.zeros(0)
    if len(b) == 0:
        return np.full(len(a), np.inf)
    d2 = (a[:, None, :] - b[None, :, :]) ** 2
    return np.sqrt(d2.sum(-1).min(1))


def pair_scores(fa, fb, a_in_b: np.ndarray, ok_a: np.ndarray, b_in_a: np.ndarray, ok_b: np.ndarray,
                eps: float) -> dict:
    """fa, fb: Features; a_in_b (Na, 2): A's keypoints in B's pixels, valid where ok_a (seen by B);
    b_in_a, ok_b likewise. Returns counts to pool over pairs."""
    ka, kb = fa.keypoints.astype(np.float64), fb.keypoints.astype(np.float64)
    rep_a = _nearest(a_in_b[ok_a], kb[ok_b]) <= eps
    rep_b = _nearest(b_in_a[ok_b], ka[ok_a]) <= eps
    m = match_descriptors(fa.descriptors, fb.descriptors, ratio=1.0)
    if len(m):
        m = m[ok_a[m[:, 0]] & ok_b[m[:, 1]]]
    correct = 0
    if len(m):
        correct = int((np.linalg.norm(a_in_b[m[:, 0]] - kb[m[:, 1]], axis=1) <= eps).sum())
    n = int(ok_a.sum() + ok_b.sum())
    return {"kp": n, "repeated": int(rep_a.sum() + rep_b.sum()), "matches": int(len(m)), "correct": correct,
            "kp_a": int(len(ka)), "kp_b": int(len(kb))}


def homography_pairs(frames, count: int, seed: int = 0):
    """(image, warped image, H) of ``count`` evenly spaced frames."""
    src = open_frames(frames)
    rng = np.random.default_rng([seed, 31])
    idx = np.linspace(0, len(src) - 1, min(count, len(src))).round().astype(int)
    conf = HomographyConfig()
    for i in idx:
        img = src[int(i)].color()
        h, w = img.shape[:2]
        H = sample_homography(rng, h, w, conf)
        yield img, warp_image(img, H), H


def depth_pairs(frames, count: int, gap: int):
    """(color A, color B, depth A, depth B, K, T_ab) for frames i and i + gap (poses T_wc)."""
    src = open_frames(frames)
    if not src.has_poses:
        raise ValueError(f"{frames}: the neighbours protocol needs poses")
    K = src.intrinsics.K
    starts = np.linspace(0, len(src) - 1 - gap, min(count, max(len(src) - gap, 0))).round().astype(int)
    for i in starts:
        a, b = src[int(i)], src[int(i) + gap]
        if a.pose is None or b.pose is None:
            continue
        yield a.color(), b.color(), a.depth(), b.depth(), K, np.linalg.inv(b.pose) @ a.pose


def project_with_depth(kp: np.ndarray, depth_a: np.ndarray, depth_b: np.ndarray, K: np.ndarray,
                       T_ba: np.ndarray, rel_tol: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of A (pixels) -> their pixels in B and whether B sees them (depth in A, inside B,
    depth of B there within ``rel_tol`` of the projected depth)."""
    h, w = depth_a.shape
    if len(kp) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    u = np.clip(np.round(kp[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(kp[:, 1]).astype(int), 0, h - 1)
    z = depth_a[v, u].astype(np.float64)
    x = np.stack([(kp[:, 0] - K[0, 2]) / K[0, 0] * z, (kp[:, 1] - K[1, 2]) / K[1, 1] * z, z], 1)
    y = x @ T_ba[:3, :3].T + T_ba[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.stack([K[0, 0] * y[:, 0] / y[:, 2] + K[0, 2], K[1, 1] * y[:, 1] / y[:, 2] + K[1, 2]], 1)
    ok = (z > 0) & (y[:, 2] > 0) & np.all(np.isfinite(p), 1)
    ok &= inside(np.nan_to_num(p, nan=-1.0), h, w)
    ub = np.clip(np.round(np.nan_to_num(p[:, 0])).astype(int), 0, w - 1)
    vb = np.clip(np.round(np.nan_to_num(p[:, 1])).astype(int), 0, h - 1)
    zb = depth_b[vb, ub]
    ok &= (zb > 0) & (np.abs(zb - y[:, 2]) <= rel_tol * y[:, 2])
    return np.nan_to_num(p, nan=-1e6), ok


def _pooled(rows: list[dict]) -> dict:
    s = {k: sum(r[k] for r in rows) for k in ("kp", "repeated", "matches", "correct", "kp_a", "kp_b")}
    return {"pairs": len(rows),
            "repeatability": round(s["repeated"] / max(s["kp"], 1), 4),
            "matching_score": round(2 * s["correct"] / max(s["kp"], 1), 4),
            "match_precision": round(s["correct"] / max(s["matches"], 1), 4),
            "keypoints_per_image": round((s["kp_a"] + s["kp_b"]) / max(2 * len(rows), 1), 1)}


def evaluate(frames, methods: dict[str, str], pairs: int = 40, gap: int = 1, top_k: int = 1000,
             eps_h: float = 3.0, eps_d: float = 5.0, seed: int = 0, max_side: int | None = None) -> dict:
    """{method: {"homography": {...}, "neighbours": {...}}} (see the module docstring)."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        ex = {name: make_extractor(spec, top_k, Path(tmp), max_side, name) for name, spec in methods.items()}
        hp = list(homography_pairs(frames, pairs, seed))
        dp = list(depth_pairs(frames, pairs, gap))
        for name, f in ex.items():
            rows_h, rows_d = [], []
            for img, warped, H in progress(hp, desc=f"{name} homography", total=len(hp), unit="pair"):
                fa, fb = f(img), f(warped)
                h, w = img.shape[:2]
                a_in_b = warp_points(H, fa.keypoints).astype(np.float64)
                b_in_a = warp_points(np.linalg.inv(H), fb.keypoints).astype(np.float64)
                rows_h.append(pair_scores(fa, fb, a_in_b, inside(a_in_b, h, w), b_in_a, inside(b_in_a, h, w), eps_h))
            for ca, cb, da, db, K, T_ba in progress(dp, desc=f"{name} neighbours", total=len(dp), unit="pair"):
                fa, fb = f(ca), f(cb)
                a_in_b, ok_a = project_with_depth(fa.keypoints, da, db, K, T_ba)
                b_in_a, ok_b = project_with_depth(fb.keypoints, db, da, K, np.linalg.inv(T_ba))
                rows_d.append(pair_scores(fa, fb, a_in_b, ok_a, b_in_a, ok_b, eps_d))
            out[name] = {"spec": methods[name], "homography": _pooled(rows_h), "neighbours": _pooled(rows_d)}
    return {"frames": str(frames), "pairs": pairs, "gap": gap, "top_k": top_k, "max_side": max_side,
            "eps_homography_px": eps_h,
            "eps_neighbours_px": eps_d, "seed": seed, "methods": out}


def table(result: dict) -> str:
    """A Markdown table of ``evaluate``'s result."""
    lines = ["| method | H repeatability | H matching score | H match precision | neighbours repeatability "
             "| neighbours matching score | neighbours match precision | keypoints |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in result["methods"].items():
        h, d = r["homography"], r["neighbours"]
        lines.append(f"| {name} | {h['repeatability']:.3f} | {h['matching_score']:.3f} | {h['match_precision']:.3f} "
                     f"| {d['repeatability']:.3f} | {d['matching_score']:.3f} | {d['match_precision']:.3f} "
                     f"| {h['keypoints_per_image']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rgbd_reloc.export.keypoint_eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", required=True, help="a frame folder with depth and poses (e.g. a kitchen split's query/)")
    p.add_argument("--method", action="append", required=True,
                   help="NAME=SPEC or SPEC; SPEC: a backend name, an .onnx file or a SuperPoint checkpoint.pt")
    p.add_argument("--pairs", type=int, default=40, help="pairs per protocol")
    p.add_argument("--gap", type=int, default=1, help="frame gap of the neighbours protocol (frames of the folder, not of the recording)")
    p.add_argument("--top-k", type=int, default=1000, help="keypoints per image")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-side", type=int, default=None,
                   help="the longer side in pixels the learned networks see (default: the frames'); keypoints "
                        "are compared in the frames' pixels")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    a = p.parse_args(argv)
    methods = {}
    for m in a.method:
        name, _, spec = m.rpartition("=")
        methods[name or (spec if spec in LOCAL_FEATURES else Path(spec).stem)] = spec
    try:
        res = evaluate(a.frames, methods, a.pairs, a.gap, a.top_k, seed=a.seed, max_side=a.max_side)
    except (FileNotFoundError, ValueError) as e:
        print(f"keypoint_eval: error: {e}", file=sys.stderr)
        return 2
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
