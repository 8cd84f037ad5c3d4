"""An ONNX model file run by onnxruntime on the CPU, with its ``rgbd_reloc.*`` metadata parsed.

Every model the project exports describes itself (docs/INTERFACES.md): what it is (``kind``), how
its input is made (``input``, ``size_rule``, ``normalize``, ``depth``) and what comes out. The
runtime configures itself from that metadata only.

Two CPU backends run the same ONNX file behind the same ``run()`` contract: onnxruntime (the
default, a dependency) and OpenVINO (optional, ``pip install 'rgbd-reloc[openvino]'``), which
``reloc-bench models`` measured about 1.3x faster on the two XFeat networks at f32 and not faster on
the depth branch (docs/bench_models.md).
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..core.choices import ENGINES
from ..core.errors import ModelError

PREFIX = "rgbd_reloc."


KINDS = ("local", "global-rgb", "global-depth", "global-rgb-head")


REQUIRED = ("kind", "name", "input", "size_rule", "outputs")


_OV_INPUT_LOCK = threading.Lock()


def resolve_engine(engine: str = "auto") -> str:
    """The engine an engine name stands for. ``auto``: OpenVINO when the package is installed (the
    ``openvino`` extra; the same files), computing in bf16 where the CPU does so natively
    (``openvino-bf16``: OpenVINO's own default there) and in f32 elsewhere; onnxruntime without
    OpenVINO. BENCHMARKS.md compares the engines end to end per CPU kind, with their accuracy."""
    if engine == "auto":
        import importlib.util
        if importlib.util.find_spec("openvino") is None:
            return "onnxruntime"
        return "openvino-bf16" if _cpu_has_bf16() else "openvino"
    if engine not in ENGINES:
        raise ModelError(f"unknown engine {engine!r}; one of {', '.join(ENGINES)}")
    return engine


@functools.lru_cache(maxsize=1)
def _cpu_has_bf16() -> bool:
    """Whether OpenVINO's CPU plugin computes bf16 natively here (AVX512-BF16 or AMX); elsewhere a
    bf16 hint would be emulated, slower than f32."""
    try:
        import openvino as ov
        return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    except Exception:  # noqa: BLE001 - no usable OpenVINO CPU plugin: no bf16
        return False


# Default file of each kind in models/; precision variants are <stem>.<precision>.onnx.
DEFAULT_FILES = {"local": "xfeat", "xfeat": "xfeat", "global-rgb": "global-rgb",
                 "global-depth": "global-depth", "superpoint": "superpoint", "global-rgb-head": "global-rgb-head"}


def models_dir() -> Path:
    """Where the default models live: $RELOC_MODELS, else the installed ``rgbd_reloc.models``."""
    env = os.environ.get("RELOC_MODELS")
    if env:
        return Path(env)
    import rgbd_reloc.models as m
    return Path(next(iter(m.__path__)))


def default_model_path(kind: str, precision: str = "fp32") -> Path:
    """The shipped model for ``kind`` (local | xfeat | global-rgb | global-depth | superpoint)."""
    if kind not in DEFAULT_FILES:
        raise ModelError(f"unknown model kind {kind!r}; one of {', '.join(DEFAULT_FILES)}")
    if precision not in ("fp32", "fp16", "int8"):
        raise ModelError(f"unknown precision {precision!r}; one of fp32, fp16, int8")
    stem = DEFAULT_FILES[kind]
    name = f"{stem}.onnx" if precision == "fp32" else f"{stem}.{precision}.onnx"
    path = models_dir() / name
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: default {kind} model ({precision}) not found; regenerate it with "
            f"`reloc-export` (see models/manifest.json)")
    return path


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parse_metadata(props: dict, source: str = "model") -> dict:
    """``rgbd_reloc.*`` string props -> dict (prefix dropped, JSON values decoded)."""
    meta = {}
    for k, v in props.items():
        if not k.startswith(PREFIX):
            continue
        key = k[len(PREFIX):]
        try:
            meta[key] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            meta[key] = v
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ModelError(f"{source}: not an rgbd-reloc model (metadata lacks "
                         f"{', '.join(PREFIX + k for k in missing)})")
    if meta["kind"] not in KINDS:
        raise ModelError(f"{source}: unknown model kind {meta['kind']!r}")
    return meta


class OnnxModel:
    """One ONNX file in a CPU inference session (``threads`` = intra-op threads, None = the
    backend's default).

    ``backend="onnxruntime"`` (default) or ``"openvino"`` (the optional OpenVINO CPU runtime, f32
    inference precision unless ``precision_hint`` says otherwise: OpenVINO would otherwise pick
    bf16 on CPUs that have it), ``"openvino-bf16"`` (OpenVINO with the bf16 hint; ``.backend`` is
    then ``openvino``, ``.engine`` the name given) or ``"auto"`` (``resolve_engine``). All give the
    same ``.meta``, ``.input_name``, ``.input_type``, ``.output_names`` and ``.run()``. The OpenVINO backend compiles the graph for each input shape
    it is given (a few shapes are kept), so the first call at a new size is slow.
    """

    def __init__(self, path, threads: int | None = None, backend: str = "onnxruntime",
                 precision_hint: str = "f32"):
        self.path = Path(path)
        if backend not in ENGINES:
            raise ModelError(f"{self.path}: unknown backend {backend!r}; one of {', '.join(ENGINES)}")
        self.engine = resolve_engine(backend)
        if self.engine == "openvino-bf16":
            backend, precision_hint = "openvino", "bf16"
        else:
            backend = self.engine
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: model file not found")
        self.backend = backend
        self.threads = int(threads) if threads else None
        self._sha = None
        if backend == "openvino":
            self._init_openvino(precision_hint)
            return
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        # onnxruntime's pool threads spin for work after each run; beside the NumPy stages that
        # follow every network here they only take the core away (BENCHMARKS.md, "Code choices").
        # RELOC_ORT_SPIN=1 keeps them spinning.
        if os.environ.get("RELOC_ORT_SPIN", "0") != "1":
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - onnxruntime raises several types
            raise ModelError(f"{self.path}: onnxruntime cannot load it: {e}") from e
        props = self.session.get_modelmeta().custom_metadata_map
        self.meta = parse_metadata(props, str(self.path))
        self.input_name = self.session.get_inputs()[0].name
        self.input_type = self.session.get_inputs()[0].type
        self.output_names = [o.name for o in self.session.get_outputs()]

    def _init_openvino(self, precision_hint: str) -> None:
        try:
            import openvino as ov
        except ImportError as e:
            raise ModelError(f"{self.path}: backend 'openvino' needs the openvino package, which is not "
                             f"installed: pip install 'rgbd-reloc[openvino]' (or pip install openvino)") from e
        self._ov = ov
        self._ov_core = ov.Core()
        try:
            model = self._ov_core.read_model(str(self.path))
        except Exception as e:  # noqa: BLE001 - OpenVINO raises RuntimeError and its own types
            raise ModelError(f"{self.path}: OpenVINO cannot read it: {e}") from e
        try:
            framework = model.get_rt_info()["framework"]
            props = {k: v.astype(str) for k, v in framework.items()}
        except Exception:  # noqa: BLE001 - no metadata at all: parse_metadata names what is missing
            props = {}
        self.meta = parse_metadata(props, str(self.path))
        self._ov_model = model
        self.input_name = model.inputs[0].get_any_name()
        self.input_type = ("tensor(float16)" if model.inputs[0].get_element_type() == ov.Type.f16
                           else "tensor(float)")
        self.output_names = [o.get_any_name() for o in model.outputs]
        # No CPU pinning: OpenVINO pins each compiled model's stream thread, and two models (local
        # and global) run side by side in the Localizer then share one core (BENCHMARKS.md,
        # "Code choices").
        self._ov_config = {"INFERENCE_PRECISION_HINT": str(precision_hint), "PERFORMANCE_HINT": "LATENCY",
                           "NUM_STREAMS": 1, "ENABLE_CPU_PINNING": False}
        if self.threads:
            self._ov_config["INFERENCE_NUM_THREADS"] = self.threads
        self._ov_compiled: dict = {}          # input shapes -> (f32 head request, request, output ports)

    def _ov_request(self, feeds: dict):
        """(head request or None, infer request, output ports) compiled for these input shapes;
        with the bf16 hint the input normalisation may run first in f32 (``openvino_head``)."""
        key = tuple(sorted((k, tuple(v.shape)) for k, v in feeds.items()))
        hit = self._ov_compiled.get(key)
        if hit is None:
            model = self._ov_model.clone()
            head = None
            try:
                model.reshape({k: self._ov.PartialShape(list(v.shape)) for k, v in feeds.items()})
                if self._ov_config["INFERENCE_PRECISION_HINT"] == "bf16":
                    from .openvino_head import split_f32_head
                    parts = split_f32_head(model)
                    if parts is not None:
                        f32 = {**self._ov_config, "INFERENCE_PRECISION_HINT": "f32"}
                        head = self._ov_core.compile_model(parts[0], "CPU", f32).create_infer_request()
                        model = parts[1]
                compiled = self._ov_core.compile_model(model, "CPU", self._ov_config)
            except Exception as e:  # noqa: BLE001
                raise ModelError(f"{self.path}: OpenVINO cannot compile it for input shapes "
                                 f"{dict(key)}: {e}") from e
            # outputs by position: compilation can rename an output (fp16 graphs end in a Convert)
            hit = (head, compiled.create_infer_request(), list(compiled.outputs))
            if len(self._ov_compiled) >= 4:
                self._ov_compiled.pop(next(iter(self._ov_compiled)))
            self._ov_compiled[key] = hit
        return hit

    @property
    def kind(self) -> str:
        return self.meta["kind"]

    @property
    def name(self) -> str:
        return self.meta["name"]

    @property
    def sha256(self) -> str:
        if self._sha is None:
            self._sha = sha256_file(self.path)
        return self._sha

    @property
    def export_precision(self) -> str | None:
        """The precision the model says it was exported at (its ``export`` metadata), or None."""
        p = (self.meta.get("export") or {}).get("precision") if isinstance(self.meta, dict) else None
        return None if p is None else str(p)

    def run(self, x: np.ndarray | dict) -> dict[str, np.ndarray]:
        """Run on one input array (or a dict of inputs); returns {output name: array}."""
        feeds = x if isinstance(x, dict) else {self.input_name: x}
        if self.input_type == "tensor(float16)":
            feeds = {k: np.asarray(v, np.float16) for k, v in feeds.items()}
        if self.backend == "openvino":
            head, req, ports = self._ov_request(feeds)
            # Two models run from two threads (the Localizer's parallel stages) deadlocked now and
            # then in OpenVINO's Python input dispatch (both threads stuck in request.get_tensor):
            # the inputs are handed over under one process-wide lock, as tensors sharing the
            # caller's arrays, and the inference itself runs outside it.
            first = head if head is not None else req
            with _OV_INPUT_LOCK:
                for k, v in feeds.items():
                    first.set_tensor(k, self._ov.Tensor(np.ascontiguousarray(v), shared_memory=True))
            if head is not None:
                normed = head.infer()[0]
                with _OV_INPUT_LOCK:
                    req.set_input_tensor(self._ov.Tensor(normed, shared_memory=True))
            res = req.infer()
            # the request owns its output buffers and reuses them on the next call: copy
            outs = [np.array(res[p]) for p in ports]
        else:
            outs = self.session.run(self.output_names, feeds)
        return {n: (o.astype(np.float32) if o.dtype == np.float16 else o)
                for n, o in zip(self.output_names, outs)}
