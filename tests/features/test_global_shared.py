"""``global shared``: the global-rgb branch's NetVLAD head on the descriptor map of XFeat's own pass,
one network pass per frame (runtime/features/global_shared.py, models/global-rgb-head.onnx)."""
from __future__ import annotations

import numpy as np
import pytest
from rgbd_reloc.runtime.core.errors import MismatchError, ModelError
from rgbd_reloc.runtime.features.factory import make_global_descriptors, make_local_extractor
from rgbd_reloc.runtime.features.global_onnx import OnnxGlobalDescriptor
from rgbd_reloc.runtime.features.global_shared import SharedGlobalRGB
from rgbd_reloc.runtime.inference.onnx_model import OnnxModel, default_model_path
from rgbd_reloc.runtime.inference.preprocess import prepare
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.map.format import load_map
from rgbd_reloc.runtime.mapping.build import build_map
from tolerances import PARITY_MIN_COSINE, SAME_POSE_ATOL, UNIT_NORM_ATOL, within_success


def test_the_head_on_xfeats_descriptors_is_the_global_rgb_network(kitchen_dir):
    """At the global model's own 224x224 input, XFeat's descriptors through the head are the
    global-rgb model's output: the head is that model's NetVLAD, read right."""
    glob = OnnxGlobalDescriptor(kind="global-rgb", threads=1)
    local = OnnxModel(default_model_path("xfeat"), threads=1)
    head = OnnxModel(default_model_path("global-rgb-head"), threads=1)
    assert head.kind == "global-rgb-head" and head.meta["input"]["of"]["model"] == "xfeat"
    assert head.meta["derived_from"]["sha256"] == glob.sha256
    src = open_frames(kitchen_dir)
    for i in (0, 300, 600, 900):
        img = src[i].color()
        x, _ = prepare(img, glob.model.meta)
        d = head.run(np.asarray(local.run(x)["descriptors"], np.float32))["descriptor"][0]
        assert abs(np.linalg.norm(d) - 1) < UNIT_NORM_ATOL
        assert float(d @ glob(img)) > PARITY_MIN_COSINE


def test_shared_reads_xfeat_only():
    with pytest.raises(ModelError, match="reads the descriptors of 'xfeat'"):
        make_global_descriptors("shared", extractor=make_local_extractor("superpoint", threads=1))
    with pytest.raises(ModelError, match="reads the descriptors of 'xfeat'"):
        make_global_descriptors("shared", extractor=make_local_extractor("orb"))


@pytest.fixture(scope="module")
def shared_map(kitchen_dir, tmp_path_factory):
    frames = open_frames(kitchen_dir).with_indices(range(0, 60, 5))
    return build_map(frames, tmp_path_factory.mktemp("shared") / "s.map", features="xfeat", global_desc="shared",
                     calib_frames=6)


def test_a_shared_map_holds_the_descriptors_of_its_own_local_pass(kitchen_dir, shared_map):
    m = load_map(shared_map)
    g = m.header["global"]
    assert g["type"] == "shared" and g["rgb"]["name"] == "netvlad-xfeat-rgb-head"
    assert g["rgb"]["max_side"] == m.header["features"]["max_side"]
    ext = make_local_extractor("xfeat", threads=1, max_side=m.header["features"]["max_side"])
    shared = SharedGlobalRGB(ext, threads=1)
    src = open_frames(kitchen_dir)
    # The same network on the same pixels, up to the engine's precision (bf16 on a CPU that has it,
    # where the map's build and this pass round differently): parity, not bit-equality.
    for k, idx in ((0, 0), (7, 35)):
        assert float(m.global_rgb[k] @ shared(src[idx].color())) > PARITY_MIN_COSINE
    # not the 224x224 network's descriptor: the map's resolution, the head's own vector
    assert float(m.global_rgb[0] @ OnnxGlobalDescriptor(kind="global-rgb", threads=1)(src[0].color())) < 0.999


def _counting(model):
    """``model.run`` counted (the real run, called through)."""
    calls = []
    run = model.run

    def counted(x):
        calls.append(1)
        return run(x)
    model.run = counted
    return calls


@pytest.mark.parametrize("parallel", [True, False])
def test_a_shared_map_localizes_with_one_network_pass_per_frame(kitchen_dir, shared_map, parallel):
    loc = Localizer.from_map(shared_map, alpha="auto", topk=3, parallel=parallel)
    assert loc.shared and loc.global_rgb.extractor is loc.extractor
    calls = _counting(loc.extractor.model)
    src = open_frames(kitchen_dir)
    poses = {}
    for i in (17, 33, 52):
        q = src[i]
        res = loc.localize_frame(q)
        assert res.ok, res.reason
        assert within_success(res.pose, q.pose)
        assert "global_rgb_wait" in res.timings or not parallel
        poses[i] = res.pose
    assert len(calls) == 3
    # a head over another resolution's pass than the localizer's features is refused
    other_side = make_local_extractor("xfeat", threads=1, max_side=320)
    with pytest.raises(MismatchError, match="another local extractor"):
        Localizer(loc.map, loc.extractor, SharedGlobalRGB(other_side, threads=1), loc.global_depth)
    # the same poses whichever way the stages run
    other = Localizer.from_map(shared_map, alpha="auto", topk=3, parallel=not parallel)
    for i, T in poses.items():
        assert np.allclose(other.localize_frame(src[i]).pose, T, atol=SAME_POSE_ATOL)
