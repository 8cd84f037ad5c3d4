"""Frame directories on the real shared data: readers, intrinsics and pose convention, converter, errors."""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.errors import FrameError
from rgbd_reloc.runtime.core.geometry import backproject_depth, inv_se3, transform
from rgbd_reloc.runtime.io.frames import FrameWriter, convert, open_frames


def depth_residual(fi, fj, use_poses=True):
    """Median |z_j(projected) - z_j(measured)| of frame i's depth warped into frame j (metres)."""
    di, dj = fi.depth(), fj.depth()
    intr = fi.intrinsics
    pts = backproject_depth(di, intr)[di > 0][::7]
    T = inv_se3(fj.pose) @ fi.pose if use_poses else np.eye(4)
    p = transform(T, pts)
    p = p[p[:, 2] > 0.1]
    u = np.round(intr.fx * p[:, 0] / p[:, 2] + intr.cx).astype(int)
    v = np.round(intr.fy * p[:, 1] / p[:, 2] + intr.cy).astype(int)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    z_meas = dj[v[inside], u[inside]]
    ok = z_meas > 0
    return float(np.median(np.abs(p[inside][ok, 2] - z_meas[ok]))), int(ok.sum())


def test_kitchen_reader_warps_depth_with_ground_truth(kitchen_dir):
    src = open_frames(kitchen_dir)
    assert src.layout == "7scenes" and len(src) == 1000
    assert src.intrinsics == Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)
    with_gt, without = [], []
    for i in range(0, 980, 60):           # 17 pairs along the whole sequence
        fi, fj = src[i], src[i + 20]
        r, n = depth_residual(fi, fj)
        assert n > 10000
        with_gt.append(r)
        without.append(depth_residual(fi, fj, use_poses=False)[0])
    assert max(with_gt) < 0.02, with_gt           # every pair under 2 cm with the ground truth
    assert np.median(without) > 0.05, without     # several cm without it
    assert all(a < b for a, b in zip(with_gt, without))
    d = src[0].depth()
    assert d.dtype == np.float32 and d.shape == (480, 640) and np.isfinite(d).all()
    assert 0.3 < np.median(d[d > 0]) < 4.0


def test_tum_reader_associates_interpolates_and_warps(tum_dir):
    src = open_frames(tum_dir)
    assert src.layout == "tum" and len(src) == 30
    assert src.intrinsics == Intrinsics(640, 480, 517.3, 516.5, 318.6, 255.3)
    assert all(f.pose is not None for f in src)
    # colour/depth association within 20 ms
    rows = [line.split() for line in (tum_dir / "depth.txt").read_text().splitlines() if line[:1].isdigit()]
    dts = np.array([float(r[0]) for r in rows])
    for f in src:
        assert np.min(np.abs(dts - f.timestamp)) <= 0.02
    worst = 0.0
    for i in range(0, 29, 4):
        with_gt, n = depth_residual(src[i], src[i + 1])
        worst = max(worst, with_gt)
        assert n > 5000
    assert worst < 0.02
    # fr1/rpy rotates fast: over five frames the poses matter a lot.
    with_gt, _ = depth_residual(src[0], src[5])
    without, _ = depth_residual(src[0], src[5], use_poses=False)
    assert with_gt < 0.02 and without > 3 * with_gt


def test_tum_convert_round_trip_is_exact(tum_dir, tmp_path):
    src = open_frames(tum_dir)
    out = convert(tum_dir, tmp_path / "native")
    assert out.layout == "native" and len(out) == len(src) and out.depth_scale == 5000
    for a, b in zip(src, out):
        assert np.array_equal(a.depth(), b.depth())
        assert np.array_equal(a.color(), b.color())
        assert abs(a.timestamp - b.timestamp) < 1e-6
        assert np.allclose(a.pose, b.pose, atol=1e-8)


def test_reloc_frames_cli_info_and_convert(kitchen_dir, tum_dir, tmp_path):
    exe = [sys.executable, "-m", "rgbd_reloc.runtime.cli.frames"]
    r = subprocess.run(exe + ["info", str(kitchen_dir)], capture_output=True, text=True, check=True)
    assert "frames        1000" in r.stdout and "fx=585 fy=585 cx=320 cy=240" in r.stdout
    assert "1000 of 1000 frames" in r.stdout
    r = subprocess.run(exe + ["info", str(tum_dir)], capture_output=True, text=True, check=True)
    assert "frames        30" in r.stdout and "fx=517.3 fy=516.5 cx=318.6 cy=255.3" in r.stdout
    r = subprocess.run(exe + ["convert", str(tum_dir), str(tmp_path / "n")], capture_output=True, text=True)
    assert r.returncode == 0 and "wrote 30 frames" in r.stdout
    r = subprocess.run(exe + ["info", str(tmp_path / "n")], capture_output=True, text=True, check=True)
    assert "layout        native" in r.stdout and "30 of 30 frames" in r.stdout
    r = subprocess.run(exe + ["info", str(tmp_path / "nothing")], capture_output=True, text=True)
    assert r.returncode == 2 and "not a directory" in r.stderr


def make_native(root, n=3, h=48, w=64):
    intr = Intrinsics(w, h, 50.0, 50.0, w / 2, h / 2)
    rng = np.random.default_rng(0)
    with FrameWriter(root, intr) as wr:
        for i in range(n):
            col = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            dep = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
            dep[0, 0] = 0.0
            wr.add(col, dep, timestamp=i * 0.1, pose=np.eye(4) if i != 1 else None)
    return intr


def test_native_writer_reader_round_trip_and_append(tmp_path):
    intr = make_native(tmp_path / "d")
    src = open_frames(tmp_path / "d")
    assert len(src) == 3 and src.intrinsics == intr
    assert [f.pose is not None for f in src] == [True, False, True]
    d = src[0].depth()
    assert d[0, 0] == 0 and abs(d[1, 1] - round(d[1, 1] * 1000) / 1000) < 1e-6
    with FrameWriter(tmp_path / "d", intr, append=True) as wr:
        assert wr.add(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), 0.3) == 3
    assert len(open_frames(tmp_path / "d")) == 4
    with pytest.raises(FileExistsError):
        FrameWriter(tmp_path / "d", intr)


def test_malformed_folders_name_the_file_and_line(tmp_path):
    make_native(tmp_path / "d")
    root = tmp_path / "d"
    # a broken frames.csv row
    lines = (root / "frames.csv").read_text().splitlines()
    (root / "frames.csv").write_text("\n".join(lines[:2] + ["x,0.1,color/000001.png,depth/000001.png"]) + "\n")
    with pytest.raises(FrameError, match=r"frames.csv:3"):
        open_frames(root)
    (root / "frames.csv").write_text("\n".join(lines) + "\n")
    # a broken pose line
    (root / "poses.txt").write_text("0.0 0 0 0 0 0 0 1\n0.2 0 0 zero 0 0 0 1\n")
    with pytest.raises(FrameError, match=r"poses.txt:2"):
        open_frames(root)
    (root / "poses.txt").unlink()
    # a corrupt PNG and a depth image of the wrong size
    (root / "depth" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(FrameError, match=r"000001.png: cannot decode"):
        open_frames(root)[1].depth()
    cv2.imwrite(str(root / "depth" / "000002.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(FrameError, match=r"000002.png: image is 10x10, intrinsics say 64x48"):
        open_frames(root)[2].depth()
    (root / "color" / "000000.png").unlink()
    with pytest.raises(FrameError, match=r"000000.png: colour image not found"):
        open_frames(root)[0].color()
    # bad JSON
    (root / "intrinsics.json").write_text('{"width": 64,\n "height": }')
    with pytest.raises(FrameError, match=r"intrinsics.json:2"):
        open_frames(root)
    with pytest.raises(FrameError, match="not a frame directory"):
        open_frames(tmp_path)


def test_tum_without_intrinsics_asks_for_camera(tum_dir, tmp_path):
    dst = tmp_path / "my_sequence"
    shutil.copytree(tum_dir, dst)
    with pytest.raises(FrameError, match="--tum-camera"):
        open_frames(dst)
    assert open_frames(dst, tum_camera="fr2").intrinsics.fx == pytest.approx(520.9)
    (dst / "intrinsics.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 500, "fy": 501,
                                                     "cx": 320, "cy": 240}))
    assert open_frames(dst).intrinsics.fy == 501


def test_kitchen_poses_are_proper_rotations(kitchen_dir):
    src = open_frames(kitchen_dir)
    for i in (0, 430, 999):
        R = src[i].pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        raw = np.loadtxt(kitchen_dir / f"frame-{i:06d}.pose.txt")
        assert np.allclose(raw[:3, 3], src[i].pose[:3, 3])
        assert np.abs(raw[:3, :3] - R).max() < 1e-3     # the stored matrix was only slightly off


def test_with_indices_selects_frames_by_index_in_the_given_order(kitchen_dir):
    src = open_frames(kitchen_dir)
    sub = src.with_indices([40, 0, 20])
    assert [f.index for f in sub] == [40, 0, 20] and len(sub) == 3
    assert sub.intrinsics == src.intrinsics and sub.layout == src.layout and sub.root == src.root
    np.testing.assert_array_equal(sub[1].depth(), src[0].depth())
    with pytest.raises(IndexError, match="no frames with index"):
        src.with_indices([0, 5000])


def test_rgbd_decodes_both_images_as_color_and_depth_do(kitchen_dir, tum_dir):
    """Frame.rgbd decodes colour in a worker beside the depth: the same arrays as color()/depth(),
    for 7-Scenes (65535 invalid) and TUM (depth/5000)."""
    for root in (kitchen_dir, tum_dir):
        fr = open_frames(root)[3]
        color, depth = fr.rgbd()
        assert np.array_equal(color, fr.color()) and np.array_equal(depth, fr.depth())
        assert depth.dtype == np.float32 and (depth >= 0).all() and (depth == 0).any()
