"""Retrieval recall of global branches on a split (``map`` + ``query`` frame folders).

    python -m rgbd_reloc.export.evaluate --split /tmp/splits/kitchen-hard \
        --rgb models/global-rgb.onnx --depth models/global-depth.onnx

A retrieved keyframe is correct when it lies within 30 cm and 30 degrees of the query's true pose
(shared/README.md). Descriptors come from the ONNX models through the runtime
(``OnnxGlobalDescriptor``); distances are the Net-AF fusion of ``runtime.retrieval.fused_distances``:
alpha 1 = RGB only, 0 = depth only.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.progress import progress
from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor
from rgbd_reloc.runtime.io.frames import open_frames

ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)


def describe(model: OnnxGlobalDescriptor, src, desc: str = "", cache_dir=None) -> np.ndarray:
    """Descriptors of every frame of ``src``; with ``cache_dir``, kept on disk per (model sha256,
    frame folder) so that a model evaluated again is not run again."""
    import hashlib
    path = None
    if cache_dir is not None:
        key = hashlib.sha256(f"{model.sha256}|{Path(src.root).resolve()}|{len(src)}".encode()).hexdigest()[:24]
        path = Path(cache_dir) / f"{key}.npy"
        if path.is_file():
            return np.load(path, allow_pickle=False)
    depth = model.kind == "global-depth"
    out = np.stack([model(f.depth() if depth else f.color()) for f in progress(src, desc=desc, total=len(src))])
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, out, allow_pickle=False)
    return out


def correct_matrix(q_poses: np.ndarray, m_poses: np.ndarray, max_t: float = 0.3, max_deg: float = 30.0) -> np.ndarray:
    dt = np.linalg.norm(q_poses[:, None, :3, 3] - m_poses[None, :, :3, 3], axis=2)
    rel = np.einsum("qji,mjk->qmik", q_poses[:, :3, :3], m_poses[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1)
    return (dt <= max_t) & (np.degrees(np.arccos(cos)) <= max_deg)


def recall_at(dist: np.ndarray, correct: np.ndarray, ks=(1, 5)) -> dict:
    order = np.argsort(dist, axis=1, kind="stable")
    out = {}
    for k in ks:
        hit = np.take_along_axis(correct, order[:, :k], axis=1).any(1)
        out[f"r@{k}"] = round(100.0 * float(hit.mean()), 1)
    return out


def fused(q_rgb, q_dep, m_rgb, m_dep, alpha: float) -> np.ndarray:
    try:
        from rgbd_reloc.runtime.retrieval.fusion import fused_distances
        return fused_distances(q_rgb, q_dep, m_rgb, m_dep, alpha)
    except ImportError:  # the runtime's retrieval module not there: the same formula here
        def d(q, m):
            return np.sqrt(np.maximum((q * q).sum(1)[:, None] + (m * m).sum(1)[None] - 2 * q @ m.T, 0))
        return alpha * d(q_rgb, m_rgb) + (1 - alpha) * d(q_dep, m_dep)


def _descriptor(model, modality: str, threads):
    """An ONNX global model, or ``thumbnail`` for the runtime's classical baseline."""
    if str(model) == "thumbnail":
        from rgbd_reloc.runtime.features.thumbnail import ThumbnailDepth, ThumbnailRGB
        return ThumbnailRGB() if modality == "rgb" else ThumbnailDepth()
    return OnnxGlobalDescriptor(model, threads=threads)


def evaluate_split(split, rgb_model, depth_model, threads: int | None = 2, alphas=ALPHAS,
                   cache: dict | None = None, cache_dir=None) -> dict:
    """Recall@1/@5 for RGB only, depth only and each fused alpha. ``cache`` (optional dict) keeps
    map descriptors across protocols that share a map."""
    split = Path(split)
    msrc, qsrc = open_frames(split / "map"), open_frames(split / "query")
    rgb = _descriptor(rgb_model, "rgb", threads)
    dep = _descriptor(depth_model, "depth", threads)
    cache = cache if cache is not None else {}
    key = (str(msrc.root.resolve()), rgb.sha256, dep.sha256)
    if key not in cache:
        cache[key] = (describe(rgb, msrc, "map rgb", cache_dir), describe(dep, msrc, "map depth", cache_dir))
    m_rgb, m_dep = cache[key]
    q_rgb, q_dep = describe(rgb, qsrc, "query rgb", cache_dir), describe(dep, qsrc, "query depth", cache_dir)
    corr = correct_matrix(np.stack([f.pose for f in qsrc]), np.stack([f.pose for f in msrc]))
    res = {"queries": len(qsrc), "reachable": int(corr.any(1).sum())}
    for a in alphas:
        res[f"alpha={a:g}"] = recall_at(fused(q_rgb, q_dep, m_rgb, m_dep, a), corr)
    return res


def format_rows(rows: list[tuple[str, str, dict]], alphas=ALPHAS) -> str:
    head = "| protocol | models | " + " | ".join(
        "RGB only" if a == 1 else "depth only" if a == 0 else f"alpha {a:g}" for a in alphas) + " |"
    lines = [head, "|" + "---|" * (2 + len(alphas))]
    for proto, models, r in rows:
        cells = [f"{r[f'alpha={a:g}']['r@1']:.0f} / {r[f'alpha={a:g}']['r@5']:.0f}" for a in alphas]
        lines.append(f"| {proto} | {models} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", action="append", required=True, help="split folder with map/ and query/ (repeatable)")
    p.add_argument("--rgb", required=True, help="global-rgb ONNX model (or 'thumbnail')")
    p.add_argument("--depth", required=True, help="global-depth ONNX model (or 'thumbnail')")
    p.add_argument("--label", default="models", help="label of this model pair in the table")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", default=None, help="folder to keep descriptors in (per model sha256 and frame folder)")
    p.add_argument("--json", default=None, help="append the results (one JSON line per split) to this file")
    a = p.parse_args(argv)
    rows, cache = [], {}
    for s in a.split:
        r = evaluate_split(s, a.rgb, a.depth, a.threads, cache=cache, cache_dir=a.cache)
        rows.append((Path(s).name, a.label, r))
        if a.json:
            with open(a.json, "a") as f:
                f.write(json.dumps({"split": Path(s).name, "label": a.label, **r}) + "\n")
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
