"""The global RGB descriptor from the local features' own network pass (``global shared``).

The shipped global-rgb branch is NetVLAD on XFeat's frozen trunk, and NetVLAD L2-normalises its
input over channels first: that is XFeat's ``descriptors`` output. So the head alone
(``models/global-rgb-head.onnx``, ``reloc-export global-head``) run on the descriptor map the local
pass made gives the global descriptor without a second network over the same pixels. It sees the
image at the map's local-feature resolution and aspect (the global-rgb model alone: 224x224), so a
map records which of the two made its descriptors (``header.global.type``) and its queries use the
same.
"""
from __future__ import annotations

import numpy as np

from ..core.errors import ModelError
from ..inference.onnx_model import OnnxModel, default_model_path


class SharedGlobalRGB:
    """``SharedGlobalRGB(extractor)``: ``from_dense(outputs)`` on the outputs of
    ``extractor.dense(image)``, or ``(image)`` for both passes (the map's build, the warm-up)."""

    kind = "global-rgb"
    preprocessing = None                 # in the head's and the local model's metadata

    def __init__(self, extractor, path=None, threads: int | None = None, engine: str = "onnxruntime"):
        self.model = OnnxModel(path or default_model_path("global-rgb-head"), threads=threads, backend=engine)
        if self.model.kind != "global-rgb-head":
            raise ModelError(f"{self.model.path}: a {self.model.kind} model, not a global-rgb head")
        of = self.model.meta["input"].get("of", {})
        if getattr(extractor, "name", None) != of.get("model") or not hasattr(extractor, "dense"):
            raise ModelError(f"{self.model.path}: the head reads the descriptors of {of.get('model')!r}; the "
                             f"local features are {getattr(extractor, 'name', None)!r} (build the map with "
                             "--global hybrid)")
        self.extractor = extractor
        self.out_name = self.model.meta["outputs"]["descriptor"]["name"]
        self.dim = int(self.model.meta["outputs"]["descriptor"]["dim"])
        self.name, self.sha256 = self.model.name, self.model.sha256

    def describe(self) -> dict:
        return {"name": self.name, "kind": self.kind, "dim": self.dim, "sha256": self.sha256,
                "precision": self.model.export_precision, "input": "the local features' descriptor map",
                "max_side": getattr(self.extractor, "max_side", None)}

    def from_dense(self, outputs: dict) -> np.ndarray:
        desc = np.asarray(outputs[self.extractor.out_desc], np.float32)
        d = self.model.run(desc)[self.out_name][0].astype(np.float32).reshape(-1)
        if d.shape[0] != self.dim:
            raise ModelError(f"{self.model.path}: descriptor has {d.shape[0]} values, metadata says {self.dim}")
        return d / max(float(np.linalg.norm(d)), 1e-12)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        outputs, _ = self.extractor.dense(image)
        return self.from_dense(outputs)
