"""Parity of an exported ONNX model against its torch module, on inputs made by the runtime's
own preprocessing (``rgbd_reloc.runtime.inference.preprocess``), so both sides see identical tensors."""
from __future__ import annotations

import numpy as np
import torch
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel
from rgbd_reloc.runtime.inference.preprocess import prepare


def reference_input(image: np.ndarray, meta: dict) -> torch.Tensor:
    """The torch input of ``image`` for the model described by ``meta`` (the runtime's preprocessing)."""
    x, _ = prepare(image, meta)
    return torch.from_numpy(x)


def channel_cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cosine between a and b along axis 1 (descriptor channels), per remaining position."""
    num = (a * b).sum(1)
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return num / np.maximum(den, 1e-12)


def dense_parity(onnx_path, module: torch.nn.Module, images, descriptor_output: str) -> dict:
    """Max |onnx - torch| per output over ``images`` and the minimum descriptor cosine."""
    model = OnnxModel(onnx_path)
    module = module.eval()
    worst = {n: 0.0 for n in model.output_names}
    min_cos = 1.0
    for img in images:
        x = reference_input(img, model.meta)
        got = model.run(x.numpy())
        with torch.inference_mode():
            ref = module(x)
        ref = ref if isinstance(ref, (tuple, list)) else (ref,)
        for n, r in zip(model.output_names, ref):
            worst[n] = max(worst[n], float(np.abs(got[n] - r.numpy()).max()))
        r = ref[model.output_names.index(descriptor_output)].numpy()
        min_cos = min(min_cos, float(channel_cosine(got[descriptor_output], r).min()))
    return {"max_abs_diff": {k: float(f"{v:.3g}") for k, v in worst.items()},
            "min_descriptor_cosine": float(f"{min_cos:.8f}"), "images": len(images)}
