"""Latency of an exported model vs torch eager, same inputs, same run.

    python -m rgbd_reloc.export.bench --model models/xfeat.onnx --threads 2 --runs 20

Prints the median / p90 milliseconds of: onnxruntime dense inference, the whole extractor
(preprocessing, onnxruntime, NumPy NMS/top-k/sampling) and torch eager dense inference of the same
network on the same tensor, run interleaved, with the machine's load average.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _time(fn, runs: int, warmup: int = 3) -> np.ndarray:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return np.asarray(ts)


def bench_xfeat(model_path, weights, image, threads: int = 2, runs: int = 20) -> dict:
    import torch

    from rgbd_reloc.runtime.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.preprocess import prepare_color

    from .xfeat import XFeatDense, load_xfeat

    torch.set_num_threads(threads)
    ex = OnnxLocalExtractor(model_path, threads=threads)
    x, _ = prepare_color(image, ex.model.meta)
    net = XFeatDense(load_xfeat(weights)).eval()
    xt = torch.from_numpy(x)

    def torch_run():
        with torch.inference_mode():
            net(xt)

    res = {"input": list(x.shape), "threads": threads, "runs": runs, "interleaved": True}
    fns = {"ort_dense": lambda: ex.model.run(x), "ort_full_extract": lambda: ex(image),
           "torch_eager_dense": torch_run}
    # interleaved (one run of each in turn), so a load change on a shared machine hits all alike
    times = {k: [] for k in fns}
    for k, fn in fns.items():
        for _ in range(3):
            fn()
    for _ in range(runs):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t) * 1e3)
    for k, t in times.items():
        res[k] = {"median_ms": round(float(np.median(t)), 2), "p90_ms": round(float(np.percentile(t, 90)), 2)}
    import os
    res["load_average_1min"] = round(os.getloadavg()[0], 2)
    return res


def pair_pose(ex, src, i0: int, gap: int = 10) -> dict:
    """Frames i0 and i0 + gap of ``src``: mutual-NN matches (the runtime's matcher, no ratio test),
    lifted with depth, RANSAC-Kabsch at 3 cm; inliers and error against the ground-truth motion."""
    from rgbd_reloc.runtime import geometry as g
    from rgbd_reloc.runtime.matching import match_mutual

    f0, f1 = src[i0], src[i0 + gap]
    a, b = ex(f0.color()), ex(f1.color())
    m = match_mutual(a, b, ratio=1.0)
    P, v0 = g.lift_keypoints(a.keypoints[m[:, 0]], f0.depth(), src.intrinsics)
    Q, v1 = g.lift_keypoints(b.keypoints[m[:, 1]], f1.depth(), src.intrinsics)
    v = v0 & v1
    r = g.ransac_kabsch(P[v], Q[v], threshold=0.03, seed=0)
    gt = g.inv_se3(f1.pose) @ f0.pose
    return {"pair": [i0, i0 + gap], "matches": int(len(m)), "inliers": int(r.num_inliers),
            "t_err_cm": round(100 * g.translation_error(r.T, gt), 2),
            "r_err_deg": round(g.rotation_error_deg(r.T, gt), 2)}


def pair_report(model_path, src, starts=(0, 300, 600, 900), gap: int = 10, threads: int = 2) -> dict:
    """Mutual-NN matches, RANSAC-Kabsch inliers and relative-pose error on frame pairs
    (i, i + gap) of ``src``, plus the median dense latency on its first frame."""
    from rgbd_reloc.runtime.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.preprocess import prepare_color

    ex = OnnxLocalExtractor(model_path, threads=threads)
    pairs = []
    for i0 in starts:
        pairs.append(pair_pose(ex, src, i0, gap))
    x, _ = prepare_color(src[0].color(), ex.model.meta)
    t = _time(lambda: ex.model.run(x), 10)
    return {"model": str(model_path), "pairs": pairs, "dense_median_ms": round(float(np.median(t)), 1)}


def main(argv=None) -> int:
    from rgbd_reloc.runtime.frames import open_frames

    from .onnx_export import default_models_dir, shared_dir
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(default_models_dir() / "xfeat.onnx"))
    p.add_argument("--weights", default=str(shared_dir() / "weights/xfeat/xfeat.pt"))
    p.add_argument("--frames", default=str(shared_dir() / "data/7scenes-redkitchen"),
                   help="frame folder; its first frame is the input (640x480 for the kitchen)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--variants", nargs="+", default=None,
                   help="instead: inliers on kitchen pairs (i, i+10) and latency of each of these local models")
    a = p.parse_args(argv)
    if a.variants:
        src = open_frames(a.frames)
        for m in a.variants:
            print(json.dumps(pair_report(m, src, threads=a.threads)))
        return 0
    img = open_frames(a.frames)[0].color()
    print(json.dumps(bench_xfeat(a.model, a.weights, img, a.threads, a.runs), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
