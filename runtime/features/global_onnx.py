"""Global (whole-image) descriptors from an ONNX global branch (kind ``global-rgb`` or
``global-depth``): colour BGR or depth in metres -> one L2-normalised float32 vector."""
from __future__ import annotations

import numpy as np

from ..core.errors import ModelError
from ..inference.onnx_model import OnnxModel, default_model_path
from ..inference.preprocess import prepare


class OnnxGlobalDescriptor:
    """``OnnxGlobalDescriptor(path)(image) -> (D,)``; ``path=None`` with ``kind`` picks the shipped model."""

    def __init__(self, path=None, threads: int | None = None, kind: str | None = None,
                 engine: str = "onnxruntime"):
        if path is None:
            if kind is None:
                raise ModelError("OnnxGlobalDescriptor needs a model path or kind='global-rgb'|'global-depth'")
            path = default_model_path(kind)
        self.model = OnnxModel(path, threads=threads, backend=engine)
        if self.model.kind not in ("global-rgb", "global-depth"):
            raise ModelError(f"{self.model.path}: a {self.model.kind} model, not a global descriptor")
        if kind is not None and kind != self.model.kind:
            raise ModelError(f"{self.model.path}: a {self.model.kind} model, expected {kind}")
        out = self.model.meta["outputs"]["descriptor"]
        self.out_name = out["name"]
        self.dim = int(out["dim"])
        self.kind = self.model.kind
        self.sha256 = self.model.sha256
        self.name = self.model.name
        self.preprocessing = None            # in the model's own metadata (OnnxModel.meta)

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "dim": int(self.dim), "sha256": self.sha256,
                "precision": self.model.export_precision}

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """One image (BGR uint8 for global-rgb, HxW metres with 0 = invalid for global-depth)."""
        if self.kind == "global-depth":
            img = np.asarray(image)
            if img.ndim != 2 or not np.issubdtype(img.dtype, np.floating):
                raise ModelError(f"{self.model.path}: a depth model needs an HxW float depth image in "
                                 f"metres, got {img.dtype} {img.shape}")
        x, _ = prepare(image, self.model.meta)
        d = self.model.run(x)[self.out_name][0].astype(np.float32).reshape(-1)
        if d.shape[0] != self.dim:
            raise ModelError(f"{self.model.path}: descriptor has {d.shape[0]} values, metadata says {self.dim}")
        return d / max(float(np.linalg.norm(d)), 1e-12)
