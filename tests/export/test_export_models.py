"""The models the runtime ships with: every file listed in models/manifest.json with its sha256,
source, licence and regenerating command; licences beside the weights; each loads through the
runtime and describes itself."""
from __future__ import annotations

import json

import numpy as np
import pytest
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, default_model_path, models_dir
from tolerances import PARITY_MAX_ABS, PARITY_MIN_COSINE

SHIPPED = [("local", "fp32"), ("local", "fp16"), ("local", "int8"),
           ("superpoint", "fp32"), ("superpoint", "fp16"), ("superpoint", "int8"),
           ("global-rgb", "fp32"), ("global-depth", "fp32")]


def test_manifest_matches_files():
    pytest.importorskip("torch")
    from rgbd_reloc.export.manifest import check_manifest
    assert check_manifest(models_dir()) == []
    man = json.loads((models_dir() / "manifest.json").read_text())
    for name, e in man["models"].items():
        for field in ("sha256", "source", "licence", "command", "kind"):
            assert e.get(field), (name, field)
    assert (models_dir() / "LICENSE.xfeat").read_text().startswith(" " * 33 + "Apache License")
    assert "XFeat" in (models_dir() / "NOTICE").read_text()
    sp = man["models"]["superpoint.onnx"]
    assert sp["licence"].startswith("Apache-2.0") and "reloc-train superpoint" in sp["source"]
    px = man["models"]["xfeat.onnx"]["parity_fp32_vs_torch"]
    assert max(px["max_abs_diff"].values()) <= PARITY_MAX_ABS and px["min_descriptor_cosine"] >= PARITY_MIN_COSINE


@pytest.mark.parametrize("kind,precision", SHIPPED)
def test_shipped_model_loads_and_describes_itself(kind, precision):
    m = OnnxModel(default_model_path(kind, precision), threads=1)
    assert m.kind == ("local" if kind == "superpoint" else kind)
    assert m.meta["export"]["precision"] == precision and m.meta["export"]["opset"] == 18
    assert len(m.meta["source_sha256"]) == 64
    if kind == "global-depth":
        assert m.meta["depth"]["rule"] in ("inverse", "clip")
    if kind == "superpoint":         # the project's own, trained through the three stages
        assert m.meta["name"] == "superpoint-rgbd-reloc-cpu" and m.meta["trained"]["stage"] == "superpoint"


def test_shipped_global_descriptors(kitchen_dir):
    from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor
    from rgbd_reloc.runtime.io.frames import open_frames
    f = open_frames(kitchen_dir)[0]
    for kind, img in [("global-rgb", f.color()), ("global-depth", f.depth())]:
        gd = OnnxGlobalDescriptor(kind=kind, threads=1)
        v = gd(img)
        assert v.shape == (gd.dim,) and v.dtype == np.float32 and abs(np.linalg.norm(v) - 1) < 1e-5
        assert gd.model.meta["training"]["epochs"] == 10
