"""XFeat: strict loading, ONNX export (metadata, checker, standard ops, dynamic size), torch /
onnxruntime parity on real frames through the runtime's preprocessing, the NumPy post-processing,
and a real kitchen pair whose relative pose RANSAC-Kabsch recovers from XFeat ONNX matches."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")

from rgbd_reloc.export.onnx_export import export_xfeat  # noqa: E402
from rgbd_reloc.export.parity import dense_parity, reference_input  # noqa: E402
from rgbd_reloc.export.xfeat import XFeatDense, depth_to_space, load_xfeat, space_to_depth  # noqa: E402
from rgbd_reloc.runtime.core import geometry as g  # noqa: E402
from rgbd_reloc.runtime.core.errors import ModelError
from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor, bilinear_sample, nms_peaks  # noqa: E402
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel  # noqa: E402
from rgbd_reloc.runtime.inference.preprocess import prepare_color  # noqa: E402
from rgbd_reloc.runtime.io.frames import open_frames  # noqa: E402
from tolerances import PARITY_MAX_ABS, PARITY_MIN_COSINE, SUCCESS_DEG, SUCCESS_M, UNIT_NORM_ATOL  # noqa: E402


@pytest.fixture(scope="session")
def xfeat_onnx(tmp_path_factory, xfeat_weights):
    return export_xfeat(xfeat_weights, tmp_path_factory.mktemp("xfeat") / "xfeat.onnx")


@pytest.fixture(scope="session")
def kitchen(kitchen_dir):
    return open_frames(kitchen_dir)


def test_strict_load_and_bad_checkpoints(xfeat_weights, tmp_path):
    net = load_xfeat(xfeat_weights)
    sd = torch.load(xfeat_weights, map_location="cpu", weights_only=True)
    assert set(net.state_dict()) == set(sd)
    bad = dict(sd)
    bad.pop("block1.0.layer.0.weight")
    torch.save(bad, tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="missing.pt.*does not match"):
        load_xfeat(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_xfeat(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_xfeat(tmp_path / "junk.pt")


def test_space_depth_roundtrip():
    x = torch.arange(2 * 64 * 24, dtype=torch.float32).reshape(2, 1, 48 // 2, 64)
    x = torch.randn(2, 1, 32, 48, generator=torch.Generator().manual_seed(0))
    s = space_to_depth(x)
    assert s.shape == (2, 64, 4, 6)
    # channel dy*8+dx of cell (i, j) is pixel (8i+dy, 8j+dx)
    assert s[1, 3 * 8 + 5, 2, 4] == x[1, 0, 8 * 2 + 3, 8 * 4 + 5]
    assert torch.equal(depth_to_space(s), x)


def test_export_metadata_and_ops(xfeat_onnx, xfeat_weights):
    m = onnx.load(str(xfeat_onnx))
    onnx.checker.check_model(m, full_check=True)
    assert {n.domain for n in m.graph.node} <= {"", "ai.onnx"}
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) == 18
    props = {p.key: p.value for p in m.metadata_props}
    assert props["rgbd_reloc.kind"] == "local"
    model = OnnxModel(xfeat_onnx)
    assert model.meta["size_rule"] == {"mode": "multiple", "of": 32}
    assert model.meta["export"]["opset"] == 18 and model.meta["export"]["precision"] == "fp32"
    from rgbd_reloc.export.xfeat import sha256_file
    assert model.meta["source_sha256"] == sha256_file(xfeat_weights)
    # dynamic H and W: two sizes through the same file
    for h, w in [(480, 640), (224, 320)]:
        out = model.run(np.zeros((1, 3, h, w), np.float32) + 0.5)
        assert out["keypoint_prob"].shape == (1, 1, h, w)
        assert out["descriptors"].shape == (1, 64, h // 8, w // 8)


def test_parity_real_frames(xfeat_onnx, xfeat_weights, kitchen):
    imgs = [kitchen[i].color() for i in (0, 250, 500, 750)]
    # a resized (non-multiple-of-32) image exercises the size rule on both sides
    import cv2
    imgs.append(cv2.resize(imgs[0], (500, 370)))
    par = dense_parity(xfeat_onnx, XFeatDense(load_xfeat(xfeat_weights)), imgs, "descriptors")
    assert max(par["max_abs_diff"].values()) <= PARITY_MAX_ABS, par
    assert par["min_descriptor_cosine"] >= PARITY_MIN_COSINE, par


def test_export_side_uses_runtime_preprocessing(xfeat_onnx, kitchen):
    meta = OnnxModel(xfeat_onnx).meta
    img = kitchen[0].color()
    x_rt, rs = prepare_color(img, meta)
    assert np.array_equal(reference_input(img, meta).numpy(), x_rt)
    # RGB order and 1/255 scaling, as the metadata says
    assert np.allclose(x_rt[0, 0], img[:, :, 2] / 255.0, atol=1e-6)
    assert (rs.net_w, rs.net_h) == (640, 480)


def test_postprocessing_units():
    heat = np.zeros((40, 50), np.float32)
    heat[10, 20] = 0.9
    heat[10, 21] = 0.5   # suppressed neighbour
    heat[30, 40] = 0.3
    heat[5, 5] = 0.01    # below threshold
    xy = nms_peaks(heat, 2, 0.05)
    assert sorted(map(tuple, xy.tolist())) == [(20, 10), (40, 30)]
    fmap = np.stack([np.tile(np.arange(6, dtype=np.float32), (4, 1)),
                     np.tile(np.arange(4, dtype=np.float32)[:, None], (1, 6))])
    s = bilinear_sample(fmap, np.array([[2.25, 1.5], [0.0, 0.0], [5.0, 3.0], [9.0, -3.0]], np.float32))
    assert np.allclose(s, [[2.25, 1.5], [0, 0], [5, 3], [5, 0]])


def test_extractor_keypoints_in_original_pixels(xfeat_onnx, kitchen):
    import cv2
    ex = OnnxLocalExtractor(xfeat_onnx, top_k=1024, threads=2)
    img = kitchen[0].color()
    f = ex(img)
    assert len(f) == 1024 and f.descriptors.shape == (1024, 64) and f.descriptors.dtype == np.float32
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=UNIT_NORM_ATOL)
    assert np.all(np.diff(f.scores) <= 0)
    # the same image at 660x495: the network sees it resized back to 640x480 (size rule: floor
    # to multiples of 32), and the keypoints must come back in 660x495 pixels
    big = cv2.resize(img, (660, 495), interpolation=cv2.INTER_LINEAR)
    fb = ex(big)
    s = np.array([660 / 640, 495 / 480], np.float32)
    expected = (f.keypoints + 0.5) * s - 0.5
    d = np.linalg.norm(fb.keypoints[:, None] - expected[None], axis=2).min(1)
    assert np.median(d) < 0.75, np.median(d)
    assert fb.keypoints[:, 0].max() > 645 and fb.keypoints[:, 1].max() > 482

def _mutual_nn(a, b):
    s = a.descriptors @ b.descriptors.T
    i, j = s.argmax(1), s.argmax(0)
    ok = j[i] == np.arange(len(i))
    return np.stack([np.nonzero(ok)[0], i[ok]], 1)


@pytest.mark.parametrize("i0", [0, 600])
def test_real_pair_relative_pose(xfeat_onnx, kitchen, i0):
    ex = OnnxLocalExtractor(xfeat_onnx, threads=2)
    f0, f1 = kitchen[i0], kitchen[i0 + 10]
    a, b = ex(f0.color()), ex(f1.color())
    m = _mutual_nn(a, b)
    P, v0 = g.lift_keypoints(a.keypoints[m[:, 0]], f0.depth(), kitchen.intrinsics)
    Q, v1 = g.lift_keypoints(b.keypoints[m[:, 1]], f1.depth(), kitchen.intrinsics)
    v = v0 & v1
    assert v.sum() > 500
    r = g.ransac_kabsch(P[v], Q[v], threshold=0.03, seed=0)
    gt = g.inv_se3(f1.pose) @ f0.pose            # camera 0 -> camera 1
    assert r.num_inliers > 0.5 * v.sum()
    assert g.translation_error(r.T, gt) < SUCCESS_M
    assert g.rotation_error_deg(r.T, gt) < SUCCESS_DEG


def test_bad_model_files(tmp_path, xfeat_onnx):
    (tmp_path / "junk.onnx").write_bytes(b"\x00garbage")
    with pytest.raises(ModelError, match="junk.onnx"):
        OnnxModel(tmp_path / "junk.onnx")
    m = onnx.load(str(xfeat_onnx))
    del m.metadata_props[:]
    onnx.save(m, str(tmp_path / "bare.onnx"))
    with pytest.raises(ModelError, match="bare.onnx.*not an rgbd-reloc model"):
        OnnxModel(tmp_path / "bare.onnx")
    with pytest.raises(FileNotFoundError, match="absent.onnx"):
        OnnxModel(tmp_path / "absent.onnx")


def test_runtime_runs_without_torch(xfeat_onnx, kitchen_dir):
    """The runtime's ONNX loaders import and run in a process where importing torch fails."""
    code = f"""
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == 'torch' or name.startswith('torch.'):
            raise ImportError('torch is blocked in this test')
sys.meta_path.insert(0, _Block())
import rgbd_reloc.runtime.features.local_onnx, rgbd_reloc.runtime.features.global_onnx, rgbd_reloc.runtime.inference.preprocess
from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
from rgbd_reloc.runtime.io.frames import open_frames
f = OnnxLocalExtractor({str(xfeat_onnx)!r}, top_k=100)(open_frames({str(kitchen_dir)!r})[0].color())
assert len(f) == 100
assert not any(m == 'torch' or m.startswith('torch.') for m in sys.modules)
print('ok')
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr
