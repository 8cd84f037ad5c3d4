"""Damaged input and faults (issue 15): each defect found stays fixed. Runs on the embedded demo
scene and on frame folders written here: needs nothing beside the project."""
from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from rgbd_reloc.runtime import FrameError, FrameWriter, InputError, Intrinsics, open_frames
from rgbd_reloc.runtime.cli.run import main as run_main
from rgbd_reloc.runtime.io.demo import demo_dir
from rgbd_reloc.runtime.runner import _RunLock, run_queries

TINY = Intrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)


def _write(root: Path, timestamps, poses=True) -> Path:
    img = np.zeros((6, 8, 3), np.uint8)
    with FrameWriter(root, TINY) as w:
        for i, t in enumerate(timestamps):
            T = np.eye(4)
            T[0, 3] = i
            w.add(img, np.ones((6, 8), np.float32), t, T if poses else None)
    return root


def test_every_pose_survives_a_round_trip_through_the_text(tmp_path):
    """Frames and poses were matched by timestamps rounded two ways (Python's round on a float, on a
    NumPy float64): ties such as ...234.6937 / ...234.6938 lost poses. 3000 TUM-like timestamps
    (11 such ties among them) must all come back with their own pose."""
    ts = [1305031102.175304 + k * 0.0333331 for k in range(3000)]
    src = open_frames(_write(tmp_path / "f", ts))
    assert all(f.pose is not None for f in src)
    assert [int(f.pose[0, 3]) for f in src] == list(range(3000))


def test_a_duplicate_index_is_refused_with_its_line(tmp_path):
    root = _write(tmp_path / "f", [0.0, 0.1, 0.2])
    csv = root / "frames.csv"
    lines = csv.read_text().splitlines()
    lines[3] = lines[3].replace("2,", "1,", 1)
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(FrameError, match=r"frames.csv:4: index 1 again \(first on line 3\)"):
        open_frames(root)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_a_non_finite_timestamp_is_refused(tmp_path, bad):
    root = _write(tmp_path / "f", [0.0, 0.1])
    csv = root / "frames.csv"
    csv.write_text(csv.read_text().replace("0.100000", bad))
    with pytest.raises(FrameError, match="frames.csv:3: timestamp .* not a finite number"):
        open_frames(root)
    with pytest.raises(InputError, match="not a finite number"):
        _write(tmp_path / "g", [float(bad)])


@pytest.mark.parametrize("field, value, match", [("fx", "abc", "fx is 'abc', not a number"),
                                                  ("fx", 0, "fx must be positive"),
                                                  ("fy", float("nan"), "fy is nan, not a finite number"),
                                                  ("width", 0, "width must be a positive whole number")])
def test_bad_intrinsics_name_the_file(tmp_path, field, value, match):
    root = _write(tmp_path / "f", [0.0])
    j = root / "intrinsics.json"
    d = json.loads(j.read_text())
    d[field] = value
    j.write_text(json.dumps(d))
    with pytest.raises(FrameError, match=f"intrinsics.json: {match}"):
        open_frames(root)


def test_advice_names_options_that_exist(tmp_path):
    root = _write(tmp_path / "f", [0.0])
    with pytest.raises(FileExistsError) as e:
        FrameWriter(root, TINY)
    assert "use append" not in str(e.value) and "append=True" in str(e.value)
    from rgbd_reloc.runtime import build_map
    half = _write(tmp_path / "h", [0.0, 0.1])
    (half / "poses.txt").write_text((half / "poses.txt").read_text().splitlines()[0] + "\n")
    with pytest.raises(FrameError, match="reloc-map build --skip-unposed"):
        build_map(half, tmp_path / "m", features="sift", global_desc="thumbnail")


# --------------------------------------------------------------------------- runs on the demo scene


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo's queries (a copy that tests may damage) and a cache folder shared by the tests."""
    root = demo_dir()
    base = tmp_path_factory.mktemp("bad")
    q = base / "query"
    shutil.copytree(root / "query", q)
    return root / "map", q, base / "cache"


@pytest.mark.parametrize("limit", ["0", "-5"])
def test_limit_below_one_is_refused(demo, tmp_path, capsys, limit):
    mp, q, cache = demo
    assert run_main([str(q), "--map", str(mp), "--out", str(tmp_path / "o"), "--limit", limit,
                     "--cache-dir", str(cache)]) == 2
    assert "--limit" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_refused_run_leaves_no_output_folder(demo, tmp_path, capsys):
    _, q, cache = demo
    assert run_main([str(q), "--map", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                     "--cache-dir", str(cache)]) == 2
    assert not (tmp_path / "o").exists()


def test_a_rerun_retries_the_frames_that_errored(demo, tmp_path, capsys):
    mp, q, cache = demo
    qq = tmp_path / "q"
    shutil.copytree(q, qq)
    first = sorted((qq / "color").iterdir())[1]
    kept = tmp_path / first.name
    shutil.move(first, kept)                               # one image missing: that frame errors
    out = tmp_path / "run"
    args = [str(qq), "--map", str(mp), "--out", str(out), "--limit", "3", "--cache-dir", str(cache)]
    assert run_main(args) == 0
    err = capsys.readouterr().err
    assert "1 frames errored" in err
    recs = [json.loads(s) for s in (out / "results.jsonl").read_text().splitlines()]
    assert [r["status"] for r in recs].count("error") == 1
    shutil.move(kept, first)                               # restored: the rerun computes it
    assert run_main(args) == 0
    assert "1 that errored are tried again" in capsys.readouterr().err
    recs = [json.loads(s) for s in (out / "results.jsonl").read_text().splitlines()]
    assert len(recs) == 3 and all(r["status"] != "error" for r in recs)


def test_every_frame_erroring_exits_2(demo, tmp_path, capsys):
    mp, q, cache = demo
    qq = tmp_path / "q"
    shutil.copytree(q, qq)
    for p in sorted((qq / "color").iterdir())[:2]:
        p.unlink()
    assert run_main([str(qq), "--map", str(mp), "--out", str(tmp_path / "o"), "--limit", "2",
                     "--cache-dir", str(cache)]) == 2
    assert "every frame errored" in capsys.readouterr().err


def test_two_runs_on_one_folder_the_second_is_refused(demo, tmp_path):
    mp, q, cache = demo
    out = tmp_path / "o"
    out.mkdir()
    with _RunLock(out):
        with pytest.raises(InputError, match=r"another run \(pid \d+\) is writing here"):
            run_queries(q, mp, out, cache_dir=cache, limit=1, log=lambda m: None)
    assert not (out / ".lock").exists()
    s = run_queries(q, mp, out, cache_dir=cache, limit=1, log=lambda m: None)   # released: runs
    assert s["frames"] == 1


def test_the_demo_leaves_nothing_in_the_temp_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "cache"))
    assert run_main(["--demo", "--limit", "4"]) == 0
    assert "removed" in capsys.readouterr().out
    assert not list(tmp_path.glob("reloc-demo-*"))


def test_depth_in_millimetres_or_raw_is_named(tmp_path):
    from rgbd_reloc.runtime import Localizer, build_map
    root = demo_dir()
    out = build_map(root / "map", tmp_path / "m", features="sift", global_desc="thumbnail", calibrate=False)
    loc = Localizer.from_map(out)
    fr = open_frames(root / "query")[0]
    color, depth = fr.rgbd()
    with pytest.raises(InputError, match="millimetres"):
        loc.localize(color, depth * 1000.0, fr.intrinsics)
    with pytest.raises(InputError, match="float metres.*uint16"):
        loc.localize(color, (depth * 1000).astype(np.uint16), fr.intrinsics)
    assert loc.localize(color, depth, fr.intrinsics).ok
    loc.close()


@pytest.mark.parametrize("damage, match", [
    (lambda h, d: h.pop("features"), "no features; this is not a map"),
    (lambda h, d: h["intrinsics"].update(width=0), "width must be a positive whole number"),
    (lambda h, d: h["fusion"].update(default_alpha=None), "fusion.default_alpha is None, expected a number"),
    (lambda h, d: h["fusion"].update(auto={"log_contrast": [0.0], "alpha": [2.0]}),
     "fusion.auto is .* expected an auto-alpha table"),
    (lambda h, d: np.save(d / "points_w.npy", np.load(d / "points_w.npy").astype(np.float64)), "points_w.npy: dtype float64"),
    (lambda h, d: np.save(d / "descriptors.npy", np.load(d / "descriptors.npy").astype(np.int8)), "descriptors.npy: dtype int8"),
    (lambda h, d: np.save(d / "kp_offsets.npy", np.load(d / "kp_offsets.npy").astype(np.float64)), "kp_offsets.npy: dtype"),
    (lambda h, d: np.save(d / "T_wc.npy", np.full_like(np.load(d / "T_wc.npy"), np.nan)), "T_wc.npy: holds NaN"),
])
def test_a_damaged_map_is_refused_by_name(tmp_path, damage, match):
    from rgbd_reloc.runtime import MapError, build_map, load_map
    m = build_map(demo_dir() / "map", tmp_path / "m", features="sift", global_desc="thumbnail", calibrate=False)
    h = json.loads((m / "header.json").read_text())
    h.pop("checksums")               # the loader's own checks, as for a map from before the checksums
    damage(h, m)
    (m / "header.json").write_text(json.dumps(h))
    with pytest.raises(MapError, match=match):
        load_map(m)


def test_ctrl_c_stops_after_the_current_frame_and_the_rerun_resumes(demo, tmp_path):
    import signal
    import subprocess
    import sys
    import time
    mp, q, cache = demo
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "rgbd_reloc.runtime.cli.run", str(q), "--map", str(mp), "--out", str(out),
           "--cache-dir", str(cache)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    res = out / "results.jsonl"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300 and p.poll() is None:
        if res.is_file() and res.read_text().count("\n") >= 1:
            p.send_signal(signal.SIGINT)
            break
        time.sleep(0.005)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "stopping after the current frame" in err and "the same command resumes" in err
    n = res.read_text().count("\n")
    assert 1 <= n < 16 and "Traceback" not in err
    assert not (out / ".lock").exists()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and f"resuming: {n} of 16" in r.stderr
    assert res.read_text().count("\n") == 16


def test_checksums_catch_a_changed_array(tmp_path, capsys):
    from rgbd_reloc.runtime import MapError, build_map, load_map
    from rgbd_reloc.runtime.cli.map import main as map_main
    m = build_map(demo_dir() / "map", tmp_path / "m", features="sift", global_desc="thumbnail", calibrate=False)
    h = json.loads((m / "header.json").read_text())
    assert h["checksums"]["algorithm"] == "sha256" and len(h["checksums"]["arrays"]) == 13
    assert map_main(["verify", str(m)]) == 0 and "13 arrays match" in capsys.readouterr().out
    shutil.copy2(m / "global_rgb.npy", tmp_path / "kept.npy")
    g = np.load(m / "global_rgb.npy")
    g[0, 0] += 0.5                                            # same shape, dtype, finite: only the sum tells
    np.save(m / "global_rgb.npy", g)
    with pytest.raises(MapError, match="global_rgb.npy: its sha256 differs"):
        load_map(m)
    shutil.copy2(tmp_path / "kept.npy", m / "global_rgb.npy")
    pts = np.load(m / "points_w.npy")
    pts[0] += 1.0
    np.save(m / "points_w.npy", pts)                          # a per-keypoint array: verify finds it
    load_map(m)
    assert map_main(["verify", str(m)]) == 2
    assert "points_w.npy: its sha256 differs" in capsys.readouterr().err


def test_select_splits_a_sequence_without_copying(tmp_path, capsys):
    from rgbd_reloc.runtime.cli.frames import main as frames_main
    src = demo_dir() / "query"
    assert frames_main(["select", str(src), str(tmp_path / "even"), "--every", "2", "--range", "2:12"]) == 0
    assert "5 frames (5 posed)" in capsys.readouterr().out
    out, full = open_frames(tmp_path / "even"), open_frames(src)
    assert not (tmp_path / "even" / "color").exists()                  # referenced, not copied
    for f, g in zip(out, [full[i] for i in range(2, 12, 2)]):
        assert np.array_equal(f.color(), g.color()) and np.array_equal(f.depth(), g.depth())
        assert np.allclose(f.pose, g.pose, atol=1e-9) and f.timestamp == pytest.approx(g.timestamp, abs=1e-6)
    assert frames_main(["select", str(src), str(tmp_path / "x"), "--range", "99:"]) == 2
    assert "no frame in 99:" in capsys.readouterr().err
    assert frames_main(["select", str(src), str(tmp_path / "even")]) == 2          # not over another folder


def test_a_truncated_jpeg_is_refused_by_name(tmp_path):
    """libjpeg decodes a cut JPEG into a partly grey image with only a warning: the reader names the
    file instead; the whole file reads as before."""
    import cv2
    img = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    intr = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    with FrameWriter(tmp_path / "f", intr, color_ext=".jpg") as w:
        w.add(img, np.full((48, 64), 1.0, np.float32), 0.0, np.eye(4))
        w.add(img, np.full((48, 64), 1.0, np.float32), 0.1, np.eye(4))
    src = open_frames(tmp_path / "f")
    good, cut = src[0], src[1]
    assert good.color().shape == (48, 64, 3)
    data = cut.color_path.read_bytes()
    cut.color_path.write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(cut.color_path)) is not None                  # what OpenCV alone would give
    with pytest.raises(FrameError, match=rf"{cut.color_path.name}: truncated colour image"):
        cut.color()


def test_zero_size_arrays_through_the_api_are_refused(tmp_path):
    from rgbd_reloc.runtime import Localizer, build_map
    root = demo_dir()
    loc = Localizer.from_map(build_map(root / "map", tmp_path / "m", features="sift", global_desc="thumbnail",
                                       calibrate=False))
    fr = open_frames(root / "query")[0]
    empty, nodepth = np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), np.float32)
    with pytest.raises(InputError, match="colour is 0x0, intrinsics say 320x240"):
        loc.localize(empty, nodepth, fr.intrinsics)
    with pytest.raises(InputError, match="intrinsics refused"):
        loc.localize(empty, nodepth, Intrinsics(0, 0, 1.0, 1.0, 0.0, 0.0))
    color, _ = fr.rgbd()
    with pytest.raises(InputError, match="depth must be HxW like the colour"):
        loc.localize(color, nodepth, fr.intrinsics)
    loc.close()


def test_convert_into_a_file_says_it_is_not_a_folder(tmp_path, capsys):
    from rgbd_reloc.runtime.cli.frames import main as frames_main
    target = tmp_path / "file.txt"
    target.write_text("not a folder\n")
    for out in (target, target / "below"):
        assert frames_main(["convert", str(demo_dir() / "query"), str(out)]) == 2
        err = capsys.readouterr().err
        assert "file.txt: exists and is not a folder" in err and "Errno" not in err
