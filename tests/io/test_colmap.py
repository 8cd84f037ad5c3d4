"""COLMAP models (text and binary) as pose sources: a model written from the demo scene in its own
frame and scale gives back the poses in metres, and builds a map."""
from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.cli.map import main as map_main
from rgbd_reloc.runtime.core.errors import InputError
from rgbd_reloc.runtime.core.geometry import inv_se3, quat_from_R, se3
from rgbd_reloc.runtime.io.colmap import colmap_frames, read_model
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.map.format import load_map

S = 0.37                                    # model units per metre
R0 = cv2.Rodrigues(np.array([0.2, -0.7, 0.4]))[0]
T0 = np.array([1.5, -0.3, 2.0])


def _model(src, every: int = 1):
    """(cameras, images, points) of a COLMAP model of ``src`` in the frame X' = S (R0 X + T0)."""
    intr = src.intrinsics
    rng = np.random.default_rng(0)
    images, points = [], {}
    pid = 1
    for k, fr in enumerate(src):
        if k % every:
            continue
        T = np.asarray(fr.pose)
        Tm = se3(R0 @ T[:3, :3], S * (R0 @ T[:3, 3] + T0))
        d = fr.depth()
        v, u = np.nonzero(d > 0)
        pick = rng.choice(len(u), 40, replace=False)
        obs = []
        for j in pick:
            z = d[v[j], u[j]]
            Xc = np.array([(u[j] - intr.cx) * z / intr.fx, (v[j] - intr.cy) * z / intr.fy, z])
            Xw = T[:3, :3] @ Xc + T[:3, 3]
            points[pid] = S * (R0 @ Xw + T0)
            obs.append((float(u[j]), float(v[j]), pid))
            pid += 1
        obs.append((3.0, 4.0, -1))          # an observation without a 3D point
        images.append((k + 1, fr.color_path.name, inv_se3(Tm), obs))
    cams = {1: ("PINHOLE", intr.width, intr.height, [intr.fx, intr.fy, intr.cx, intr.cy])}
    return cams, images, points


def _qt(T_cw):
    q = quat_from_R(T_cw[:3, :3])            # x y z w
    return [q[3], q[0], q[1], q[2]], T_cw[:3, 3]


def write_text(d, cams, images, points):
    d.mkdir()
    (d / "cameras.txt").write_text("# Camera list\n" + "".join(
        f"{i} {m} {w} {h} {' '.join(map(str, p))}\n" for i, (m, w, h, p) in cams.items()))
    lines = ["# Image list with two lines of data per image:"]
    for iid, name, T_cw, obs in images:
        q, t = _qt(T_cw)
        lines.append(f"{iid} {' '.join(f'{x:.12f}' for x in q)} {' '.join(f'{x:.12f}' for x in t)} 1 {name}")
        lines.append(" ".join(f"{u} {v} {p}" for u, v, p in obs))
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    (d / "points3D.txt").write_text("".join(f"{i} {x:.12f} {y:.12f} {z:.12f} 128 128 128 0.5 1 0\n"
                                            for i, (x, y, z) in points.items()))


def write_binary(d, cams, images, points):
    d.mkdir()
    b = struct.pack("<Q", len(cams))
    for i, (m, w, h, p) in cams.items():
        b += struct.pack("<iiQQ", i, 1, w, h) + struct.pack("<4d", *p)
    (d / "cameras.bin").write_bytes(b)
    b = struct.pack("<Q", len(images))
    for iid, name, T_cw, obs in images:
        q, t = _qt(T_cw)
        b += struct.pack("<i7di", iid, *q, *t, 1) + name.encode() + b"\0" + struct.pack("<Q", len(obs))
        for u, v, p in obs:
            b += struct.pack("<ddq", u, v, p)
    (d / "images.bin").write_bytes(b)
    b = struct.pack("<Q", len(points))
    for i, (x, y, z) in points.items():
        b += struct.pack("<Qddd", i, x, y, z) + struct.pack("<BBBd", 1, 2, 3, 0.5) + struct.pack("<Q", 1) + \
            struct.pack("<ii", 1, 0)
    (d / "points3D.bin").write_bytes(b)


@pytest.mark.parametrize("kind", ["text", "binary"])
def test_model_gives_the_poses_in_metres(kind, tmp_path):
    src = open_frames(demo_dir() / "map")
    cams, images, points = _model(src, every=2)
    d = tmp_path / kind
    (write_text if kind == "text" else write_binary)(d, cams, images, points)
    m = read_model(d)
    assert len(m.images) == len(images) and len(m.points) == len(points) and m.cameras[1][0] == "PINHOLE"
    posed, report = colmap_frames(d, src)
    assert report["matched"] == len(images) and abs(report["scale"] - 1 / S) < 1e-6 * (1 / S)
    assert report["scale_spread"] < 1e-6
    for k, (fr, orig) in enumerate(zip(posed, src)):
        if k % 2:
            assert fr.pose is None          # not registered
            continue
        T = np.asarray(orig.pose)
        want = se3(R0 @ T[:3, :3], R0 @ T[:3, 3] + T0)
        assert np.allclose(fr.pose, want, atol=1e-6)


def test_build_from_colmap_and_refusals(tmp_path, capsys):
    src = open_frames(demo_dir() / "map")
    cams, images, points = _model(src)
    write_text(tmp_path / "model", cams, images, points)
    assert map_main(["build", str(demo_dir() / "map"), "--out", str(tmp_path / "m"), "--from-colmap",
                     str(tmp_path / "model"), "--features", "sift", "--no-calibrate"]) == 0
    err = capsys.readouterr().err
    assert f"{len(src)} of {len(src)} frames registered" in err
    m = load_map(tmp_path / "m")
    T = np.asarray(src[0].pose)
    assert np.allclose(m.T_wc[0], se3(R0 @ T[:3, :3], R0 @ T[:3, 3] + T0), atol=1e-6)
    # another camera's intrinsics, and a model of other images
    cams2 = {1: ("PINHOLE", cams[1][1], cams[1][2], [p * 1.1 for p in cams[1][3]])}
    write_text(tmp_path / "other", cams2, images, points)
    with pytest.raises(InputError, match="another camera"):
        colmap_frames(tmp_path / "other", src)
    write_text(tmp_path / "names", cams, [(i, "x" + n, T, o) for i, n, T, o in images], points)
    with pytest.raises(InputError, match="none of the model's"):
        colmap_frames(tmp_path / "names", src)
    write_text(tmp_path / "nopoints", cams, images, {})
    with pytest.raises(InputError, match="scale cannot be measured"):
        colmap_frames(tmp_path / "nopoints", src)
