"""The generalization suite: desk, room and hall scales, hand-held query walks, the runner over it."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from rgbd_reloc.export.synth.cli import main as synth_main
from rgbd_reloc.export.synth.handheld import angular_speed_deg
from rgbd_reloc.export.synth.scene import build_scene
from rgbd_reloc.export.synth.suite import (
    SCALES,
    SIZES,
    SUITE_SEED,
    render_suite,
    suite_config,
    write_tum_split,
)
from rgbd_reloc.runtime.bench.suite import parse_protocol, read_suite, trusted_metrics
from rgbd_reloc.runtime.cli.bench import main as bench_main
from rgbd_reloc.runtime.core import geometry as g
from rgbd_reloc.runtime.eval.metrics import evaluate, frame_status
from rgbd_reloc.runtime.inference.onnx_model import resolve_engine
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.map.format import load_map

WALKS = ("loop", "fast", "rotation")


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    """The ci suite (320x240, 30 map frames, 8 queries per walk), without the TUM sample."""
    out = tmp_path_factory.mktemp("suite")
    render_suite(out, size="ci", tum=None, log=lambda m: None)
    return out


def _scene(scale_name: str):
    sc = next(s for s in SCALES if s.name == scale_name)
    return sc, build_scene(SUITE_SEED, suite_config(sc, SIZES["ci"]))


def test_ci_suite_renders(suite):
    info = json.loads((suite / "suite.json").read_text())
    assert info["size"] == "ci" and info["seed"] == SUITE_SEED
    names = [p["name"] for p in info["protocols"]]
    assert names == [f"{s}-{w}" for s in ("desk", "room", "hall") for w in WALKS]
    protocols = read_suite(suite)
    assert [p.name for p in protocols] == names
    for p in protocols:
        m, q = open_frames(p.map), open_frames(p.query)
        assert (len(m), len(q)) == (30, 8)
        assert m.pose_coverage == 1.0 and q.pose_coverage == 1.0
        assert m.intrinsics.width == 320 and q[0].color_path.suffix == ".jpg"
    delays = {p["name"]: p["depth_delay_s"] for p in info["protocols"]}
    assert delays["room-loop"] == 0 and delays["room-fast"] == delays["hall-rotation"] == pytest.approx(0.012)
    # a complete suite is kept as it is; another seed in the same folder is refused
    stamp = (suite / "desk" / "map" / "depth" / "000000.png").stat().st_mtime_ns
    render_suite(suite, size="ci", tum=None, log=lambda m: None)
    assert (suite / "desk" / "map" / "depth" / "000000.png").stat().st_mtime_ns == stamp
    with pytest.raises(FileExistsError, match="another size or seed"):
        render_suite(suite, size="ci", seed=SUITE_SEED + 1, tum=None, log=lambda m: None)


def test_scales_have_their_depth_ranges(suite):
    """Desk 0.4-1.6 m with the Kinect's 0.4 m minimum; hall 4-10 m, seen by the scaled sensor beyond
    the Kinect's 5 m."""
    med = {}
    for name in ("desk", "room", "hall"):
        depths = [fr.depth() for fr in open_frames(suite / name / "map")]
        med[name] = float(np.median([np.median(d[d > 0]) for d in depths]))
        valid = np.concatenate([d[d > 0] for d in depths])
        if name == "desk":
            assert valid.min() >= 0.39
        if name == "hall":
            assert valid.max() <= 10.0 + 0.05 and np.mean(valid > 5.0) > 0.05
    assert 0.4 < med["desk"] < 1.6, med
    assert 4.0 < med["hall"] < 10.0, med
    assert med["hall"] == pytest.approx(2 * med["room"], rel=0.02)


def test_hall_is_the_room_scaled_with_its_sensor(suite):
    """Scaled room, scaled sensor: the same colour files, and twice the room's depth."""
    for walk in ("map", "query-fast"):
        room, hall = open_frames(suite / "room" / walk), open_frames(suite / "hall" / walk)
        for a, b in zip(room, hall):
            assert a.color_path.read_bytes() == b.color_path.read_bytes()
            assert np.allclose(b.pose[:3, 3], 2 * a.pose[:3, 3], atol=1e-6)
        for k in (0, 5):
            da, db = room[k].depth(), hall[k].depth()
            both = (da > 0) & (db > 0)
            assert np.mean((da > 0) == (db > 0)) > 0.999
            assert np.mean(np.abs(db[both] - 2 * da[both]) <= 0.0015) > 0.99   # millimetre rounding


def test_walk_paces():
    """fast: 2-4 degrees per frame at 30 fps (median); rotation: the centre fixed at each stand,
    yaw swinging 60-90 degrees either way at about 60 deg/s."""
    _, sc = _scene("room")
    fps = sc.conf.fps
    fast = sc.paths["query-fast"]
    t = np.linspace(0, fast.duration, 1500, endpoint=False)
    assert 2.0 < np.median(angular_speed_deg(fast, t, 1 / fps)) < 4.0
    rot = sc.paths["query-rotation"]
    assert len(rot.stands) == 4
    for k, st in enumerate(rot.stands):
        assert 60 <= np.degrees(st.yaw_amp) <= 90
        tk = rot.starts[k] + np.linspace(0, rot.period(k), 400, endpoint=False)
        P = rot.pose_at(tk)
        assert np.allclose(P[:, :3, 3], P[0, :3, 3])
        assert 45 < np.median(angular_speed_deg(rot, tk, 1 / fps)) * fps < 80


def test_fast_depth_is_taken_after_colour(suite):
    """A fast query's depth agrees with the pose depth_delay after its colour instant, not with the
    colour instant's pose (its ground truth): reprojected into the nearest map frame's depth."""
    scale, sc = _scene("room")
    walk = sc.paths["query-fast"]
    m, q = open_frames(suite / "room" / "map"), open_frames(suite / "room" / "query-fast")
    times, depth_poses = sc.times("query-fast"), sc.depth_poses("query-fast")
    assert np.allclose([fr.timestamp for fr in q], times, atol=1e-6)
    ratios = []
    for i, fr in enumerate(q):
        T_colour = fr.pose
        T_depth = depth_poses[i]
        assert np.allclose(T_colour, walk.pose_at([times[i]])[0], atol=1e-6)
        j = min(range(len(m)), key=lambda k: np.linalg.norm(m[k].pose[:3, 3] - T_colour[:3, 3])
                + g.rotation_error_deg(m[k].pose, T_colour) / 30)
        dq, dm = fr.depth(), m[j].depth()
        P = g.backproject_depth(dq, q.intrinsics).reshape(-1, 3)[dq.reshape(-1) > 0]
        res = []
        for T in (T_colour, T_depth):
            Q = g.transform(g.inv_se3(m[j].pose) @ T, P)
            Q = Q[Q[:, 2] > 0.1]
            z, ok = g.sample_depth(dm, g.project(Q, m.intrinsics))
            assert ok.mean() > 0.3
            res.append(float(np.median(np.abs(z[ok] - Q[ok, 2]) / Q[ok, 2])))
        assert res[1] < res[0], (i, res)
        assert res[1] < 0.01                      # the delayed pose: within the sensor's noise
        ratios.append(res[0] / res[1])
    assert max(ratios) > 4 and np.median(ratios) > 1.5, ratios
    # the map walk has no delay: its depth agrees with its own poses
    a, b = m[3], m[4]
    P = g.backproject_depth(a.depth(), m.intrinsics).reshape(-1, 3)[a.depth().reshape(-1) > 0]
    Q = g.transform(g.inv_se3(b.pose) @ a.pose, P)
    z, ok = g.sample_depth(b.depth(), g.project(Q[Q[:, 2] > 0.1], m.intrinsics))
    assert np.median(np.abs(z[ok] - Q[Q[:, 2] > 0.1][ok, 2]) / z[ok]) < 0.01


def test_tum_split(tum_dir, tmp_path):
    src = open_frames(tum_dir, tum_camera="fr1")
    out = write_tum_split(tum_dir, tmp_path / "tum-rpy")
    m, q = open_frames(out["map"]), open_frames(out["query"])
    posed = [f for f in src if f.pose is not None]
    assert len(m) + len(q) == len(posed) and len(m) - len(q) in (0, 1)
    assert (m.intrinsics.fx, m.intrinsics.fy, m.intrinsics.cx, m.intrinsics.cy) == (517.3, 516.5, 318.6, 255.3)
    for k, fr in enumerate(q):
        ref = posed[2 * k + 1]
        assert fr.timestamp == pytest.approx(ref.timestamp, abs=1e-6)
        assert np.allclose(fr.pose, ref.pose, atol=1e-6)
        assert np.array_equal(fr.depth(), ref.depth())
    again = write_tum_split(tum_dir, tmp_path / "tum-rpy")
    assert len(open_frames(again["map"])) == len(m)
    info = render_suite(tmp_path / "s", size="ci", scales=["desk"], walks=["loop"], tum=tum_dir, log=lambda s: None)
    assert [p["name"] for p in info["protocols"]] == ["desk-loop", "tum-rpy"]


def test_bench_suite_runs_both_configs(suite, tmp_path, capsys):
    """reloc-bench suite over one suite protocol and one given by --protocol with trusted.txt."""
    trusted_q = tmp_path / "desk-loop-q"
    shutil.copytree(suite / "desk" / "query-loop", trusted_q)
    (trusted_q / "trusted.txt").write_text("".join(f"{f.timestamp:.6f} {f.index}\n"
                                                   for f in open_frames(trusted_q) if f.index % 2 == 0))
    spec = f"desk-trusted={suite / 'desk' / 'map'}:{trusted_q}"
    assert parse_protocol(spec).query == trusted_q
    rc = bench_main(["suite", str(suite), "--protocols", "desk-fast", "--protocol", spec, "--threads", "1",
                     "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "runs"),
                     "--json", str(tmp_path / "rows.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert out.startswith("CPU: ")
    table = [line for line in out.splitlines() if line.startswith("|")]
    head = table[0]
    for c in ("default", "baseline"):
        for col in ("full", "precision", "reported", "med rot deg", "full 5cm x scale", "trusted full"):
            assert f"| {c} {col} |" in head, head
    assert head.startswith("| protocol | n | scale |"), head
    assert [r.split("|")[1].strip() for r in table[2:]] == ["desk-fast", "desk-trusted"]
    rows = json.loads((tmp_path / "rows.json").read_text())["suite"]
    assert {(r["protocol"], r["config"]) for r in rows} == {(p, c) for p in ("desk-fast", "desk-trusted")
                                                            for c in ("default", "baseline")}
    for r in rows:
        assert "error" not in r and r["queries"] == 8
        assert 0.0 <= r["full"] <= 1.0 and 0.0 <= r["reported"] <= 1.0
        run = tmp_path / "runs" / r["protocol"] / f"{r['config']}-alpha-auto"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["pose"] == r["config"] and summary["metrics"]["success_5cm_5deg"] == r["full"]
        # the desk map's scale: its median depth over the kitchen's 1.88 m, and success at 5 cm x it
        # counted from the poses themselves
        depth = [d[d > 0] for d in (f.depth() for f in open_frames(suite / "desk" / "map"))]
        assert r["length_scale"] == pytest.approx(np.median(np.concatenate(depth)) / 1.88, rel=0.05)
        assert 0.15 < r["length_scale"] < 0.5
        recs = [json.loads(line) for line in (run / "results.jsonl").read_text().splitlines()]
        truth = {f.name: f.pose for f in open_frames(r["query"])}
        errs = [(g.translation_error(np.asarray(x["pose"]), truth[x["name"]]),
                 g.rotation_error_deg(np.asarray(x["pose"]), truth[x["name"]])) for x in recs if x["ok"]]
        within = sum(t <= 0.05 * r["length_scale"] and a <= 5.0 for t, a in errs)
        assert round(r["full_scaled"] * r["queries"]) == within <= round(r["full"] * r["queries"])
        assert r["engine"] == summary["engine"] == resolve_engine("auto")
    # the engine that ran (bf16 where the CPU has it changes answers) is printed and kept beside the CPU
    info = json.loads((tmp_path / "rows.json").read_text())
    assert info["engines"] == [resolve_engine("auto")] and f"engine {resolve_engine('auto')};" in out
    t = next(r for r in rows if r["protocol"] == "desk-trusted" and r["config"] == "default")
    assert t["trusted_queries"] == 4
    run = tmp_path / "runs" / "desk-trusted" / "default-alpha-auto"
    assert t["trusted_full"] == trusted_metrics(run, trusted_q, trusted_q / "trusted.txt")["success_5cm_5deg"]
    q = open_frames(trusted_q)
    results = [json.loads(line) for line in (run / "results.jsonl").read_text().splitlines()]
    gt = {f.name: f.pose for f in q if f.index % 2 == 0}
    direct = evaluate(results, gt)
    assert t["trusted_full"] == direct["success_5cm_5deg"]
    # the per-frame status counts the same poses as the metrics
    status = [frame_status(r, gt[r["name"]]) for r in results if r["name"] in gt]
    assert status.count("correct") == round(direct["success_5cm_5deg"] * direct["queries"])
    assert len(status) - status.count("refused") == direct["reported_count"]


def _suite_apart(suite, tmp_path, capsys, *option):
    """``reloc-bench suite`` on two desk-fast queries with the defaults and ``option``: what it
    printed, its JSON, its one row and the one map it built."""
    rc = bench_main(["suite", str(suite), "--protocols", "desk-fast", "--configs", "default", "--limit", "2",
                     *option, "--threads", "1", "--cache-dir", str(tmp_path / "cache"),
                     "--out", str(tmp_path / "runs"), "--json", str(tmp_path / "rows.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    info = json.loads((tmp_path / "rows.json").read_text())
    (row,) = info["suite"]
    assert row["queries"] == 2
    (built,) = [p for p in (tmp_path / "cache").iterdir() if (p / "header.json").is_file()]
    return out, info, row, built


def test_bench_suite_runs_another_precision_apart(suite, tmp_path, capsys):
    """--precision int8: the maps are built with the int8 models and the queries run by them, into
    run folders named with the precision, so that a later fp32 run into the same --out does not
    resume them."""
    out, info, row, built = _suite_apart(suite, tmp_path, capsys, "--precision", "int8")
    assert "models int8" in out
    assert info["precision"] == "int8" and row["models"] == "int8"
    run = tmp_path / "runs" / "desk-fast" / "default-alpha-auto-int8"
    assert Path(row["out"]) == run and json.loads((run / "run.json").read_text())["precision"] == "int8"
    assert "-int8-" in built.name and load_map(built).precision == "int8"


def test_bench_suite_runs_another_engine_apart(suite, tmp_path, capsys):
    """--engine onnxruntime: the maps are built and the queries run by onnxruntime, into run
    folders named with the engine, so that an `auto` run into the same --out does not resume them."""
    out, info, row, built = _suite_apart(suite, tmp_path, capsys, "--engine", "onnxruntime")
    assert "engine onnxruntime;" in out
    assert info["engines"] == ["onnxruntime"] and row["engine"] == "onnxruntime"
    run = tmp_path / "runs" / "desk-fast" / "default-alpha-auto-onnxruntime"
    assert Path(row["out"]) == run and json.loads((run / "run.json").read_text())["engine"] == "onnxruntime"
    assert load_map(built).header["engine"] == "onnxruntime"


def test_bench_suite_runs_other_local_features_apart(suite, tmp_path, capsys):
    """--features sift: the maps are built with SIFT (the queries use the map's), into run folders
    named with the backend."""
    out, info, row, built = _suite_apart(suite, tmp_path, capsys, "--features", "sift")
    assert "local features sift" in out
    assert info["features"] == "sift" and row["features"] == "sift"
    assert Path(row["out"]) == tmp_path / "runs" / "desk-fast" / "default-alpha-auto-sift"
    assert load_map(built).header["features"]["backend"] == "sift"


def test_cli_suite_and_errors(tmp_path, capsys):
    assert synth_main(["suite", str(tmp_path / "s"), "--size", "ci", "--scales", "desk", "--walks", "rotation",
                       "--tum", "none"]) == 0
    assert "desk-rotation" in capsys.readouterr().out
    assert synth_main(["suite", str(tmp_path / "s"), "--scales", "attic", "--tum", "none"]) == 2
    assert "unknown suite" in capsys.readouterr().err
    assert bench_main(["suite", str(tmp_path / "nowhere")]) == 2
    assert "suite.json" in capsys.readouterr().err
    assert bench_main(["suite", str(tmp_path / "s"), "--configs", "default,fancy"]) == 2
    assert bench_main(["suite", str(tmp_path / "s"), "--protocols", "room-loop"]) == 2
    assert "unknown protocol" in capsys.readouterr().err


@pytest.fixture(scope="module")
def suite_rows(suite, tmp_path_factory):
    """Every ci suite protocol run with the defaults and the plain baseline (alpha auto)."""
    from rgbd_reloc.runtime.bench.suite import read_suite, run_suite
    out = tmp_path_factory.mktemp("suite-runs")
    return run_suite(read_suite(suite), out / "runs", configs=["default", "baseline"], alpha="auto",
                     cache_dir=out / "cache", threads=1, log=lambda m: None)


def test_success_at_the_scene_scale_counts_5_cm_times_the_scale():
    """``evaluate``'s ``length_scale``: a pose 3 cm off is within 5 cm x 1 and not x 0.5; one 8 cm off
    only at x 2; a refused query never; the 5 cm figures do not change."""
    eye = np.eye(4)
    off = lambda cm: g.se3(np.eye(3), np.array([cm / 100, 0.0, 0.0]))  # noqa: E731
    res = [{"name": "a", "ok": True, "pose": off(3)}, {"name": "b", "ok": True, "pose": off(8)},
           {"name": "c", "ok": False, "pose": None}]
    gt = {"a": eye, "b": eye, "c": eye}
    for ls, full, prec in ((0.5, 0.0, 0.0), (1.0, 1 / 3, 0.5), (2.0, 2 / 3, 1.0)):
        m = evaluate(res, gt, length_scale=ls)
        assert m["success_scaled"] == pytest.approx(full) and m["precision_scaled"] == pytest.approx(prec)
        assert m["success_5cm_5deg"] == pytest.approx(1 / 3) and m["length_scale"] == ls
    assert "success_scaled" not in evaluate(res, gt)
    with pytest.raises(ValueError):
        evaluate(res, gt, length_scale=0.0)


def test_defaults_are_not_below_the_baseline_at_any_scale(suite_rows):
    """The generalization bar on the ci suite: at desk, room and hall scale, and on each walk, the
    default pose stage localizes at least as many queries within 5 cm / 5 deg as the plain
    baseline (RANSAC-Kabsch, no refinement, an inlier-count gate), and reports no more wrong ones."""
    by = {(r["protocol"], r["config"]): r for r in suite_rows}
    names = sorted({r["protocol"] for r in suite_rows if r["protocol"].split("-")[1] in ("loop", "rotation")})
    assert {n.split("-")[0] for n in names} == {"desk", "room", "hall"}
    for name in names:
        d, b = by[(name, "default")], by[(name, "baseline")]
        n = d["queries"]
        assert round(d["full"] * n) >= round(b["full"] * n), (name, d["full"], b["full"])
        wrong = lambda r: round(r["reported"] * n) - round(r["full"] * n)  # noqa: E731
        assert wrong(d) <= wrong(b), (name, wrong(d), wrong(b))


def test_covariance_covers_the_suite_errors(suite_rows):
    """Pooled over the nine ci protocols (three scales, three walks), the share of reported
    positions inside the 95 % ellipsoid of their covariance lies between 85 % and 99 % (issue 16)."""
    rows = [r for r in suite_rows if r["config"] == "default"]
    assert len(rows) == 9 and all("error" not in r for r in rows)
    n = sum(r["covariance_poses"] for r in rows)
    inside = sum(r["inside_95_position"] * r["covariance_poses"] for r in rows if r["covariance_poses"])
    assert n >= 50, [(r["protocol"], r["covariance_poses"]) for r in rows]
    assert 0.85 <= inside / n <= 0.99, [(r["protocol"], r["covariance_poses"], r["inside_95_position"]) for r in rows]


def test_superpoint_poses_at_a_low_inlier_ratio_are_reported(suite, tmp_path):
    """The gate's inlier ratio measures the descriptor as much as the pose: with the project's
    SuperPoint, ci-suite desk and room queries of several walks have 0.05-0.10 of their matched
    query keypoints among the inliers, and their feature poses are right; a gate at the 0.10 of
    before session 16 refused every one of them (BENCHMARKS.md "Session 16", "Session 22"). Which
    queries fall in that band moves with the engine's precision (bf16 where the CPU has it) and
    with the model, so every query of the two scales' six walks is tried and the band's poses are
    counted."""
    import rgbd_reloc.runtime as rt
    from rgbd_reloc.runtime.pose.config import PoseConfig
    from tolerances import SUCCESS_DEG, SUCCESS_M
    low = []
    for scale in ("desk", "room"):
        path = rt.build_map(suite / scale / "map", tmp_path / f"{scale}-sp.map", features="superpoint",
                            global_desc="hybrid", log=lambda m: None)
        loc = rt.Localizer.from_map(path)
        try:
            for walk in ("loop", "fast", "rotation"):
                for fr in open_frames(suite / scale / f"query-{walk}"):
                    r = loc.localize(*fr.rgbd(), fr.intrinsics)
                    if r.ok and r.method == "kabsch" and r.decision["inlier_ratio"] < 0.10:
                        assert r.decision["inlier_ratio"] >= PoseConfig().min_inlier_ratio, (walk, fr.name, r.decision)
                        low.append((f"{scale}-{walk}", fr.name, g.translation_error(r.pose, fr.pose),
                                    g.rotation_error_deg(r.pose, fr.pose)))
        finally:
            loc.close()
    assert len(low) >= 3 and len({w for w, *_ in low}) >= 2, low
    assert all(t < SUCCESS_M and d < SUCCESS_DEG for _, _, t, d in low), low
