"""Global branch: NetVLAD against a direct NumPy evaluation of its definition, k-means, PCA
whitening, ResNet-18 in torchvision's layout (and its 1-channel depth form), the depth input
rule, pose mining, and ONNX export parity of both branches through the runtime."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rgbd_reloc.export.global_net import GlobalNet, make_conf, model_metadata  # noqa: E402
from rgbd_reloc.export.mining import hardest, mine_pairs, mining_thresholds  # noqa: E402
from rgbd_reloc.export.netvlad import NetVLAD, Whitening, kmeans  # noqa: E402
from rgbd_reloc.export.resnet import ResNet18, load_imagenet  # noqa: E402
from rgbd_reloc.runtime.core import geometry as g  # noqa: E402
from rgbd_reloc.runtime.inference.preprocess import depth_to_unit, prepare_depth  # noqa: E402
from tolerances import PARITY_MAX_ABS, PARITY_MIN_COSINE


def test_netvlad_matches_definition():
    torch.manual_seed(0)
    nv = NetVLAD(8, clusters=4)
    x = torch.randn(2, 8, 3, 5)
    with torch.no_grad():
        got = nv(x).numpy()
    W = nv.assign.weight.detach().numpy()[:, :, 0, 0]
    b = nv.assign.bias.detach().numpy()
    C = nv.centroids.detach().numpy()
    for i in range(2):
        f = x[i].numpy().reshape(8, -1).T
        f = f / np.linalg.norm(f, axis=1, keepdims=True)
        logits = f @ W.T + b
        a = np.exp(logits - logits.max(1, keepdims=True))
        a /= a.sum(1, keepdims=True)
        V = np.stack([(a[:, k:k + 1] * (f - C[k])).sum(0) for k in range(4)])
        V /= np.linalg.norm(V, axis=1, keepdims=True)
        v = V.reshape(-1) / np.linalg.norm(V.reshape(-1))
        assert np.allclose(got[i], v, atol=1e-5)
    # intra-normalised: each cluster block has norm 1/sqrt(K)
    assert np.allclose(np.linalg.norm(got.reshape(2, 4, 8), axis=2), 0.5, atol=1e-5)


def test_kmeans_and_init():
    rng = np.random.default_rng(0)
    centres = np.eye(6, dtype=np.float32) * 3
    x = np.concatenate([c + 0.05 * rng.standard_normal((50, 6)).astype(np.float32) for c in centres])
    c1, c2 = kmeans(x, 6, seed=1), kmeans(x, 6, seed=1)
    assert torch.equal(c1, c2)
    d = torch.cdist(torch.from_numpy(centres), c1)
    assert float(d.min(1).values.max()) < 0.05
    nv = NetVLAD(6, clusters=6)
    nv.init_from_centroids(c1, torch.from_numpy(x))
    with torch.no_grad():
        a = torch.softmax(nv.assign(torch.nn.functional.normalize(torch.from_numpy(centres), dim=1)[:, :, None, None]), 1)
    # each centre is assigned to its own cluster with most of the weight
    assert float(a[:, :, 0, 0].max(1).values.min()) > 0.9


def test_whitening():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.standard_normal((300, 20)) @ rng.standard_normal((20, 20))).float()
    w = Whitening(20, 8)
    w.init_pca(x)
    with torch.no_grad():
        y = w.fc(x).numpy()
    cov = np.cov(y.T)
    assert np.allclose(cov, np.eye(8), atol=0.05)
    assert np.allclose(np.linalg.norm(w(x).detach().numpy(), axis=1), 1, atol=1e-5)
    with pytest.raises(ValueError, match="needs more than"):
        Whitening(20, 8).init_pca(x[:8])


# torchvision.models.resnet18().state_dict(): 122 entries; a few names and shapes of that layout
TORCHVISION_KEYS = {
    "conv1.weight": (64, 3, 7, 7), "bn1.running_var": (64,), "layer1.0.conv1.weight": (64, 64, 3, 3),
    "layer2.0.downsample.0.weight": (128, 64, 1, 1), "layer2.0.downsample.1.num_batches_tracked": (),
    "layer3.1.bn2.bias": (256,), "layer4.1.conv2.weight": (512, 512, 3, 3), "fc.weight": (1000, 512),
    "fc.bias": (1000,),
}


def test_resnet18_torchvision_layout_and_depth_conv():
    full = ResNet18(with_fc=True)
    sd = full.state_dict()
    assert len(sd) == 122
    for k, s in TORCHVISION_KEYS.items():
        assert tuple(sd[k].shape) == s
    # an "ImageNet" checkpoint in that layout loads strictly into the 1-channel layer3 depth backbone
    torch.manual_seed(1)
    for m in full.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
    rgb = ResNet18(last_stage=3)
    load_imagenet(rgb, full.state_dict())
    dep = ResNet18(in_channels=1, last_stage=3)
    load_imagenet(dep, full.state_dict())
    assert dep.conv1.weight.shape == (64, 1, 7, 7)
    x = torch.rand(1, 1, 64, 64)
    with torch.no_grad():     # gray through summed filters == gray replicated through the RGB net
        assert torch.allclose(dep.eval()(x), rgb.eval()(x.repeat(1, 3, 1, 1)), atol=1e-5)
    bad = dict(full.state_dict())
    bad.pop("layer1.0.bn1.weight")
    with pytest.raises(ValueError, match="mine.pth.*torchvision"):
        load_imagenet(ResNet18(), bad, "mine.pth")


def test_depth_rule():
    rule = {"rule": "inverse", "min_m": 0.5, "max_m": 5.0}
    z = np.array([[0.0, 0.25, 0.5], [1.0, 5.0, 9.0]], np.float32)
    v, valid = depth_to_unit(z, rule)
    assert np.allclose(v, [[0, 1, 1], [0.5, 0.1, 0.1]]) and valid.tolist() == [[False, True, True], [True] * 3]
    meta = {"input": {"channels": "depth"}, "size_rule": {"mode": "fixed", "height": 1, "width": 2},
            "depth": rule, "normalize": {"scale": 1.0, "mean": [0.0], "std": [1.0]}}
    d = np.zeros((2, 4), np.float32)
    d[:, 0] = 1.0            # left half: one valid column at 1 m; right half: all invalid
    x, _ = prepare_depth(d, meta)
    assert x.shape == (1, 1, 1, 2) and np.allclose(x[0, 0, 0], [0.5, 0.0])   # holes do not dilute


def _poses_line(n, spacing, yaw_step_deg=0.0):
    out = []
    for i in range(n):
        R = g.rotvec_to_R(np.array([0.0, np.radians(yaw_step_deg * i), 0.0]))
        out.append(g.se3(R, np.array([i * spacing, 0.0, 0.0])))
    return np.stack(out)


def test_mining_rule_scales_with_extent():
    room = mining_thresholds(_poses_line(30, 0.1))          # 2.9 m
    assert room["pos_m"] == pytest.approx(0.29) and room["neg_m"] == pytest.approx(1.45)
    big = mining_thresholds(_poses_line(30, 2.0))           # 58 m: the seed's radii
    assert big["pos_m"] == 0.5 and big["neg_m"] == 10.0
    P = _poses_line(30, 0.1, yaw_step_deg=40)
    pos, neg = mine_pairs(P, room)
    assert not pos[0, 1] and not neg[0, 2] and neg[0, 3]   # 0.1 m but 40 deg: not a positive; 120 deg: negative
    P = _poses_line(30, 0.1)
    pos, neg = mine_pairs(P, room)
    assert pos[0, 2] and not pos[0, 3] and not pos[0, 0] and neg[0, 15] and not neg[0, 14]
    d = np.random.default_rng(0).standard_normal((30, 4)).astype(np.float32)
    t = hardest(d, pos, neg, 10, rng=np.random.default_rng(0))
    a, p, ns = t[0]
    assert pos[a, p] and len(ns) == 10 and neg[a, ns].all()
    dist = np.linalg.norm(d - d[a], axis=1)
    assert dist[ns].max() <= np.sort(dist[neg[a]])[9] + 1e-6     # the ten nearest negatives


@pytest.fixture(scope="module")
def exported(tmp_path_factory, xfeat_weights):
    from rgbd_reloc.export.export_global import export_global
    from rgbd_reloc.export.train import save_checkpoint
    d = tmp_path_factory.mktemp("global")
    out = {}
    for name, conf in [("rgb", make_conf("rgb")), ("depth", make_conf("depth", height=96, width=128))]:
        torch.manual_seed(0)
        net = GlobalNet(conf, xfeat_weights=xfeat_weights if name == "rgb" else None).eval()
        save_checkpoint(d / f"{name}.pt", net, conf)
        out[name] = (export_global(d / f"{name}.pt", d / f"{name}.onnx"), net)
    return out


def test_global_export_parity(exported, kitchen_dir):
    from rgbd_reloc.export.parity import dense_parity
    from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor
    from rgbd_reloc.runtime.io.frames import open_frames
    src = open_frames(kitchen_dir)
    frames = [src[i] for i in (0, 400, 800)]
    for name, imgs in [("rgb", [f.color() for f in frames]), ("depth", [f.depth() for f in frames])]:
        path, net = exported[name]
        par = dense_parity(path, net, imgs, "descriptor")
        assert par["max_abs_diff"]["descriptor"] <= PARITY_MAX_ABS and par["min_descriptor_cosine"] >= PARITY_MIN_COSINE, par
        gd = OnnxGlobalDescriptor(path)
        assert gd.kind == f"global-{name}" and gd.dim == net.out_dim
        v = gd(imgs[0])
        assert v.shape == (gd.dim,) and abs(np.linalg.norm(v) - 1) < 1e-5
    gd = OnnxGlobalDescriptor(exported["depth"][0])
    meta = gd.model.meta
    assert meta["depth"]["rule"] == "inverse" and meta["input"]["channels"] == "depth"
    with pytest.raises(ValueError, match="depth image in metres"):
        gd(frames[0].color())
    assert model_metadata(make_conf("depth"))["kind"] == "global-depth"


def test_recall_definition():
    from rgbd_reloc.export.evaluate import correct_matrix, recall_at
    q = np.stack([np.eye(4)] * 2)
    m = np.stack([np.eye(4)] * 3)
    m[0, 0, 3] = 0.25                                        # 25 cm away: correct
    m[1, :3, :3] = g.rotvec_to_R(np.array([0, np.radians(35), 0]))   # 35 deg: wrong
    m[2, 0, 3] = 0.35                                        # 35 cm: wrong
    c = correct_matrix(q, m)
    assert c.tolist() == [[True, False, False]] * 2
    dist = np.array([[0.1, 0.2, 0.3], [0.3, 0.2, 0.1]])
    assert recall_at(dist, c, ks=(1, 3)) == {"r@1": 50.0, "r@3": 100.0}
