"""``reloc-export variants``: fp16 and static int8 versions of an exported fp32 model.

- fp16: weights and activations in float16 (onnxruntime's converter), inputs and outputs kept
  float32 so callers do not change.
- int8: static quantisation in QDQ format of the convolutions, weights per-channel int8
  (symmetric), activations uint8, calibrated on frames of the map (``--calib`` frame folder,
  preprocessed by the runtime from the model's own metadata) with the 99.999th-percentile
  range (MinMax lost 13 points of depth recall@1 on kitchen-hard, percentile none). The
  NetVLAD/whitening head stays float. Never dynamic quantisation (bad for CNNs).
The ``rgbd_reloc.*`` metadata is carried over with ``export.precision`` updated.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnx
from rgbd_reloc.runtime.inference.onnx_model import PREFIX, parse_metadata
from rgbd_reloc.runtime.inference.preprocess import prepare

from .onnx_io import finalize


def _meta_of(model: onnx.ModelProto, path) -> dict:
    return parse_metadata({p.key: p.value for p in model.metadata_props}, str(path))


def _variant_meta(meta: dict, precision: str, **extra) -> dict:
    m = {k: v for k, v in meta.items()}
    m["export"] = dict(meta.get("export", {}), precision=precision, **extra)
    return m


def toposort(graph: onnx.GraphProto) -> None:
    """Reorder ``graph.node`` topologically in place (the fp16 converter appends its input casts
    at the end, which onnx.checker rejects)."""
    produced = {i.name for i in graph.input} | {i.name for i in graph.initializer} | {""}
    nodes = list(graph.node)
    done: list = []
    pending = nodes
    while pending:
        rest = []
        for n in pending:
            if all(i in produced for i in n.input):
                done.append(n)
                produced.update(n.output)
            else:
                rest.append(n)
        if len(rest) == len(pending):
            raise ValueError(f"graph has a cycle or a missing input near node {rest[0].name}")
        pending = rest
    del graph.node[:]
    graph.node.extend(done)


def to_fp16(src, out) -> Path:
    from onnxruntime.transformers.float16 import convert_float_to_float16
    model = onnx.load(str(src))
    meta = _meta_of(model, src)
    half = convert_float_to_float16(model, keep_io_types=True, disable_shape_infer=False)
    toposort(half.graph)
    return finalize(half, Path(out), _variant_meta(meta, "fp16", converted_from=Path(src).name))


def calibration_inputs(frames, meta: dict, count: int = 32, seed: int = 0, indices=None) -> list[np.ndarray]:
    """``count`` frames of a folder (of ``indices`` if given), chosen evenly with a seeded offset,
    as network inputs."""
    from rgbd_reloc.runtime.io.frames import open_frames
    src = open_frames(frames)
    rng = np.random.default_rng(seed)
    pool = list(range(len(src))) if indices is None else list(indices)
    n = len(pool)
    step = max(1, n // count)
    start = int(rng.integers(0, step))
    idx = [pool[k] for k in range(start, n, step)][:count]
    depth = meta["input"].get("channels") == "depth"
    return [prepare(src[i].depth() if depth else src[i].color(), meta)[0] for i in idx]


def to_int8(src, out, calib_frames, count: int = 32, seed: int = 0, indices=None,
            method: str = "percentile", reduce_range: bool = True) -> Path:
    """A static QDQ int8 copy of ``src`` calibrated on ``count`` frames. ``reduce_range``: 7-bit
    weights, so that the u8 x s8 products of CPUs without VNNI (AVX2 alone, most robot computers)
    cannot saturate their 16-bit pair sums; the full range suits VNNI and AMX machines only."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model = onnx.load(str(src))
    meta = _meta_of(model, src)
    inputs = calibration_inputs(calib_frames, meta, count, seed, indices)
    name = model.graph.input[0].name

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(inputs)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {name: x}

    with tempfile.TemporaryDirectory() as td:
        pre = Path(td) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        q = Path(td) / "q.onnx"
        exclude = float_nodes(onnx.load(str(pre)))
        quantize_static(str(pre), str(q), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        op_types_to_quantize=["Conv"], nodes_to_exclude=exclude, reduce_range=reduce_range,
                        calibrate_method={"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                                          "entropy": CalibrationMethod.Entropy}[method],
                        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        qm = onnx.load(str(q))
    return finalize(qm, Path(out), _variant_meta(meta, "int8", converted_from=Path(src).name, quant_format="QDQ",
                                                 per_channel=True, calibration_frames=count,
                                                 calibration_method=method, float_nodes=exclude,
                                                 reduce_range=bool(reduce_range),
                                                 calibration_source="/".join(Path(calib_frames).parts[-2:])))


def float_nodes(model: onnx.ModelProto, keep_float=("netvlad", "whiten")) -> list[str]:
    """Nodes left in float: those reading a weight of the NetVLAD / whitening head (its soft
    assignment and residual aggregation are sensitive; the convolutions of the backbone are
    where the time goes)."""
    inits = {i.name for i in model.graph.initializer}
    return [n.name for n in model.graph.node
            if any(i in inits and any(k in i.lower() for k in keep_float) for i in n.input)]


def variant_path(src, precision: str) -> Path:
    src = Path(src)
    return src.with_name(f"{src.stem}.{precision}.onnx")


def _cmd(args) -> int:
    from .manifest import update_manifest
    for prec in args.precision:
        out = variant_path(args.model, prec)
        if prec == "fp16":
            to_fp16(args.model, out)
            cmd = f"reloc-export variants --model {Path(args.model).name} --precision fp16"
        else:
            if not args.calib:
                raise ValueError("int8 needs --calib FRAMES (frames of the map to calibrate on)")
            to_int8(args.model, out, args.calib, args.count, args.seed)
            cmd = (f"reloc-export variants --model {Path(args.model).name} --precision int8 "
                   f"--calib {'/'.join(Path(args.calib).parts[-2:])} --count {args.count} --seed {args.seed}")
        from .manifest import read_manifest
        parent = read_manifest(Path(args.model).parent)["models"].get(Path(args.model).name, {})
        update_manifest(out, command=cmd, derived_from=Path(args.model).name,
                        source=f"{prec} conversion of {Path(args.model).name}: {parent.get('source', '')}".strip(": "),
                        licence=parent.get("licence", "that of " + Path(args.model).name))
        print(f"wrote {out}")
    return 0


def add_command(sub) -> None:
    p = sub.add_parser("variants", help="fp16 / static int8 (QDQ, per-channel) versions of an fp32 model")
    p.add_argument("--model", required=True, help="an exported fp32 ONNX model")
    p.add_argument("--precision", nargs="+", choices=["fp16", "int8"], default=["fp16", "int8"])
    p.add_argument("--calib", default=None, help="frame folder to calibrate int8 on (the map's frames)")
    p.add_argument("--count", type=int, default=32, help="calibration frames")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd)
    _ = PREFIX
