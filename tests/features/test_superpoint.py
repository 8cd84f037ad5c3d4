"""SuperPoint: both public checkpoint layouts load strictly through the key/shape mapping.

The real weights are not on this machine, so each layout's checkpoint is made by a reference
module written here in that layout's own structure (Magic Leap: flat conv1a..convDb with ReLU;
SuperPoint open: nn.Sequential VGG blocks conv -> ReLU -> BatchNorm), randomly initialised with a
seed; the loaded module must reproduce the reference module's outputs. Then the ONNX export of a
loaded module runs through the runtime's extractor on a real frame."""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest

torch = pytest.importorskip("torch")
from rgbd_reloc.export.superpoint import convert_state_dict, load_superpoint  # noqa: E402
from tolerances import PARITY_MAX_ABS, PARITY_MIN_COSINE, UNIT_NORM_ATOL
from torch import nn  # noqa: E402


class MagicLeapRef(nn.Module):
    """The layout of superpoint_v1.pth (SuperPointNet of the Magic Leap demo)."""

    def __init__(self):
        super().__init__()
        c1, c2, c3, c4, c5, d1 = 64, 64, 128, 128, 256, 256
        self.conv1a, self.conv1b = nn.Conv2d(1, c1, 3, padding=1), nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a, self.conv2b = nn.Conv2d(c1, c2, 3, padding=1), nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a, self.conv3b = nn.Conv2d(c2, c3, 3, padding=1), nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a, self.conv4b = nn.Conv2d(c3, c4, 3, padding=1), nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa, self.convPb = nn.Conv2d(c4, c5, 3, padding=1), nn.Conv2d(c5, 65, 1)
        self.convDa, self.convDb = nn.Conv2d(c4, c5, 3, padding=1), nn.Conv2d(c5, d1, 1)

    def forward(self, x):
        r, p = torch.relu, nn.functional.max_pool2d
        x = p(r(self.conv1b(r(self.conv1a(x)))), 2)
        x = p(r(self.conv2b(r(self.conv2a(x)))), 2)
        x = p(r(self.conv3b(r(self.conv3a(x)))), 2)
        x = r(self.conv4b(r(self.conv4a(x))))
        semi = self.convPb(r(self.convPa(x)))
        desc = self.convDb(r(self.convDa(x)))
        return semi, desc


def _vgg(cin, cout, k, relu=True):
    return nn.Sequential(OrderedDict([("conv", nn.Conv2d(cin, cout, k, padding=(k - 1) // 2)),
                                      ("activation", nn.ReLU() if relu else nn.Identity()),
                                      ("bn", nn.BatchNorm2d(cout, eps=1e-3))]))


class OpenRef(nn.Module):
    """The layout of the SuperPoint-open checkpoints (rpautrat/SuperPoint, glue-factory)."""

    def __init__(self):
        super().__init__()
        ch = [1, 64, 64, 128, 128]
        blocks = []
        for i in range(1, 5):
            layers = [_vgg(ch[i - 1], ch[i], 3), _vgg(ch[i], ch[i], 3)]
            if i < 4:
                layers.append(nn.MaxPool2d(2, 2))
            blocks.append(nn.Sequential(*layers))
        self.backbone = nn.Sequential(*blocks)
        self.detector = nn.Sequential(_vgg(128, 256, 3), _vgg(256, 65, 1, relu=False))
        self.descriptor = nn.Sequential(_vgg(128, 256, 3), _vgg(256, 256, 1, relu=False))

    def forward(self, x):
        f = self.backbone(x)
        return self.detector(f), self.descriptor(f)


def _randomize_bn(m, seed):
    g = torch.Generator().manual_seed(seed)
    for mod in m.modules():
        if isinstance(mod, nn.BatchNorm2d):
            mod.running_mean.copy_(torch.randn(mod.num_features, generator=g) * 0.1)
            mod.running_var.copy_(torch.rand(mod.num_features, generator=g) + 0.5)
            mod.weight.data.copy_(torch.rand(mod.num_features, generator=g) + 0.5)
            mod.bias.data.copy_(torch.randn(mod.num_features, generator=g) * 0.1)


def _expected(ref, x):
    from rgbd_reloc.export.xfeat import depth_to_space
    with torch.no_grad():
        semi, desc = ref(x)
    prob = depth_to_space(torch.softmax(semi, 1)[:, :64])
    return prob, nn.functional.normalize(desc, dim=1)


@pytest.mark.parametrize("ref_cls,layout", [(MagicLeapRef, "magicleap"), (OpenRef, "open")])
def test_layouts_load_and_match(ref_cls, layout, tmp_path):
    torch.manual_seed(3)
    ref = ref_cls().eval()
    _randomize_bn(ref, 4)
    torch.save(ref.state_dict(), tmp_path / f"{layout}.pth")
    net = load_superpoint(tmp_path / f"{layout}.pth")
    assert net.layout == layout
    x = torch.rand(2, 1, 64, 96, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        prob, desc = net(x)
    eprob, edesc = _expected(ref, x)
    assert prob.shape == (2, 1, 64, 96) and desc.shape == (2, 256, 8, 12)
    assert torch.allclose(prob, eprob, atol=1e-6) and torch.allclose(desc, edesc, atol=1e-6)


def test_bad_checkpoints(tmp_path):
    sd = MagicLeapRef().state_dict()
    bad = dict(sd)
    bad.pop("convDb.bias")
    with pytest.raises(ValueError, match="missing.*convDb.bias"):
        convert_state_dict(bad, source="x.pth")
    bad = dict(sd)
    bad["convPb.weight"] = torch.zeros(66, 256, 1, 1)
    with pytest.raises(ValueError, match="convPb.weight has shape"):
        convert_state_dict(bad, source="x.pth")
    with pytest.raises(ValueError, match="neither"):
        convert_state_dict({"foo": torch.zeros(1)}, source="x.pth")
    extra = dict(OpenRef().state_dict())
    extra["head.extra"] = torch.zeros(1)
    with pytest.raises(ValueError, match="unexpected.*head.extra"):
        convert_state_dict(extra)


def test_export_and_runtime_extractor(tmp_path, kitchen_dir):
    from rgbd_reloc.export.export_superpoint import export_superpoint
    from rgbd_reloc.export.parity import dense_parity
    from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
    from rgbd_reloc.runtime.io.frames import open_frames
    torch.manual_seed(0)
    ref = OpenRef().eval()
    _randomize_bn(ref, 1)
    torch.save(ref.state_dict(), tmp_path / "sp.pth")
    out = export_superpoint(tmp_path / "sp.pth", tmp_path / "sp.onnx")
    img = open_frames(kitchen_dir)[0].color()
    par = dense_parity(out, load_superpoint(tmp_path / "sp.pth"), [img[:240, :320]], "descriptors")
    assert max(par["max_abs_diff"].values()) <= PARITY_MAX_ABS and par["min_descriptor_cosine"] >= PARITY_MIN_COSINE
    ex = OnnxLocalExtractor(out, top_k=200, threshold=0.0)
    f = ex(img[:250, :330])          # net input 248 x 328 (multiples of 8)
    assert f.descriptors.shape[1] == 256 and 0 < len(f) <= 200
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1, atol=UNIT_NORM_ATOL)
    assert f.keypoints[:, 0].max() < 330 and f.keypoints[:, 1].max() < 250


def test_the_shipped_superpoint_builds_a_map_and_localizes(tmp_path):
    """--features superpoint end to end on the embedded demo scene: the project's own model
    (models/superpoint.onnx) builds the map and localizes the queries."""
    import rgbd_reloc.runtime as rt
    from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
    from rgbd_reloc.runtime.io.demo import demo_dir
    from tolerances import SUCCESS_DEG, SUCCESS_M
    root = demo_dir()
    path = rt.build_map(root / "map", tmp_path / "sp.map", features="superpoint", global_desc="hybrid")
    assert rt.load_map(path).header["features"]["backend"] == "superpoint"
    loc = rt.Localizer.from_map(path, alpha="auto")
    queries = rt.open_frames(root / "query")
    ok = wrong = 0
    for fr in queries:
        res = loc.localize(*fr.rgbd(), fr.intrinsics)
        if res.ok:
            good = translation_error(res.pose, fr.pose) < SUCCESS_M and rotation_error_deg(res.pose, fr.pose) < SUCCESS_DEG
            ok += good
            wrong += not good
    loc.close()
    assert ok >= 0.8 * len(queries) and wrong == 0, (ok, wrong, len(queries))
