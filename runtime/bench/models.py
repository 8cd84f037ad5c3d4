"""``reloc-bench models``: the shipped networks under every backend and precision, side by side.

One run, one process, the same real frames for everything:

- each network (``xfeat``, ``global-rgb``, ``global-depth``) as ``models/<stem>.onnx``,
  ``<stem>.fp16.onnx`` and ``<stem>.int8.onnx`` under onnxruntime and, when it is installed,
  OpenVINO's CPU runtime (f32 inference precision, the same ``OnnxModel.run`` contract), and the
  fp32 files once more under OpenVINO's bf16 precision hint (``openvino-bf16``: what OpenVINO
  picks by itself on CPUs with bf16 support; not f32 parity);
- ``xfeat`` also as the whole extractor (preprocessing + network + NumPy post-processing);
- PyTorch eager running the same networks on the same input tensors, when the caller hands in
  the export side's twins (``twins=rgbd_reloc.export.bench.TorchTwins()``; the command
  ``python -m rgbd_reloc.export.bench models ...`` does). The runtime never imports torch or the
  export side: ``reloc-bench models`` alone skips those rows with a note;
- the classical OpenCV extractors through the runtime's own factory (``orb``, ``sift``, ``asift``).

Every variant exists at each thread count asked for. The measurement is interleaved: in each
round every variant is called once on the round's frame (rounds cycle through the frames), the
order of the variants rotating from round to round, with a short sleep between calls so one
runtime's spinning worker threads do not eat into the next one's time. Thread settings that are
process-wide (OpenCV's, torch's) are switched between the groups of a round, outside the timed
calls. The result holds median and p90 per variant, ratios between variants, output parity
(max abs difference against onnxruntime fp32 on one real frame), the load average at the start
and the end, and optionally profiles per network (time per operator type): onnxruntime's
profiler, torch.profiler on the eager twin, OpenVINO's per-node counters, one after the other.
"""
from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..core.choices import PRECISIONS
from ..core.errors import InputError, ModelError
from ..core.log import emitter

NETWORKS = ("xfeat", "global-rgb", "global-depth")


OPENCV = ("orb", "sift", "asift")


VARIANT_BACKENDS = ("onnxruntime", "openvino", "openvino-bf16", "torch", "opencv")


LABEL = {"onnxruntime": "ORT", "openvino": "OpenVINO", "openvino-bf16": "OpenVINO bf16 hint",
         "torch": "torch eager", "opencv": "OpenCV"}


@dataclass
class Variant:
    network: str          # xfeat | global-rgb | global-depth | orb | sift | asift
    stage: str            # "network" (the network alone) | "extractor" (image -> Features)
    backend: str          # onnxruntime | openvino | openvino-bf16 | torch | opencv
    precision: str        # fp32 | fp16 | int8 | "-" (OpenCV)
    threads: int
    call: Callable[[int], object]      # frame index -> output; this is what is timed

    @property
    def key(self) -> str:
        return f"{self.network}/{self.stage}/{self.backend}/{self.precision}/t{self.threads}"


def resolve_threads(spec) -> list[int]:
    """'1,0' -> [1, cpu_count]: 0 means all cores, given to every backend as that number."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for s in items:
        n = int(s)
        if n < 0:
            raise InputError(f"thread count must be >= 0, got {n}")
        n = n or (os.cpu_count() or 1)
        if n not in out:
            out.append(n)
    return out


def load_frames(queries, limit: int) -> list[dict]:
    """``limit`` frames spread evenly over a frame folder: colour BGR, depth metres, name."""
    from ..io.frames import open_frames
    src = open_frames(queries)
    if len(src) == 0:
        raise InputError(f"{queries}: no frames")
    idx = sorted({int(i) for i in np.linspace(0, len(src) - 1, max(1, min(limit, len(src)))).round()})
    return [{"name": src[i].name, "color": src[i].color(), "depth": src[i].depth()} for i in idx]


def machine_info() -> dict:
    import onnxruntime
    info = {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "onnxruntime": onnxruntime.__version__, "opencv": cv2.__version__, "numpy": np.__version__}
    from ..core.cpu import cpu_model
    info["cpu"] = cpu_model()
    return info


def _max_abs(a: dict, b: dict) -> dict:
    return {k: float(np.abs(np.asarray(a[k], np.float32) - np.asarray(b[k], np.float32)).max()) for k in a}


def _openvino_version():
    try:
        import openvino
    except ImportError:
        return None
    return openvino.__version__


NO_TWINS = ("torch eager rows skipped: they come from the export side, which the runtime does not import "
            "(python -m rgbd_reloc.export.bench models ..., the same options)")


def _twin_side(twins, networks, model_path, xfeat_weights, checkpoints, log):
    """{network: (runner, description)} from the export side's eager twins, or a note why there is none.

    ``twins`` (``rgbd_reloc.export.bench.TorchTwins``) has ``runners(networks, model_path,
    xfeat_weights, checkpoints, log) -> (dict, note)``, ``profile(runner, x, threads) -> dict`` and
    ``version``; a runner is called on the network input and has ``outputs(x)`` and ``set_threads(n)``."""
    if twins is None:
        return {}, NO_TWINS
    return twins.runners(networks, model_path, xfeat_weights, checkpoints, log)


def build_variants(frames, networks=NETWORKS, precisions=PRECISIONS, threads=(1, 2), backends=VARIANT_BACKENDS,
                   max_features: int = 2000, xfeat_weights=None, checkpoints=None, opencv=OPENCV, log=None,
                   twins=None):
    """(variants, context): the callables to time and what the report needs besides times."""
    log = emitter(log, "bench")
    from ..features.local_onnx import OnnxLocalExtractor
    from ..features.opencv import make_opencv_extractor
    from ..inference.onnx_model import OnnxModel, default_model_path
    from ..inference.preprocess import prepare

    def model_path(net, prec):
        return default_model_path(net, prec)

    colors = [f["color"] for f in frames]
    variants: list[Variant] = []
    notes: list[str] = []
    onnx_backends = [b for b in ("onnxruntime", "openvino", "openvino-bf16") if b in backends]
    if any(b.startswith("openvino") for b in onnx_backends) and _openvino_version() is None:
        notes.append("OpenVINO rows skipped: the openvino package is not installed (pip install 'rgbd-reloc[openvino]')")
        onnx_backends = [b for b in onnx_backends if not b.startswith("openvino")]
    inputs, ref_models, files = {}, {}, {}
    for net in networks:
        ref = OnnxModel(model_path(net, "fp32"), threads=threads[0])
        ref_models[net] = ref
        # the network input of every frame, made once from the fp32 model's metadata (the fp16 and
        # int8 variants carry the same preprocessing metadata; checked below)
        inputs[net] = [prepare(f["depth"] if ref.kind == "global-depth" else f["color"], ref.meta)[0] for f in frames]
        for prec in precisions:
            path = model_path(net, prec)
            files[f"{net}/{prec}"] = path.name
            for t in threads:
                for be in onnx_backends:
                    if be == "openvino-bf16":
                        if prec != "fp32":
                            continue
                        m = OnnxModel(path, threads=t, backend="openvino", precision_hint="bf16")
                    else:
                        m = OnnxModel(path, threads=t, backend=be)
                    for k in ("input", "size_rule", "normalize", "depth"):
                        if m.meta.get(k) != ref.meta.get(k):
                            raise ModelError(f"{path}: preprocessing metadata {k!r} differs from the fp32 model's")
                    xs = inputs[net]
                    variants.append(Variant(net, "network", be, prec, t, lambda i, m=m, xs=xs: m.run(xs[i])))
                    if net == "xfeat":
                        # the runtime's extractor around this very model object (for OpenVINO the
                        # only way in: the extractor calls nothing of its model but .run and .meta)
                        ex = OnnxLocalExtractor(path, top_k=max_features, threads=t)
                        ex.model = m
                        variants.append(Variant(net, "extractor", be, prec, t, lambda i, ex=ex: ex(colors[i])))
    runners = {}
    sources = {net: f"{files.get(net + '/fp32')} (+ fp16, int8)" for net in networks}
    if "torch" in backends:
        runners, note = _twin_side(twins, networks, model_path, xfeat_weights, checkpoints, log)
        if note:
            notes.append(note)
        for net, (runner, what) in runners.items():
            sources[net] += f"; torch eager: {what}"
            for t in threads:
                variants.append(Variant(net, "network", "torch", "fp32", t,
                                        lambda i, r=runner, xs=inputs[net]: r(xs[i])))
    if "opencv" in backends:
        for name in opencv:
            ex = make_opencv_extractor(name, max_features)
            for t in threads:
                variants.append(Variant(name, "extractor", "opencv", "-", t, lambda i, ex=ex: ex(colors[i])))

    def set_threads(t: int) -> None:
        cv2.setNumThreads(int(t))
        for runner, _ in runners.values():
            runner.set_threads(t)
            break   # torch's thread count is process-wide: once is enough

    ctx = {"inputs": inputs, "ref_models": ref_models, "runners": runners, "twins": twins, "notes": notes,
           "sources": sources, "set_threads": set_threads, "files": files}
    return variants, ctx


def measure(variants: list[Variant], nframes: int, runs: int, threads, set_threads, warmup: int = 3,
            gap_ms: float = 5.0, log=None) -> dict[str, list[float]]:
    """Interleaved timing: ``warmup`` + ``runs`` rounds; in each, every variant once on frame
    ``round % nframes``, grouped by thread count, the order within a group rotating each round."""
    log = emitter(log, "bench")
    groups = {t: [v for v in variants if v.threads == t] for t in threads}
    times: dict[str, list[float]] = {v.key: [] for v in variants}
    gap = max(0.0, gap_ms) / 1e3
    t_start = time.perf_counter()
    for r in range(-warmup, runs):
        i = r % nframes
        for t in threads:
            set_threads(t)
            g = groups[t]
            if not g:
                continue
            k = r % len(g)
            for v in g[k:] + g[:k]:
                if gap:
                    time.sleep(gap)
                t0 = time.perf_counter()
                v.call(i)
                dt = (time.perf_counter() - t0) * 1e3
                if r >= 0:
                    times[v.key].append(dt)
        if r >= 0 and (r + 1) % max(1, runs // 5) == 0:
            log(f"  round {r + 1}/{runs} ({time.perf_counter() - t_start:.0f} s)")
    return times


def parity(ctx: dict, variants: list[Variant]) -> dict:
    """Max abs difference of every output against onnxruntime fp32 (same threads setting), frame 0."""
    out = {}
    for net, ref in ctx["ref_models"].items():
        x = ctx["inputs"][net][0]
        base = ref.run(x)
        p: dict = {}
        if net in ctx["runners"]:
            p["torch_eager_vs_ort_fp32"] = _max_abs(base, ctx["runners"][net][0].outputs(x))
        for v in variants:
            if v.network != net or v.stage != "network" or v.backend == "torch" or v.threads != variants[0].threads:
                continue
            if v.backend == "onnxruntime" and v.precision == "fp32":
                continue
            p[f"{v.backend}_{v.precision}_vs_ort_fp32"] = _max_abs(base, v.call(0))
            if v.backend == "openvino":
                twin = next(w for w in variants if w.network == net and w.stage == "network"
                            and w.backend == "onnxruntime" and w.precision == v.precision and w.threads == v.threads)
                p[f"openvino_{v.precision}_vs_ort_{v.precision}"] = _max_abs(twin.call(0), v.call(0))
        out[net] = {k: {o: float(f"{d:.3g}") for o, d in val.items()} for k, val in p.items()}
    return out


def profile_ort(path, x: np.ndarray, threads: int, runs: int = 20, warmup: int = 3) -> dict:
    """onnxruntime's own profiler (``SessionOptions.enable_profiling``) on one model with the
    runtime's session settings: mean ms per run by operator type and the costliest nodes, after
    ``warmup`` runs that are left out, and what the nodes do not account for (session overhead)."""
    import onnxruntime as ort
    with tempfile.TemporaryDirectory() as d:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.enable_profiling = True
        opts.profile_file_prefix = str(Path(d) / "ort_profile")
        s = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        inp = s.get_inputs()[0]
        feed = {inp.name: x.astype(np.float16) if inp.type == "tensor(float16)" else x}
        for _ in range(warmup + runs):
            s.run(None, feed)
        events = json.loads(Path(s.end_profiling()).read_text())
    model_runs = sorted((e["ts"], e["dur"]) for e in events
                        if e.get("cat") == "Session" and e.get("name") == "model_run")
    cut = model_runs[warmup - 1][0] + model_runs[warmup - 1][1] if warmup and len(model_runs) >= warmup else 0
    timed = [dur for ts, dur in model_runs if ts >= cut]
    n = max(len(timed), 1)
    by_op: dict[str, float] = {}
    nodes: dict[str, float] = {}
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time") or e["ts"] < cut:
            continue
        op = e.get("args", {}).get("op_name", "?")
        by_op[op] = by_op.get(op, 0.0) + e["dur"]
        name = e["name"][: -len("_kernel_time")]
        nodes[name] = nodes.get(name, 0.0) + e["dur"]
    total = max(sum(by_op.values()), 1e-9)
    return {"model": Path(path).name, "threads": int(threads), "runs": len(timed),
            "model_run_median_ms": round(float(np.median(timed)) / 1e3, 2) if timed else None,
            # the nodes' time is part of the runs': their mean is the like to compare it with
            "model_run_mean_ms": round(float(np.mean(timed)) / 1e3, 2) if timed else None,
            "node_time_mean_ms": round(total / n / 1e3, 2),
            "ops_ms": [{"op": op, "ms": round(us / n / 1e3, 3), "share": round(us / total, 3)}
                       for op, us in sorted(by_op.items(), key=lambda kv: -kv[1])],
            "top_nodes_ms": [{"node": k, "ms": round(us / n / 1e3, 3)}
                             for k, us in sorted(nodes.items(), key=lambda kv: -kv[1])[:8]]}


def profile_openvino(path, x: np.ndarray, threads: int, runs: int = 20, warmup: int = 3) -> dict:
    """OpenVINO's per-node counters (``PERF_COUNT``) on one model at f32 inference precision:
    mean ms per run by node type, after ``warmup`` runs that are left out."""
    import openvino as ov
    core = ov.Core()
    model = core.read_model(str(path))
    model.reshape({model.inputs[0].get_any_name(): ov.PartialShape(list(x.shape))})
    compiled = core.compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": int(threads),
                                                 "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1, "PERF_COUNT": True})
    req = compiled.create_infer_request()
    for _ in range(warmup):
        req.infer({0: x})
    by_type: dict[str, float] = {}
    wall = []
    for _ in range(runs):
        t0 = time.perf_counter()
        req.infer({0: x})
        wall.append((time.perf_counter() - t0) * 1e3)
        for info in req.profiling_info:
            by_type[info.node_type] = by_type.get(info.node_type, 0.0) + info.real_time.total_seconds() * 1e3
    total = max(sum(by_type.values()), 1e-9)
    return {"runs": runs, "wall_median_ms": round(float(np.median(wall)), 2), "node_time_mean_ms": round(total / runs, 2),
            "ops_ms": [{"op": k, "ms": round(v / runs, 3), "share": round(v / total, 3)}
                       for k, v in sorted(by_type.items(), key=lambda kv: -kv[1])[:12]]}


def _stats(ts) -> dict:
    a = np.asarray(ts, np.float64)
    return {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
            "mean_ms": round(float(a.mean()), 2), "n": int(a.size)}


def compute_ratios(rows: list[dict], threads) -> list[dict]:
    """Speed-ups (baseline median / variant median; > 1 means the variant is faster)."""
    med = {(r["network"], r["stage"], r["backend"], r["precision"], r["threads"]): r["median_ms"] for r in rows}

    def ratio(base, other):
        a, b = med.get(base), med.get(other)
        return round(a / b, 2) if a and b else None

    out = []
    for net in NETWORKS:
        for t in threads:
            ort32 = (net, "network", "onnxruntime", "fp32", t)
            ov32 = (net, "network", "openvino", "fp32", t)
            torch_ = (net, "network", "torch", "fp32", t)
            r = {"network": net, "threads": t,
                 "ort_fp32_over_torch": ratio(torch_, ort32),
                 "openvino_fp32_over_torch": ratio(torch_, ov32),
                 "openvino_bf16_over_ort_fp32": ratio(ort32, (net, "network", "openvino-bf16", "fp32", t)),
                 "ort_fp16_over_ort_fp32": ratio(ort32, (net, "network", "onnxruntime", "fp16", t)),
                 "ort_int8_over_ort_fp32": ratio(ort32, (net, "network", "onnxruntime", "int8", t))}
            for p in PRECISIONS:
                r[f"openvino_over_ort_{p}"] = ratio((net, "network", "onnxruntime", p, t),
                                                    (net, "network", "openvino", p, t))
            if net == "xfeat":
                r["extractor_openvino_over_ort_fp32"] = ratio((net, "extractor", "onnxruntime", "fp32", t),
                                                              (net, "extractor", "openvino", "fp32", t))
            if any(v is not None for k, v in r.items() if k not in ("network", "threads")):
                out.append(r)
    return out


def bench_models(queries, networks=NETWORKS, precisions=PRECISIONS, threads="1,0", backends=VARIANT_BACKENDS,
                 runs: int = 30, limit: int = 10, max_features: int = 2000, warmup: int = 3, gap_ms: float = 5.0,
                 xfeat_weights=None, checkpoints=None, opencv=OPENCV, profile: bool | str = "auto",
                 command: str | None = None, log=None, twins=None) -> dict:
    """Measure everything (see the module doc); returns the JSON-able result. ``twins``: the export
    side's eager twins (None: no torch rows)."""
    log = emitter(log, "bench")
    threads = resolve_threads(threads)
    for b in backends:
        if b not in VARIANT_BACKENDS:
            raise InputError(f"unknown backend {b!r}; one of {', '.join(VARIANT_BACKENDS)}")
    for n in networks:
        if n not in NETWORKS:
            raise InputError(f"unknown network {n!r}; one of {', '.join(NETWORKS)}")
    load_start = [round(v, 2) for v in os.getloadavg()]
    t0 = time.time()
    frames = load_frames(queries, limit)
    log(f"{len(frames)} frames from {queries} ({frames[0]['color'].shape[1]}x{frames[0]['color'].shape[0]})")
    variants, ctx = build_variants(frames, networks, precisions, threads, backends, max_features,
                                   xfeat_weights, checkpoints, opencv, log, twins)
    for n in ctx["notes"]:
        log(f"note: {n}")
    log(f"{len(variants)} variants, {runs} interleaved rounds (+{warmup} warm-up), threads {threads}")
    times = measure(variants, len(frames), runs, threads, ctx["set_threads"], warmup, gap_ms, log)
    rows = [dict(network=v.network, stage=v.stage, backend=v.backend, precision=v.precision, threads=v.threads,
                 **_stats(times[v.key])) for v in variants]
    ctx["set_threads"](threads[0])
    par = parity(ctx, variants)
    ratios = compute_ratios(rows, threads)
    prof = []
    if profile:
        for net in networks:
            for t in threads:
                r = next((x for x in ratios if x["network"] == net and x["threads"] == t), None)
                slow = r is not None and r["ort_fp32_over_torch"] is not None and r["ort_fp32_over_torch"] < 2.0
                if profile == "all" or profile is True or slow:
                    log(f"profiling onnxruntime {net} fp32 at {t} thread(s) ...")
                    entry = dict(network=net, **profile_ort(ctx["ref_models"][net].path, ctx["inputs"][net][0], t))
                    if net in ctx["runners"]:
                        entry["torch"] = twins.profile(ctx["runners"][net][0], ctx["inputs"][net][0], t)
                    if "openvino" in backends and _openvino_version() is not None:
                        entry["openvino"] = profile_openvino(ctx["ref_models"][net].path, ctx["inputs"][net][0], t)
                    prof.append(entry)
    load_end = [round(v, 2) for v in os.getloadavg()]
    info = machine_info()
    info["openvino"] = _openvino_version()
    if ctx["runners"]:
        info["torch"] = twins.version
    return {"format": "rgbd-reloc-bench-models/1", "command": command, "queries": str(queries),
            "frames": [f["name"] for f in frames], "input_size": list(frames[0]["color"].shape[:2][::-1]),
            "runs": runs, "warmup": warmup, "gap_ms": gap_ms, "threads": threads, "max_features": max_features,
            "machine": info, "load_average_start": load_start, "load_average_end": load_end,
            "seconds": round(time.time() - t0, 1), "models": ctx["files"], "sources": ctx["sources"],
            "notes": ctx["notes"], "rows": rows, "ratios": ratios, "parity": par, "profile": prof}


def _fmt(r: dict | None) -> str:
    return f"{r['median_ms']:.2f} ({r['p90_ms']:.2f})" if r else ""


def _x(v) -> str:
    return "" if v is None else f"{v:.2f}x"


def markdown(res: dict) -> str:
    """The result as Markdown: header lines, the time table, the ratio table, parity, profiles."""
    th = res["threads"]
    m = res["machine"]
    lines = []
    if res.get("command"):
        lines.append(f"Command: `{res['command']}`")
    lines += [
        f"Machine: {m.get('cpu', '?')}, {m['machine']}, {m['cpus']} cores; onnxruntime {m['onnxruntime']}, "
        f"OpenVINO {m.get('openvino') or 'not installed'}, torch {m.get('torch', 'not importable')}, "
        f"OpenCV {m['opencv']}, NumPy {m['numpy']}.",
        f"Inputs: {len(res['frames'])} frames of {res['queries']} ({res['input_size'][0]}x{res['input_size'][1]}), "
        f"{res['runs']} interleaved rounds (+{res['warmup']} warm-up), {res['gap_ms']} ms pause between calls; "
        f"local features capped at {res['max_features']}.",
        f"Load average (1, 5, 15 min): start {', '.join(map(str, res['load_average_start']))}; "
        f"end {', '.join(map(str, res['load_average_end']))}. Wall time {res['seconds']} s.",
        ""]
    for n in res.get("notes", []):
        lines.append(f"Note: {n}")
    if res.get("notes"):
        lines.append("")
    by = {}
    for r in res["rows"]:
        by.setdefault((r["network"], r["stage"], r["backend"], r["precision"]), {})[r["threads"]] = r
    head = ["network", "stage", "backend", "precision"] + [f"{t} thread{'s' if t > 1 else ''} ms median (p90)" for t in th]
    if len(th) > 1:
        head.append(f"{th[0]} -> {th[-1]} threads")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (net, stage, be, prec), per in by.items():
        cells = [net, stage, LABEL.get(be, be), prec] + [_fmt(per.get(t)) for t in th]
        if len(th) > 1:
            a, b = per.get(th[0]), per.get(th[-1])
            cells.append(_x(round(a["median_ms"] / b["median_ms"], 2)) if a and b else "")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if res["ratios"]:
        cols = [("ort_fp32_over_torch", "ORT fp32 vs torch"), ("openvino_fp32_over_torch", "OpenVINO fp32 vs torch"),
                ("ort_fp16_over_ort_fp32", "ORT fp16 vs fp32"), ("ort_int8_over_ort_fp32", "ORT int8 vs fp32"),
                ("openvino_over_ort_fp32", "OpenVINO vs ORT fp32"), ("openvino_over_ort_fp16", "OpenVINO vs ORT fp16"),
                ("openvino_over_ort_int8", "OpenVINO vs ORT int8"),
                ("openvino_bf16_over_ort_fp32", "OpenVINO bf16 hint vs ORT fp32"),
                ("extractor_openvino_over_ort_fp32", "xfeat extractor OpenVINO vs ORT fp32")]
        cols = [c for c in cols if any(r.get(c[0]) is not None for r in res["ratios"])]
        lines.append("Speed-ups (median of the baseline / median of the variant; > 1: the first-named is faster):")
        lines.append("")
        lines += ["| network | threads | " + " | ".join(c[1] for c in cols) + " |", "|" + "---|" * (len(cols) + 2)]
        for r in res["ratios"]:
            lines.append(f"| {r['network']} | {r['threads']} | " + " | ".join(_x(r.get(c[0])) for c in cols) + " |")
        lines.append("")
    if res["parity"]:
        lines.append(f"Parity on frame {res['frames'][0]} (max abs difference per output):")
        lines.append("")
        lines += ["| network | comparison | max abs diff |", "|---|---|---|"]
        for net, p in res["parity"].items():
            for k, d in p.items():
                lines.append(f"| {net} | {k.replace('_', ' ')} | " + ", ".join(f"{o} {v:.3g}" for o, v in d.items()) + " |")
        lines.append("")
    for p in res.get("profile", []):
        top = ", ".join(f"{o['op']} {o['ms']:.2f} ms ({100 * o['share']:.0f} %)" for o in p["ops_ms"][:6])
        lines.append(f"- onnxruntime profile, {p['model']} at {p['threads']} thread(s): model_run median "
                     f"{p['model_run_median_ms']} ms, nodes {p['node_time_mean_ms']} ms; by operator: {top}.")
        if "torch" in p:
            tp = p["torch"]
            top = ", ".join(f"{o['op']} {o['ms']:.2f} ms ({100 * o['share']:.0f} %)" for o in tp["ops_ms"][:6])
            lines.append(f"  torch eager profile, same input and threads: {tp['wall_mean_ms']} ms per run under the "
                         f"profiler; by operator (self CPU): {top}.")
        if "openvino" in p:
            op = p["openvino"]
            top = ", ".join(f"{o['op']} {o['ms']:.2f} ms ({100 * o['share']:.0f} %)" for o in op["ops_ms"][:6])
            lines.append(f"  OpenVINO f32 profile (PERF_COUNT), same input and threads: {op['wall_median_ms']} ms per run; "
                         f"by node type: {top}.")
    return "\n".join(lines).rstrip() + "\n"
