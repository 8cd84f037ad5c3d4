"""The public API (rgbd_reloc.runtime.__all__) on the embedded demo scene: needs nothing beside the project."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import rgbd_reloc.runtime as rt
from tolerances import SUCCESS_DEG, SUCCESS_M

API = ["DeviceError", "FrameError", "FrameWriter", "InputError", "Intrinsics", "LocalizationResult", "Localizer",
       "LocalizerConfig", "MapError", "MismatchError", "ModelError", "PoseConfig", "RelocError", "build_map",
       "load_map", "open_frames", "pose_preset"]


def test_the_public_api_is_this_list():
    assert rt.__all__ == API
    for name in API:
        assert getattr(rt, name).__name__ == name
    assert all(issubclass(getattr(rt, n), rt.RelocError) for n in API if n.endswith("Error"))
    assert issubclass(rt.RelocError, ValueError)          # code written against ValueError keeps working
    with pytest.raises(AttributeError):
        rt.localize_everything


def test_importing_the_package_stays_light():
    """``import rgbd_reloc.runtime`` loads no inference runtime; the API's names load on first use."""
    code = ("import sys, rgbd_reloc.runtime as rt\n"
            "assert 'onnxruntime' not in sys.modules and 'cv2' not in sys.modules, sorted(sys.modules)\n"
            "rt.Localizer\n"
            "assert 'onnxruntime' in sys.modules\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def demo_map(tmp_path_factory):
    from rgbd_reloc.runtime.io.demo import demo_dir
    root = demo_dir()
    out = tmp_path_factory.mktemp("api") / "demo.map"
    rt.build_map(root / "map", out, features="xfeat", global_desc="hybrid")
    return out, rt.open_frames(root / "query")


def test_demo_scene_through_the_public_api(demo_map):
    path, queries = demo_map
    rmap = rt.load_map(path)
    assert len(rmap) == 40 and rmap.header["features"]["backend"] == "xfeat"
    conf = rt.LocalizerConfig(alpha="auto", topk=3)
    loc = rt.Localizer.from_map(path, conf)
    assert loc.config is conf or loc.config.topk == 3
    ok = 0
    for fr in queries:
        color, depth = fr.rgbd()
        res = loc.localize(color, depth, fr.intrinsics)
        assert isinstance(res, rt.LocalizationResult)
        if res.ok:
            from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
            ok += translation_error(res.pose, fr.pose) < SUCCESS_M and rotation_error_deg(res.pose, fr.pose) < SUCCESS_DEG
    assert ok >= 0.9 * len(queries), f"{ok} of {len(queries)}"
    loc.close()


def test_the_baseline_preset_through_the_config(demo_map):
    path, queries = demo_map
    loc = rt.Localizer.from_map(path, alpha="auto", pose=rt.pose_preset("baseline"))
    assert loc.config.pose_name == "baseline" and loc.pose_config.gate == "inliers"
    fr = queries[0]
    assert loc.localize(*fr.rgbd(), fr.intrinsics).method in ("kabsch", "pnp")
    loc.close()


def test_bad_input_is_one_reloc_error(demo_map):
    path, queries = demo_map
    loc = rt.Localizer.from_map(path)
    fr = queries[0]
    color, depth = fr.rgbd()
    with pytest.raises(rt.InputError, match="HxWx3 uint8"):
        loc.localize(color[..., 0], depth, fr.intrinsics)
    with pytest.raises(rt.InputError, match="depth must be HxW"):
        loc.localize(color, depth[:10], fr.intrinsics)
    wide = rt.Intrinsics(fr.intrinsics.width, fr.intrinsics.height, 10.0, 10.0, 160.0, 120.0)
    with pytest.raises(rt.InputError, match="intrinsics refused"):
        loc.localize(color, depth, wide)
    with pytest.raises(rt.MismatchError, match="features"):
        rt.Localizer.from_map(path, features="orb")
    with pytest.raises(rt.MapError):
        rt.load_map(path.parent / "no.map")
    loc.close()


@pytest.mark.parametrize("field, value, match", [("alpha", 1.5, "alpha"), ("topk", 0, "topk"),
                                                  ("engine", "tensorrt", "engine"), ("precision", "int4", "precision"),
                                                  ("features", "surf", "feature backend"),
                                                  ("diversity", (-1.0, 10.0), "diversity")])
def test_a_config_refuses_a_wrong_value(field, value, match):
    with pytest.raises(rt.InputError, match=match):
        rt.LocalizerConfig(**{field: value})


def test_config_updates_and_preset_names():
    c = rt.LocalizerConfig()
    assert c.alpha == "auto" and c.pose_name == "default"
    b = c.updated(pose="baseline", refine="icp", alpha="0.25")
    assert b.alpha == 0.25 and b.pose.refine == "icp" and b.pose_name == "baseline"
    assert c.updated(refine="none").pose.refine == ""
    with pytest.raises(TypeError, match="no field"):
        c.updated(topK=3)
    custom = c.updated(pose=rt.PoseConfig(threshold=0.07))
    assert custom.pose_name == "custom"
    assert np.isclose(custom.pose.threshold, 0.07)
