"""reloc-run end to end: a small real kitchen split as native folders, outputs, cache, resume, --demo."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from rgbd_reloc.runtime.cli.run import main as run_main
from rgbd_reloc.runtime.core.geometry import read_tum_trajectory
from rgbd_reloc.runtime.io.frames import FrameWriter, open_frames

MAP_IDX = range(300, 450, 5)      # 30 keyframes
QUERY_IDX = range(302, 450, 15)   # 10 queries


def _write_split(src, indices, out):
    with FrameWriter(out, src.intrinsics, depth_scale=src.depth_scale, color_ext=".jpg") as w:
        for i in indices:
            f = src[i]
            raw = f.depth_raw()
            raw = np.where(raw == 65535, 0, raw).astype(np.uint16)
            w.add(f.color_path, raw, f.timestamp, f.pose, depth_is_raw=True)
    return out


@pytest.fixture(scope="module")
def split(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    root = tmp_path_factory.mktemp("split")
    return _write_split(src, MAP_IDX, root / "map"), _write_split(src, QUERY_IDX, root / "query"), root


def _lines(path):
    return [line for line in path.read_text().splitlines() if line.strip()]


def test_run_writes_outputs_and_scores(split, tmp_path, capsys):
    mapdir, query, root = split
    cache = root / "cache"
    out = tmp_path / "out"
    assert run_main([str(query), "--map", str(mapdir), "--out", str(out), "--cache-dir", str(cache),
                     "--global", "thumbnail", "--viz", str(tmp_path / "viz")]) == 0
    printed = capsys.readouterr()
    assert "| run |" in printed.out and "full 5cm/5deg" in printed.out
    res = [json.loads(line) for line in _lines(out / "results.jsonl")]
    assert [r["name"] for r in res] == [f"{i:06d}" for i in range(len(QUERY_IDX))]
    summary = json.loads((out / "summary.json").read_text())
    m = summary["metrics"]
    assert m["queries"] == 10 and m["success_5cm_5deg"] >= 0.8 and m["precision_5cm_5deg"] >= 0.8
    assert m["recall_at_5"] >= 0.8
    # the loop's wall clock holds every frame's own total (and the drawings of --viz besides)
    t = summary["timings_ms"]["total"]
    assert t["median"] <= t["p90"] <= t["max"]
    assert summary["wall_ms_per_frame"] >= sum(r["timings_ms"]["total"] for r in res) / len(res)
    assert f"max {t['max']:.0f} ms; wall clock {summary['wall_ms_per_frame']:.0f} ms per frame" in printed.out
    ts, poses = read_tum_trajectory(out / "poses.txt")
    assert len(ts) == summary["localized"] == sum(r["ok"] for r in res)
    q = open_frames(query)
    by_t = {round(f.timestamp, 4): f.pose for f in q}
    errs = [np.linalg.norm(T[:3, 3] - by_t[round(t, 4)][:3, 3]) for t, T in zip(ts, poses)]
    assert np.median(errs) < 0.05
    assert len(list(cache.iterdir())) == 1                       # the map was built once, into the cache
    traj = cv2.imread(str(tmp_path / "viz" / "trajectory.png"))
    assert traj is not None and traj.shape[0] > 200
    assert cv2.imread(str(tmp_path / "viz" / "000000.png")) is not None
    # A second run on the same frames reuses the cached map.
    assert run_main([str(query), "--map", str(mapdir), "--out", str(tmp_path / "again"),
                     "--cache-dir", str(cache), "--global", "thumbnail", "--limit", "1"]) == 0
    assert "map: cached" in capsys.readouterr().err


def test_resume_skips_done_frames_and_survives_a_torn_line(split, tmp_path, capsys):
    mapdir, query, root = split
    out = tmp_path / "out"
    common = ["--map", str(mapdir), "--out", str(out), "--cache-dir", str(root / "cache"), "--global", "thumbnail"]
    assert run_main([str(query), *common, "--limit", "4"]) == 0
    first = _lines(out / "results.jsonl")
    assert len(first) == 4
    with open(out / "results.jsonl", "a") as f:
        f.write('{"name": "000004", "ok": tr')                   # an interrupted write
    assert run_main([str(query), *common]) == 0
    assert "resuming: 4 of 10" in capsys.readouterr().err
    lines = _lines(out / "results.jsonl")
    assert len(lines) == 10 and lines[:4] == first               # done frames kept byte for byte
    # The same folder with other settings is refused, not mixed.
    assert run_main([str(query), *common, "--alpha", "0.9"]) == 2
    assert "another run" in capsys.readouterr().err


def test_a_broken_frame_is_recorded_and_the_run_goes_on(split, tmp_path):
    mapdir, query, root = split
    src = open_frames(query)
    bad = _write_split(src, range(3), tmp_path / "q")
    (bad / "color" / "000001.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "out"
    assert run_main([str(bad), "--map", str(mapdir), "--out", str(out), "--cache-dir", str(root / "cache"),
                     "--global", "thumbnail"]) == 0
    res = [json.loads(line) for line in _lines(out / "results.jsonl")]
    assert [r["status"] for r in res][1] == "error" and "000001.jpg" in res[1]["reason"]
    assert res[0]["ok"] and res[2]["ok"]


def test_bad_arguments_give_one_clear_error(split, tmp_path, capsys):
    mapdir, query, _ = split
    assert run_main([str(query), "--map", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "missing" in capsys.readouterr().err
    assert run_main([str(query), "--map", str(mapdir), "--alpha", "bright"]) == 2
    assert "--alpha" in capsys.readouterr().err


def test_demo_runs_with_no_other_input(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "cache"))
    assert run_main(["--demo", "--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "| run |" in out
    m = json.loads((tmp_path / "demo" / "summary.json").read_text())["metrics"]
    assert m["success_5cm_5deg"] >= 0.9 and m["precision_5cm_5deg"] >= 0.95


def test_live_replay_dispatches_to_run_live(split, tmp_path):
    mapdir, query, root = split
    out = tmp_path / "live"
    assert run_main(["--live", "--map", str(mapdir), "--replay", str(query), "--limit", "2", "--out", str(out),
                     "--cache-dir", str(root / "cache"), "--global", "thumbnail"]) == 0
    res = [json.loads(line) for line in _lines(out / "results.jsonl")]
    assert len(res) == 2 and all(r["ok"] for r in res)
