"""Illumination modification: the seed report's statistics, the dark preset, illuminate_dir."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.cli.frames import main as frames_main
from rgbd_reloc.runtime.core.camera import Intrinsics
from rgbd_reloc.runtime.core.errors import FrameError
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames
from rgbd_reloc.runtime.io.illumination import dark_modify, illuminate_dir, seed_modify

NOTE = re.compile(r"b=([0-9.]+) g=([0-9.]+) tint=(none|warm|cool)")


def _probe() -> np.ndarray:
    """Grey probe image: left half white (255), right half mid grey (128)."""
    img = np.full((4, 8, 3), 255, np.uint8)
    img[:, 4:] = 128
    return img


def test_seed_statistics_over_1000_draws():
    rng = np.random.default_rng(123)
    img = _probe()
    unmodified, b, g, tints = 0, [], [], []
    for _ in range(1000):
        out, note = seed_modify(img, rng)
        assert out.shape == img.shape and out.dtype == np.uint8
        if note == "none":
            unmodified += 1
            assert np.array_equal(out, img)
            continue
        m = NOTE.fullmatch(note)
        assert m, note
        bi, gi, tint = float(m.group(1)), float(m.group(2)), m.group(3)
        b.append(bi), g.append(gi), tints.append(tint)
        # Check the pixels, not only the note: undo the tint, then read brightness and gamma back.
        base = out.astype(np.float64)
        if tint != "none":
            colour = np.array((40, 120, 255) if tint == "warm" else (255, 150, 60), np.float64)
            base = (base - 0.2 * colour) / 0.8
        white, grey = base[0, 0].mean(), base[0, 7].mean()
        assert white == pytest.approx(255 * bi, abs=2.0)
        assert grey == pytest.approx(255 * bi * (128 / 255) ** gi, abs=2.0)
        if tint == "warm":   # red channel raised above blue
            assert out[0, 0, 2] - out[0, 0, 0] >= 40
        elif tint == "cool":
            assert out[0, 0, 0] - out[0, 0, 2] >= 35
        else:
            assert np.ptp(out[0, 0].astype(int)) == 0
    share = unmodified / 1000
    assert abs(share - 0.4) < 0.05, share
    b, g = np.array(b), np.array(g)
    assert b.min() >= 0.4 and b.max() <= 1.0
    assert g.min() >= 0.6 and g.max() <= 1.4
    # The draws fill their ranges (uniform): every quarter of each range is used about equally.
    for v, lo, hi in ((b, 0.4, 1.0), (g, 0.6, 1.4)):
        counts = np.histogram(v, bins=4, range=(lo, hi))[0] / len(v)
        assert np.all(np.abs(counts - 0.25) < 0.06), counts
    for t in ("none", "warm", "cool"):
        assert abs(tints.count(t) / len(tints) - 1 / 3) < 0.07, (t, tints.count(t))


def test_seed_modify_is_deterministic_by_seed():
    img = (np.arange(16 * 16 * 3) % 256).astype(np.uint8).reshape(16, 16, 3)
    a = [seed_modify(img, r)[0] for r in [np.random.default_rng(5)] * 20]
    b = [seed_modify(img, r)[0] for r in [np.random.default_rng(5)] * 20]
    c = [seed_modify(img, r)[0] for r in [np.random.default_rng(6)] * 20]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_dark_preset_brightness_and_noise():
    rng = np.random.default_rng(7)
    img = np.full((64, 64, 3), 255, np.uint8)
    bs = []
    for _ in range(1000):
        out, note = dark_modify(img, rng)
        m = re.fullmatch(r"dark b=([0-9.]+) g=([0-9.]+)", note)
        assert m, note
        b, g = float(m.group(1)), float(m.group(2))
        assert 0.1 <= b <= 0.3 and 1.0 <= g <= 1.5
        bs.append(b)
        level = 255 * b   # white stays white under any gamma
        x = out.astype(np.float64)
        assert x.mean() == pytest.approx(level, abs=0.6)
        # shot + read noise: variance 0.5 * signal + 4 (DN^2), rounding adds 1/12
        assert x.std() == pytest.approx(np.sqrt(0.5 * level + 4 + 1 / 12), rel=0.08)
    bs = np.array(bs)
    assert bs.min() < 0.11 and bs.max() > 0.29
    # gamma >= 1 darkens mid tones more than white
    grey = np.full((8, 8, 3), 128, np.uint8)
    out, note = dark_modify(grey, np.random.default_rng(0))
    b, g = map(float, re.findall(r"[0-9.]+", note))
    assert out.mean() == pytest.approx(255 * b * (128 / 255) ** g, abs=1.5)


def test_bad_image_is_refused():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        seed_modify(np.zeros((4, 4), np.uint8), np.random.default_rng(0))
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        dark_modify(np.zeros((4, 4, 3), np.float32), np.random.default_rng(0))


def _small_dir(root: Path, n: int = 6) -> Path:
    """A native frame directory of smooth colour images, depth ramps and poses (generated)."""
    intr = Intrinsics(40, 30, 35.0, 35.0, 19.5, 14.5)
    yy, xx = np.mgrid[0:30, 0:40]
    with FrameWriter(root, intr) as w:
        for i in range(n):
            img = np.stack([(xx * 6 + i * 10) % 256, (yy * 8) % 256, np.full_like(xx, 90 + i)], -1).astype(np.uint8)
            depth = (0.5 + 0.01 * xx + 0.1 * i).astype(np.float32)
            depth[0, :5] = 0
            T = np.eye(4)
            T[:3, 3] = [0.1 * i, -0.2, 0.05 * i * i]
            w.add(img, depth, 1.5 + i / 30, T)
    return root


@pytest.mark.parametrize("preset", ["seed", "dark"])
def test_illuminate_dir_keeps_depth_and_poses(tmp_path, preset):
    src = _small_dir(tmp_path / "src", n=12)
    out = illuminate_dir(src, tmp_path / "dst", seed=3, preset=preset)
    s = open_frames(src)
    assert len(out) == len(s) and out.intrinsics == s.intrinsics and out.depth_scale == s.depth_scale
    assert (tmp_path / "dst" / "poses.txt").read_bytes() == (src / "poses.txt").read_bytes()
    changed = 0
    notes = (tmp_path / "dst" / "illumination.txt").read_text().splitlines()[2:]
    assert len(notes) == len(s)
    for a, b, note in zip(s, out, notes):
        assert a.depth_path.read_bytes() == b.depth_path.read_bytes()
        assert np.array_equal(a.pose, b.pose) and a.timestamp == b.timestamp
        unmodified = note.endswith(" none")
        assert np.array_equal(a.color(), b.color()) == unmodified
        changed += not unmodified
        if preset == "dark":
            assert b.color().mean() < 0.35 * a.color().mean()
    assert changed >= 1 if preset == "seed" else changed == len(s)
    again = illuminate_dir(src, tmp_path / "dst2", seed=3, preset=preset)
    for a, b in zip(out, again):
        assert a.color_path.read_bytes() == b.color_path.read_bytes()


def test_illuminate_dir_errors(tmp_path):
    src = _small_dir(tmp_path / "src", n=2)
    with pytest.raises(ValueError, match="unknown illumination preset"):
        illuminate_dir(src, tmp_path / "d", preset="bright")
    with pytest.raises(ValueError, match="destination is the source"):
        illuminate_dir(src, src)
    with pytest.raises(FrameError, match="not a directory"):
        illuminate_dir(tmp_path / "missing", tmp_path / "d")
    illuminate_dir(src, tmp_path / "d")
    with pytest.raises(FileExistsError):
        illuminate_dir(src, tmp_path / "d")
    bad = src / "color" / "000001.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(FrameError, match=r"000001\.png: cannot decode"):
        illuminate_dir(src, tmp_path / "e")


def test_cli_illuminate(tmp_path, capsys):
    src = _small_dir(tmp_path / "src", n=3)
    assert frames_main(["illuminate", str(src), str(tmp_path / "dst"), "--seed", "1", "--preset", "dark"]) == 0
    assert "wrote 3 frames" in capsys.readouterr().out
    assert frames_main(["illuminate", str(tmp_path / "nothing"), str(tmp_path / "x")]) == 2
    assert "nothing" in capsys.readouterr().err


@pytest.fixture(scope="module")
def kitchen_splits(make_split_tool, kitchen_dir, tmp_path_factory):
    """kitchen-easy and kitchen-easy-im written by the shared protocol tool."""
    root = tmp_path_factory.mktemp("splits")
    for p in ("kitchen-easy", "kitchen-easy-im"):
        subprocess.run([sys.executable, str(make_split_tool), p, str(root / p)], check=True,
                       capture_output=True)
    return root


def test_matches_the_protocol_tool_on_real_frames(kitchen_splits, tmp_path):
    """illuminate_dir(seed=0) on the kitchen-easy queries gives the kitchen-easy-im images exactly."""
    plain = open_frames(kitchen_splits / "kitchen-easy" / "query")
    ref = open_frames(kitchen_splits / "kitchen-easy-im" / "query")
    n = 25   # the first 25 queries draw the same numbers as the tool's first 25
    sub = tmp_path / "sub"
    with FrameWriter(sub, plain.intrinsics, depth_scale=plain.depth_scale) as w:
        for fr in plain.frames[:n]:
            w.add(fr.color_path, fr.depth_path, fr.timestamp, fr.pose)
    out = illuminate_dir(sub, tmp_path / "im", seed=0)
    modified = 0
    for a, b, p in zip(out, ref.frames[:n], plain.frames[:n]):
        assert np.array_equal(a.color(), b.color())
        assert np.array_equal(a.depth_raw(), p.depth_raw())
        modified += not np.array_equal(a.color(), p.color())
    assert 5 <= modified <= 24
    ref_notes = (kitchen_splits / "kitchen-easy-im" / "query" / "illumination.txt").read_text().splitlines()[:n]
    ours = (tmp_path / "im" / "illumination.txt").read_text().splitlines()[2:]
    assert [r.split(" ", 1)[1] for r in ref_notes] == [o.split(" ", 2)[2] for o in ours]
    # JPEG source, unmodified frame: copied as the file, decoded identically
    assert cv2.imread(str(out[0].color_path)) is not None


def test_illuminate_a_tum_sequence(tum_dir, tmp_path):
    """Any readable layout is a source: TUM RGB-D keeps its depth files, scale and poses."""
    src = open_frames(tum_dir)
    out = illuminate_dir(tum_dir, tmp_path / "tum-dark", seed=0, preset="dark")
    assert len(out) == len(src) and out.depth_scale == 5000 and out.intrinsics == src.intrinsics
    for a, b in zip(src, out):
        assert a.depth_path.read_bytes() == b.depth_path.read_bytes()
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-6)
        assert np.allclose(a.pose, b.pose, atol=1e-6)
        assert b.color().mean() < 0.35 * a.color().mean()
