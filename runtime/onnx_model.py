"""An ONNX model file run by onnxruntime on the CPU, with its ``rgbd_reloc.*`` metadata parsed.

Every model the project exports describes itself (docs/INTERFACES.md): what it is (``kind``), how
its input is made (``input``, ``size_rule``, ``normalize``, ``depth``) and what comes out. The
runtime configures itself from that metadata only.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

PREFIX = "rgbd_reloc."
KINDS = ("local", "global-rgb", "global-depth")
REQUIRED = ("kind", "name", "input", "size_rule", "outputs")
# Default file of each kind in models/; precision variants are <stem>.<precision>.onnx.
DEFAULT_FILES = {"local": "xfeat", "xfeat": "xfeat", "global-rgb": "global-rgb",
                 "global-depth": "global-depth", "superpoint": "superpoint"}


class ModelError(ValueError):
    pass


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
    """One ONNX file in an onnxruntime CPU session (``threads`` = intra-op threads, None = ort's)."""

    def __init__(self, path, threads: int | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: model file not found")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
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
        self._sha = None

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

    def run(self, x: np.ndarray | dict) -> dict[str, np.ndarray]:
        """Run on one input array (or a dict of inputs); returns {output name: array}."""
        feeds = x if isinstance(x, dict) else {self.input_name: x}
        if self.input_type == "tensor(float16)":
            feeds = {k: np.asarray(v, np.float16) for k, v in feeds.items()}
        outs = self.session.run(self.output_names, feeds)
        return {n: (o.astype(np.float32) if o.dtype == np.float16 else o)
                for n, o in zip(self.output_names, outs)}
