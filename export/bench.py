"""Latency of an exported model vs torch eager, same inputs, same run.

    python -m rgbd_reloc.export.bench models QUERIES [reloc-bench models options]
    python -m rgbd_reloc.export.bench --model models/xfeat.onnx --threads 2 --runs 20

``models``: ``reloc-bench models`` (runtime/bench_models.py) with this module's ``TorchTwins``, so
its table has the torch eager rows, ratios, parity and profiles.

Prints the median / p90 milliseconds of: onnxruntime dense inference, the whole extractor
(preprocessing, onnxruntime, NumPy NMS/top-k/sampling) and torch eager dense inference of the same
network on the same tensor, run interleaved, with the machine's load average.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.log import emitter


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
    from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.inference.preprocess import prepare_color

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


# ---- torch eager twins of the shipped networks, for ``reloc-bench models`` (runtime/bench_models.py) ----

def _bn_after(conv_name: str, modules: dict) -> str | None:
    """The BatchNorm that follows convolution ``conv_name`` in the export side's modules (XFeat's
    ``...layer.0`` -> ``...layer.1``, ResNet's ``convN`` -> ``bnN``, ``downsample.0`` -> ``downsample.1``)."""
    from torch import nn
    head, _, last = conv_name.rpartition(".")
    cands = []
    if last.isdigit():
        cands.append(f"{head}.{int(last) + 1}" if head else str(int(last) + 1))
    if last.startswith("conv"):
        cands.append(f"{head}.bn{last[4:]}" if head else f"bn{last[4:]}")
    for c in cands:
        if isinstance(modules.get(c), nn.BatchNorm2d):
            return c
    return None


def global_net_from_onnx(onnx_path):
    """The export side's ``GlobalNet`` rebuilt from an exported global branch alone: its conf from
    the model's metadata, its weights from the graph's initializers.

    The exporter folded every BatchNorm into the convolution before it (weight ``W'``, bias ``b'``,
    no BatchNormalization node left), so each BatchNorm is set to pass ``W' x + b'`` through
    unchanged (running mean 0 or -b', variance 1 - eps, scale 1): the eager module keeps the
    architecture the branch was trained with (BatchNorm layers included) and computes the same
    function as the ONNX graph. Parameters the graph does not use (XFeat's detector heads inside
    the RGB trunk) stay at their initial values. Every parameter the graph uses must be found, or
    this raises.
    """
    import onnx
    import torch
    from onnx import numpy_helper
    from rgbd_reloc.runtime.inference.onnx_model import parse_metadata

    from .global_net import GlobalNet

    model = onnx.load(str(onnx_path))
    meta = parse_metadata({p.key: p.value for p in model.metadata_props}, str(onnx_path))
    if meta["kind"] not in ("global-rgb", "global-depth") or "conf" not in meta:
        raise ValueError(f"{onnx_path}: not an exported global branch with its conf in the metadata")
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    net = GlobalNet(meta["conf"]).eval()
    modules = dict(net.named_modules())
    params = dict(net.named_parameters())
    done: set[str] = set()

    def put(name, value):
        t = dict(net.named_parameters(), **dict(net.named_buffers()))[name]
        v = torch.as_tensor(np.array(value), dtype=t.dtype).reshape(t.shape)
        with torch.no_grad():
            t.copy_(v)
        done.add(name)

    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        wname = node.input[1]
        conv = wname[: -len(".weight")] if wname.endswith(".weight") else None
        if conv not in modules:
            raise ValueError(f"{onnx_path}: Conv weight {wname!r} matches no module of GlobalNet")
        bias = inits.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        put(f"{conv}.weight", inits[wname])
        bn = _bn_after(conv, modules)
        if bn is None:
            if modules[conv].bias is not None:
                put(f"{conv}.bias", bias if bias is not None else 0.0)
            elif bias is not None:
                raise ValueError(f"{onnx_path}: {conv} has a bias in the graph but neither a bias nor a BatchNorm here")
            continue
        m = modules[bn]
        b = torch.zeros(m.num_features) if bias is None else torch.as_tensor(np.array(bias))
        with torch.no_grad():
            m.running_var.fill_(1.0 - m.eps)
            if m.affine:
                m.weight.fill_(1.0)
                m.bias.copy_(b)
                m.running_mean.zero_()
                done.update({f"{bn}.weight", f"{bn}.bias"})
            else:
                m.running_mean.copy_(-b)
    # NetVLAD's centroids: an initializer of their own, or folded into centroids[None] (1, K, D)
    c = net.netvlad.centroids
    if "netvlad.centroids" in inits:
        put("netvlad.centroids", inits["netvlad.centroids"])
    else:
        mul_inputs = {i for n in model.graph.node if n.op_type == "Mul" for i in n.input}
        cands = [k for k, v in inits.items() if k in mul_inputs and tuple(v.shape) == (1, *c.shape)]
        if len(cands) != 1:
            raise ValueError(f"{onnx_path}: cannot find NetVLAD's centroids among the initializers ({cands})")
        put("netvlad.centroids", inits[cands[0]][0])
    for name in params:
        if name not in done and name in inits:
            put(name, inits[name])
    used = [n for n in params if not n.startswith(("backbone.net.heatmap_head", "backbone.net.keypoint_head",
                                                    "backbone.net.fine_matcher"))]
    missing = [n for n in used if n not in done]
    if missing:
        raise ValueError(f"{onnx_path}: no value in the graph for {', '.join(missing[:5])}"
                         f"{' ...' if len(missing) > 5 else ''}")
    return net.eval()


def torch_network(network: str, onnx_path, xfeat_weights=None, checkpoint=None):
    """(eager module, what it is) for a shipped network: ``xfeat`` -> ``XFeatDense`` with the
    published XFeat checkpoint; ``global-rgb`` / ``global-depth`` -> ``GlobalNet`` from the training
    checkpoint when one is given (its sha256 should be the model's ``source_sha256``), else rebuilt
    from the ONNX file's initializers (``global_net_from_onnx``)."""
    from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, sha256_file

    from .xfeat import XFeatDense, load_xfeat
    if network == "xfeat":
        if xfeat_weights is None:
            raise ValueError("the xfeat torch twin needs the XFeat weights (shared/weights/xfeat/xfeat.pt)")
        return XFeatDense(load_xfeat(xfeat_weights)).eval(), f"XFeatDense({xfeat_weights})"
    if checkpoint is not None:
        from .train import load_checkpoint
        net, _ = load_checkpoint(checkpoint)
        want = OnnxModel(onnx_path).meta.get("source_sha256")
        got = sha256_file(checkpoint)
        note = "" if got == want else f" (sha256 {got[:12]} is not the model's source {str(want)[:12]})"
        return net.eval(), f"GlobalNet from checkpoint {checkpoint}{note}"
    return global_net_from_onnx(onnx_path), f"GlobalNet rebuilt from the initializers of {Path(onnx_path).name}"


class TorchRunner:
    """Runs an eager module on a NumPy input under ``torch.inference_mode``; returns NumPy outputs
    named like the ONNX model's (``names``, in the module's output order)."""

    def __init__(self, module, names):
        import torch
        self.torch = torch
        self.module = module.eval()
        self.names = list(names)

    def set_threads(self, n: int) -> None:
        if self.torch.get_num_threads() != int(n):
            self.torch.set_num_threads(int(n))

    def __call__(self, x: np.ndarray):
        with self.torch.inference_mode():
            out = self.module(self.torch.from_numpy(x))
        return out

    def outputs(self, x: np.ndarray) -> dict:
        out = self(x)
        out = out if isinstance(out, (tuple, list)) else (out,)
        return {n: o.numpy() for n, o in zip(self.names, out)}


def profile_torch(runner: TorchRunner, x: np.ndarray, threads: int, runs: int = 20, warmup: int = 3) -> dict:
    """torch.profiler on the eager twin: mean ms per run by aten operator (self CPU time), the
    counterpart of the onnxruntime profile in ``reloc-bench models``."""
    import torch
    from torch.profiler import ProfilerActivity, profile
    runner.set_threads(threads)
    for _ in range(warmup):
        runner(x)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(runs):
            runner(x)
        wall = (time.perf_counter() - t0) * 1e3 / runs
    ops = [(e.key, e.self_cpu_time_total / runs / 1e3) for e in prof.key_averages()]
    ops = sorted((o for o in ops if o[1] > 0), key=lambda kv: -kv[1])
    total = max(sum(ms for _, ms in ops), 1e-9)
    return {"threads": int(threads), "runs": runs, "torch": torch.__version__, "wall_mean_ms": round(wall, 2),
            "ops_ms": [{"op": k, "ms": round(ms, 3), "share": round(ms / total, 3)} for k, ms in ops[:12]]}


def torch_runner(network: str, onnx_path, xfeat_weights=None, checkpoint=None) -> tuple[TorchRunner, str]:
    """A ``TorchRunner`` for ``network`` whose outputs carry the names of the model at ``onnx_path``."""
    from .xfeat import XFeatDense
    module, what = torch_network(network, onnx_path, xfeat_weights, checkpoint)
    names = list(XFeatDense.output_names) if network == "xfeat" else ["descriptor"]
    return TorchRunner(module, names), what


class TorchTwins:
    """The export side's half of ``reloc-bench models``: torch eager twins of the shipped networks,
    handed to ``rgbd_reloc.runtime.bench.models.bench_models(twins=...)`` (the runtime never imports
    torch or this package)."""

    profile = staticmethod(profile_torch)

    @property
    def version(self) -> str:
        import torch
        return torch.__version__

    def runners(self, networks, model_path, xfeat_weights=None, checkpoints=None, log=None):
        """({network: (TorchRunner, description)}, note or None); ``model_path(net, "fp32")`` is the
        ONNX file whose output names (and, for the global branches, weights) the twin takes."""
        log = emitter(log, "export")
        try:
            import torch  # noqa: F401
        except ImportError as e:
            return {}, f"torch eager rows skipped: torch is not importable here ({e})"
        if xfeat_weights is None:
            from .paths import shared_dir
            xfeat_weights = shared_dir() / "weights" / "xfeat" / "xfeat.pt"
        runners, notes = {}, []
        for net in networks:
            if net == "xfeat" and not Path(xfeat_weights).is_file():
                notes.append(f"xfeat torch eager row skipped: XFeat weights not found ({xfeat_weights})")
                continue
            runner, what = torch_runner(net, model_path(net, "fp32"), xfeat_weights, (checkpoints or {}).get(net))
            log(f"torch eager {net}: {what}")
            runners[net] = (runner, what)
        return runners, "; ".join(notes) or None


def pair_pose(ex, src, i0: int, gap: int = 10) -> dict:
    """Frames i0 and i0 + gap of ``src``: mutual-NN matches (the runtime's matcher, no ratio test),
    lifted with depth, RANSAC-Kabsch at 3 cm; inliers and error against the ground-truth motion."""
    from rgbd_reloc.runtime.core import geometry as g
    from rgbd_reloc.runtime.pose.matching import match_mutual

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


def pair_report(model_path, src, starts=(0, 300, 600, 900), gap: int = 10, threads: int = 2,
                backend: str = "onnxruntime", precision_hint: str = "f32") -> dict:
    """Mutual-NN matches, RANSAC-Kabsch inliers and relative-pose error on frame pairs
    (i, i + gap) of ``src``, plus the median dense latency on its first frame; ``backend`` /
    ``precision_hint`` run the network through ``OnnxModel``'s other backend (OpenVINO)."""
    from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.inference.onnx_model import OnnxModel
    from rgbd_reloc.runtime.inference.preprocess import prepare_color

    ex = OnnxLocalExtractor(model_path, threads=threads)
    if backend != "onnxruntime":
        ex.model = OnnxModel(model_path, threads=threads, backend=backend, precision_hint=precision_hint)
    pairs = []
    for i0 in starts:
        pairs.append(pair_pose(ex, src, i0, gap))
    x, _ = prepare_color(src[0].color(), ex.model.meta)
    t = _time(lambda: ex.model.run(x), 10)
    return {"model": str(model_path), "backend": backend, "precision_hint": precision_hint if backend != "onnxruntime"
            else None, "pairs": pairs, "dense_median_ms": round(float(np.median(t)), 1)}


def main(argv=None) -> int:
    """``models ...``: ``reloc-bench models`` with the torch eager rows (the same options); otherwise
    the XFeat latency / pair-inlier checks below."""
    import sys
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["models"]:
        from rgbd_reloc.runtime.cli.bench import main as bench_main
        return bench_main(argv, twins=TorchTwins(), prog="python -m rgbd_reloc.export.bench")
    from rgbd_reloc.runtime.io.frames import open_frames

    from .paths import default_models_dir, shared_dir
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(default_models_dir() / "xfeat.onnx"))
    p.add_argument("--weights", default=str(shared_dir() / "weights/xfeat/xfeat.pt"))
    p.add_argument("--frames", default=str(shared_dir() / "data/7scenes-redkitchen"),
                   help="frame folder; its first frame is the input (640x480 for the kitchen)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--variants", nargs="+", default=None,
                   help="instead: inliers on kitchen pairs (i, i+10) and latency of each of these local models")
    p.add_argument("--backend", default="onnxruntime", choices=["onnxruntime", "openvino"],
                   help="with --variants: the runtime backend of OnnxModel")
    p.add_argument("--precision-hint", default="f32", help="with --backend openvino: f32 (default) or bf16")
    a = p.parse_args(argv)
    if a.variants:
        src = open_frames(a.frames)
        for m in a.variants:
            print(json.dumps(pair_report(m, src, threads=a.threads, backend=a.backend,
                                         precision_hint=a.precision_hint)))
        return 0
    img = open_frames(a.frames)[0].color()
    print(json.dumps(bench_xfeat(a.model, a.weights, img, a.threads, a.runs), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
