"""fp16 and static int8 (QDQ, per-channel) variants: parity and accuracy against fp32 on real
kitchen data. Calibration frames come from the kitchen-hard map (shared/README.md), the map a user
would quantise on; queries and test pairs are never among them."""
from __future__ import annotations

import numpy as np
import onnx
import pytest

pytest.importorskip("torch")

from rgbd_reloc.export.bench import pair_pose  # noqa: E402
from rgbd_reloc.export.evaluate import correct_matrix, recall_at  # noqa: E402
from rgbd_reloc.export.quantize import to_fp16, to_int8  # noqa: E402
from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor  # noqa: E402
from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor  # noqa: E402
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, default_model_path  # noqa: E402
from rgbd_reloc.runtime.inference.preprocess import prepare_color  # noqa: E402
from rgbd_reloc.runtime.io.frames import open_frames  # noqa: E402

MAP = [i for i in range(1000) if (i // 100) % 2 == 0 and i % 2 == 0]      # kitchen-hard map
QUERIES = [i for i in range(1000) if (i // 100) % 2 == 1 and i % 5 == 0]  # kitchen-hard queries


@pytest.fixture(scope="module")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


@pytest.fixture(scope="module")
def xfeat_variants(tmp_path_factory, kitchen_dir):
    d = tmp_path_factory.mktemp("variants")
    src = default_model_path("local")
    return {"fp32": src, "fp16": to_fp16(src, d / "xfeat.fp16.onnx"),
            "int8": to_int8(src, d / "xfeat.int8.onnx", kitchen_dir, count=16, indices=MAP[::2])}


def test_variant_files(xfeat_variants):
    for prec in ("fp16", "int8"):
        m = OnnxModel(xfeat_variants[prec])
        assert m.meta["export"]["precision"] == prec and m.kind == "local"
        model = onnx.load(str(xfeat_variants[prec]))
        assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}
    ops = {n.op_type for n in onnx.load(str(xfeat_variants["int8"])).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops          # QDQ
    w = [n for n in onnx.load(str(xfeat_variants["int8"])).graph.initializer if n.name.endswith("_scale")]
    assert any(len(t.dims) == 1 and t.dims[0] > 1 for t in w)      # per-channel weight scales


def test_fp16_descriptor_cosine(xfeat_variants, kitchen):
    m32, m16 = OnnxModel(xfeat_variants["fp32"]), OnnxModel(xfeat_variants["fp16"])
    for i in (1, 501):
        x, _ = prepare_color(kitchen[i].color(), m32.meta)
        a, b = m32.run(x), m16.run(x)
        cos = (a["descriptors"] * b["descriptors"]).sum(1) / (
            np.linalg.norm(a["descriptors"], axis=1) * np.linalg.norm(b["descriptors"], axis=1))
        assert cos.min() >= 0.999
        assert np.abs(a["keypoint_prob"] - b["keypoint_prob"]).max() < 0.05


def _pair_inliers(ex, kitchen, i0):
    r = pair_pose(ex, kitchen, i0, 10)
    return r["inliers"], r["t_err_cm"] / 100.0, r["r_err_deg"]


@pytest.mark.parametrize("i0", [101, 611])     # pairs inside query stretches, not calibration frames
def test_int8_keeps_matching_inliers(xfeat_variants, kitchen, i0):
    n32, _, _ = _pair_inliers(OnnxLocalExtractor(xfeat_variants["fp32"], threads=2), kitchen, i0)
    n8, te, re = _pair_inliers(OnnxLocalExtractor(xfeat_variants["int8"], threads=2), kitchen, i0)
    assert n8 >= 0.9 * n32, (n8, n32)
    assert te < 0.05 and re < 5.0


@pytest.mark.parametrize("kind", ["global-rgb", "global-depth"])
def test_int8_global_recall(kind, kitchen, kitchen_dir, tmp_path):
    fp32 = default_model_path(kind)
    int8 = to_int8(fp32, tmp_path / f"{kind}.int8.onnx", kitchen_dir, count=32, indices=MAP)
    depth = kind == "global-depth"
    corr = correct_matrix(np.stack([kitchen[i].pose for i in QUERIES]), np.stack([kitchen[i].pose for i in MAP]))
    imgs_m = [kitchen[i].depth() if depth else kitchen[i].color() for i in MAP]
    imgs_q = [kitchen[i].depth() if depth else kitchen[i].color() for i in QUERIES]
    r = {}
    for name, path in [("fp32", fp32), ("int8", int8)]:
        gd = OnnxGlobalDescriptor(path, threads=2)
        M = np.stack([gd(im) for im in imgs_m])
        Q = np.stack([gd(im) for im in imgs_q])
        dist = np.sqrt(np.maximum(2 - 2 * Q @ M.T, 0))
        r[name] = recall_at(dist, corr)["r@1"]
    assert r["int8"] >= r["fp32"] - 2.0, r
