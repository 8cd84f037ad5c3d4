"""The map folder: built from real kitchen frames, read back exactly, refused when it does not fit."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from rgbd_reloc.runtime.cli.map import main as map_main
from rgbd_reloc.runtime.core.errors import MapError, MismatchError
from rgbd_reloc.runtime.core.geometry import inv_se3, project, transform, translation_error
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.map.format import load_map, small_depth
from rgbd_reloc.runtime.mapping.build import build_map, select_keyframes
from tolerances import SUCCESS_M, UNIT_NORM_ATOL


@pytest.fixture(scope="module")
def small_map(kitchen_dir, tmp_path_factory):
    frames = open_frames(kitchen_dir).with_indices(range(0, 60, 5))
    out = tmp_path_factory.mktemp("map") / "k.map"
    build_map(frames, out, features="orb", max_features=500, calib_frames=6)
    return frames, out


def test_round_trip_keeps_poses_points_and_depth(small_map):
    frames, path = small_map
    m = load_map(path)
    assert len(m) == len(frames)
    assert [str(n) for n in m.names] == [f.name for f in frames]
    np.testing.assert_allclose(np.asarray(m.T_wc), np.stack([f.pose for f in frames]), atol=1e-12)
    assert m.header["features"]["backend"] == "orb" and m.header["features"]["binary"]
    assert m.header["intrinsics"] == frames.intrinsics.to_dict()
    # L2-normalised global descriptors, one row per keyframe.
    np.testing.assert_allclose(np.linalg.norm(m.global_rgb, axis=1), 1.0, atol=UNIT_NORM_ATOL)
    np.testing.assert_allclose(np.linalg.norm(m.global_depth, axis=1), 1.0, atol=UNIT_NORM_ATOL)
    # World points project back onto their keypoints in their own keyframe.
    k = 3
    f = m.features(k)
    pts, valid = m.points(k)
    assert valid.mean() > 0.5
    cam = transform(inv_se3(np.asarray(m.T_wc[k])), pts[valid].astype(np.float64))
    err = np.linalg.norm(project(cam, m.intrinsics) - f.keypoints[valid], axis=1)
    assert np.percentile(err, 99) < 0.01
    # The small depth image is the block mean of the frame's depth, in millimetres.
    d = frames[k].depth()
    ref = small_depth(d)
    np.testing.assert_allclose(m.depth_m(k), ref, atol=6e-4)
    assert 0.5 < (m.depth_m(k) > 0).mean() <= (d > 0).mean() + 0.05
    cal = m.header["fusion"]["auto"]
    assert cal and len(cal["alpha"]) == len(cal["log_contrast"]) and all(0 <= a <= 1 for a in cal["alpha"])


def test_map_is_plain_npy_without_pickles(small_map):
    _, path = small_map
    for f in path.glob("*.npy"):
        arr = np.load(f, allow_pickle=False)
        assert arr.dtype != object, f.name


def test_refuses_map_built_with_other_models(small_map, tmp_path):
    _, path = small_map
    other = tmp_path / "other.map"
    shutil.copytree(path, other)
    h = json.loads((other / "header.json").read_text())
    h["global"]["rgb"]["sha256"] = "0" * 64
    (other / "header.json").write_text(json.dumps(h))
    with pytest.raises(MismatchError, match="other models"):
        Localizer.from_map(other)
    with pytest.raises(MismatchError, match="orb"):
        Localizer.from_map(path, features="sift")


def test_refuses_malformed_maps(small_map, tmp_path):
    _, path = small_map
    bad = tmp_path / "bad.map"
    shutil.copytree(path, bad)
    (bad / "points_w.npy").unlink()
    with pytest.raises(MapError, match="points_w.npy"):
        load_map(bad)
    shutil.rmtree(bad)
    shutil.copytree(path, bad)
    np.save(bad / "T_wc.npy", np.zeros((2, 4, 4)))
    with pytest.raises(MapError, match="T_wc.npy"):
        load_map(bad)
    h = json.loads((bad / "header.json").read_text())
    h["format"] = "rgbd-reloc-map/99"
    (bad / "header.json").write_text(json.dumps(h))
    with pytest.raises(MapError, match="format"):
        load_map(bad)
    with pytest.raises(MapError, match="not a map folder"):
        load_map(tmp_path / "nothing")


def test_refuses_frames_without_poses(kitchen_dir, tmp_path):
    src = open_frames(kitchen_dir)
    with FrameWriter(tmp_path / "nopose", src.intrinsics) as w:
        for f in src[:3]:
            w.add(f.color(), f.depth(), f.timestamp, None)
    with pytest.raises(ValueError, match="no frame has a pose"):
        build_map(tmp_path / "nopose", tmp_path / "m", features="orb")
    assert map_main(["build", str(tmp_path / "nopose"), "--out", str(tmp_path / "m"), "--features", "orb"]) == 2


def test_keyframe_selection_by_motion(kitchen_dir):
    poses = [f.pose for f in open_frames(kitchen_dir)[:200]]
    keep = select_keyframes(poses, 0.10, 10.0)
    assert keep[0] == 0 and 3 <= len(keep) < 100
    assert select_keyframes(poses, None, None) == list(range(200))


def test_info_cli(small_map, capsys):
    _, path = small_map
    assert map_main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "keyframes       12" in out and "orb" in out and "auto alpha" in out


def test_save_follows_a_symbolic_link_even_a_dangling_one(small_map, tmp_path):
    """reloc-map build --out LINK writes the map where LINK points (it used to fail in os.replace)."""
    from rgbd_reloc.runtime.map.format import ARRAYS, save_map
    m = load_map(small_map[1])
    arrays = {a: np.asarray(getattr(m, a)) for a in ARRAYS}
    link = tmp_path / "link.map"
    link.symlink_to(tmp_path / "target.map")           # the target does not exist yet
    save_map(link, m.header, arrays)
    assert link.is_symlink() and (tmp_path / "target.map" / "header.json").is_file()
    again = load_map(link)
    assert np.array_equal(again.T_wc, m.T_wc) and len(again) == len(m)
    save_map(link, m.header, arrays)                     # and replaces a map behind a link
    assert link.is_symlink() and len(load_map(link)) == len(m)


def test_hybrid_global_pairs_the_netvlad_rgb_branch_with_the_depth_thumbnail(kitchen_dir, tmp_path):
    """The default global kind: NetVLAD (ONNX) for colour, the classical thumbnail for depth; recorded per branch."""
    from rgbd_reloc.runtime.features.factory import default_global
    assert default_global() == "hybrid"
    frames = open_frames(kitchen_dir).with_indices(range(0, 60, 5))
    out = build_map(frames, tmp_path / "h.map", features="orb", global_desc="hybrid", max_features=500,
                    calib_frames=6)
    h = load_map(out).header["global"]
    assert h["type"] == "hybrid"
    assert h["rgb"]["name"] == "netvlad-xfeat-rgb" and h["rgb"]["sha256"]
    assert h["depth"]["name"].startswith("thumbnail")
    m = load_map(out)
    assert m.global_rgb.shape == (12, 4096) and m.global_depth.shape[0] == 12
    loc = Localizer.from_map(out, alpha="auto", topk=3)
    q = open_frames(kitchen_dir)[17]
    res = loc.localize(q.color(), q.depth(), q.intrinsics)
    assert res.ok, res.reason
    assert translation_error(res.pose, q.pose) < SUCCESS_M
