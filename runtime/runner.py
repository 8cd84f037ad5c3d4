"""reloc-run's step: relocalize every frame of a query directory into a results folder."""
from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .config import LocalizerConfig, localizer_config
from .core.errors import InputError, RelocError
from .core.geometry import tum_line
from .core.jsonfile import read_json
from .core.log import emitter
from .core.progress import progress
from .core.stop import StopFlag
from .eval.metrics import evaluate
from .io.frames import open_frames
from .localizer import Localizer
from .mapping.cache import default_cache_dir, resolve_map

RUN_FORMAT = "rgbd-reloc-run/1"


def _read_results(path: Path) -> list[dict]:
    return list(_iter_results(path))


def _iter_results(path: Path):
    """The records of a results.jsonl one by one (a torn last line is dropped, other damage refused)."""
    if not path.is_file():
        return
    with open(path, errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s:
                continue
            try:
                rec = json.loads(s)
            except (json.JSONDecodeError, UnicodeDecodeError):
                # An interrupted run may leave a partial last line; anything else is damage.
                if n == sum(1 for _ in open(path, errors="replace")):
                    break
                raise RelocError(f"{path}:{n}: not a JSON line; move the file away to start over") from None
            if not isinstance(rec, dict) or not isinstance(rec.get("name"), str):
                raise RelocError(f"{path}:{n}: not a frame's record (an object with its name); move the file "
                                 "away to start over")
            yield rec


def run_queries(queries, map_path, out_dir, config: LocalizerConfig | None = None, *, viz_dir=None,
                limit: int | None = None, cache_dir=None, tum_camera: str | None = None, log=None,
                bag: dict | None = None, **changes) -> dict:
    """Localize every query frame, writing results as they come; returns the summary (with metrics if GT).

    ``config`` (None: ``LocalizerConfig()``) with ``changes`` applied field by field
    (``LocalizerConfig.updated``: ``pose`` may be a preset name, ``refine`` changes its refinement).
    ``map_path``: a map folder, or a frame directory with poses built into a cached map
    (``mapping.cache.resolve_map``, in ``cache_dir``). A rerun into the same ``out_dir`` skips the
    frames already there and retries those whose record is an error (a frame that could not be
    read or was refused), not those "not localized". ``out_dir`` is created only once the queries,
    the map and the models are known good, and is locked while the run writes it. Ctrl-C stops
    after the current frame (``summary["stopped"]``); a second one aborts. ``queries`` and
    ``map_path`` may be ROS 2 bags (``io.rosbag``, read with the options in ``bag``); a bag read
    with a body frame gives the camera's place on the robot (``camera_in_body``) where the
    configuration has none."""
    config = localizer_config(config, **changes)
    log = emitter(log, "runner")
    if limit is not None and int(limit) < 1:
        raise InputError(f"limit must be at least 1 (or None: every frame), got {limit}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another --out")
    src = open_frames(queries, tum_camera=tum_camera, bag=bag)
    from_bag = src.root / "bag.json"
    if config.camera_in_body is None and from_bag.is_file():
        info = read_json(from_bag, InputError)
        if info.get("camera_in_body"):
            config = replace(config, camera_in_body=tuple(float(x) for x in info["camera_in_body"]))
            log(f"the camera in {info.get('body_frame')}: {' '.join(info['camera_in_body'])} (from the bag)")
    mpath = resolve_map(map_path, config.features, config.global_desc, Path(cache_dir or default_cache_dir()),
                        max_features=config.max_features or 2000, threads=config.threads, log=log,
                        precision=config.precision, engine=config.engine,
                        bag=None if bag is None else {**bag, "body_frame": None})   # the map needs the camera's poses only
    t_load = time.perf_counter()
    loc = Localizer.from_map(mpath, config)
    load_ms = (time.perf_counter() - t_load) * 1e3
    log(loc.describe_runtime())
    diversity = config.diversity
    settings = {"format": RUN_FORMAT, "queries": str(Path(queries).resolve()), "map": str(Path(mpath).resolve()),
                "features": loc.map.header["features"]["backend"], "global": loc.map.header["global"]["type"],
                "precision": loc.precision, "engine": loc.engine, "alpha": config.alpha, "topk": int(config.topk),
                "refine": config.pose.refine, "pose": config.pose_name,
                "diversity": None if diversity is None else [float(x) for x in diversity],
                "camera_in_body": None if config.camera_in_body is None else list(config.camera_in_body)}
    out.mkdir(parents=True, exist_ok=True)
    with _RunLock(out), StopFlag() as stop:
        return _run(loc, src, out, settings, load_ms, limit, viz_dir, stop, log, queries)


def _run(loc: Localizer, src, out: Path, settings: dict, load_ms: float, limit, viz_dir, stop, log, queries) -> dict:
    run_json = out / "run.json"
    if run_json.is_file():
        old = read_json(run_json, InputError)
        old.setdefault("precision", "fp32")  # run folders from before the precision was recorded
        old.setdefault("engine", "onnxruntime")  # ... and the engine
        old.setdefault("pose", "default")  # ... and the pose configuration
        old.setdefault("camera_in_body", None)  # ... and the camera's place on the robot
        if old != settings:
            diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
            raise InputError(f"{out}: holds the results of another run ({diff}); choose another --out")
    else:
        run_json.write_text(json.dumps(settings, indent=1) + "\n")
    res_path = out / "results.jsonl"
    earlier = _read_results(res_path)
    done = {r["name"]: r for r in earlier if r.get("status") != "error"}     # errors are tried again
    retried = len({r["name"] for r in earlier} - set(done))
    frames = list(src)[:limit] if limit else list(src)
    todo = [f for f in frames if f.name not in done]
    if done or retried:
        log(f"resuming: {len(frames) - len(todo)} of {len(frames)} frames already in {res_path}"
            + (f"; {retried} that errored are tried again" if retried else ""))
    # Rewrite the file without a possibly torn last line (and without the errors) before appending.
    with open(res_path, "w") as f:
        for r in done.values():
            f.write(json.dumps(r) + "\n")
    del earlier
    done = set(done)                    # records stay on disk: memory does not grow with the run
    viz = None
    if viz_dir:
        from .eval.viz import match_image, write_png
        viz = Path(viz_dir)
    t_loop, n_loop = time.perf_counter(), 0
    with open(res_path, "a") as f:
        for fr in progress(todo, desc="localize", total=len(todo)):
            if stop():
                break
            rec = {"name": fr.name, "index": fr.index, "timestamp": fr.timestamp}
            try:
                r = loc.localize_frame(fr)
                rec.update(r.to_dict())
                if viz is not None and r.retrieved:
                    color, depth = fr.rgbd()
                    _viz_matches(loc, color, depth, fr.intrinsics, r, viz / f"{fr.name}.png", match_image,
                                 write_png)
            except (RelocError, OSError) as e:  # a frame that cannot be read or is refused: recorded
                rec.update({"ok": False, "status": "error", "reason": str(e), "pose": None, "retrieved": []})
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done.add(fr.name)
            n_loop += 1
    loop_ms = (time.perf_counter() - t_loop) * 1e3
    results, stage_times = _summary_records(res_path, [f.name for f in frames if f.name in done])
    with open(out / "poses.txt", "w") as f:
        for r in results:
            if r.get("ok"):
                f.write(tum_line(r["timestamp"], np.asarray(r["pose"])) + "\n")
    body = [r for r in results if r.get("ok") and r.get("body_pose") is not None]
    if body:                            # the robot's poses (camera_in_body), beside the camera's
        with open(out / "body_poses.txt", "w") as f:
            for r in body:
                f.write(tum_line(r["timestamp"], np.asarray(r["body_pose"])) + "\n")
    summary = dict(settings)
    summary.update({"frames": len(results), "localized": sum(bool(r.get("ok")) for r in results),
                    "errors": sum(r.get("status") == "error" for r in results), "map_load_ms": round(load_ms, 1),
                    "stopped": bool(stop()), "first_error": next((r.get("reason", "") for r in results
                                                                  if r.get("status") == "error"), None)})
    summary["timings_ms"] = {k: {"median": round(float(np.median(v)), 2), "mean": round(float(np.mean(v)), 2),
                                 "p90": round(float(np.percentile(v, 90)), 2), "max": round(float(np.max(v)), 2)}
                             for k, v in sorted(stage_times.items())}
    # the loop's own wall clock per frame of this run (reading, localizing, writing results.jsonl):
    # what a caller waits per frame, against the frames' own ``total`` (from the decode to the pose)
    summary["wall_ms_per_frame"] = round(loop_ms / n_loop, 2) if n_loop else None
    reasons = {}
    for r in results:
        if not r.get("ok"):
            key = str(r.get("reason", "")).split("(")[0].strip()
            reasons[key] = reasons.get(key, 0) + 1
    summary["not_localized_reasons"] = reasons
    gt = {f.name: f.pose for f in frames if f.pose is not None}
    if gt:
        kf = {str(n): np.asarray(T) for n, T in zip(loc.map.names, loc.map.T_wc)}
        # the map's scale as the pose stage took it: 5 cm x it is the same accuracy relative to the scene
        summary["metrics"] = evaluate(results, gt, kf, length_scale=loc.map_scale)
        if viz is not None:
            from .eval.viz import trajectory_plot, write_png
            est = {r["name"]: np.asarray(r["pose"]) for r in results if r.get("ok")}
            img = trajectory_plot(gt, est, np.asarray(loc.map.T_wc)[:, :3, 3], title=Path(queries).name)
            write_png(viz / "trajectory.png", img)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary


def _viz_matches(loc: Localizer, color, depth, intr, r, path, match_image, write_png, max_lines: int = 200) -> None:
    """Query vs its top retrieved keyframe: mutual-ratio matches (recomputed for the picture), green
    where the reported pose maps the query's 3D point within 5 cm of the keyframe's, red elsewhere."""
    from .core.geometry import lift_keypoints, transform
    from .pose.matching import match_mutual
    k = loc.map.index_of(r.retrieved[0])
    fq = loc.extractor(color)
    fk = loc.map.features(k)
    m = np.asarray(match_mutual(fq, fk, ratio=loc.pose_config.ratio_binary if fq.binary else loc.pose_config.ratio))
    m = m.reshape(-1, 2)[:max_lines]
    good = np.zeros(len(m), bool)
    if r.ok and depth is not None and len(m):
        pq, vq = lift_keypoints(fq.keypoints[m[:, 0]], depth, intr)
        pk, vk = loc.map.points(k)
        d = np.linalg.norm(transform(r.pose, pq) - pk[m[:, 1]], axis=1)
        good = vq & vk[m[:, 1]] & (d < 0.05)
    small = np.asarray(loc.map.color_small[k])
    s = small.shape[1] / loc.map.intrinsics.width
    title = (f"{r.status}{': ' + r.reason[:60] if r.reason else ''} | {r.method} inliers {r.inliers} | "
             f"alpha {r.alpha:.2f} | top-1 {r.retrieved[0]} | green: consistent with the pose")
    img = match_image(color, small, fq.keypoints[m[:, 0]] if len(m) else np.zeros((0, 2)),
                      fk.keypoints[m[:, 1]] * s if len(m) else np.zeros((0, 2)), inlier=good, title=title)
    write_png(path, img)


def _summary_records(path: Path, names: list[str]) -> tuple[list[dict], dict]:
    """The records of ``names`` (in that order) as the summary needs them, read back from
    results.jsonl: status, reason, pose, the first five retrieved keyframes; and every stage's
    times, in frame order. The full records are not kept: a long run's memory stays flat."""
    want = set(names)
    slim, stage_times = {}, {}
    for r in _iter_results(path):
        if r["name"] not in want:
            continue
        slim[r["name"]] = {"name": r["name"], "timestamp": r.get("timestamp"), "ok": r.get("ok"),
                           "status": r.get("status"), "reason": r.get("reason", ""),
                           "pose": np.asarray(r["pose"], dtype=np.float64) if r.get("ok") else None,
                           "body_pose": r.get("body_pose") if r.get("ok") else None,
                           "retrieved": list(r.get("retrieved", []))[:5], "timings_ms": r.get("timings_ms", {})}
    results = [slim[n] for n in names if n in slim]
    for r in results:
        for k, v in r.pop("timings_ms").items():
            stage_times.setdefault(k, []).append(v)
    return results, stage_times


class _RunLock:
    """An exclusive lock on a run folder (``.lock``, holding the writer's pid) while a run writes it:
    a second run on the same folder is refused with the holder's pid instead of computing every
    frame again beside it. The lock goes with the process (flock), so a killed run leaves none."""

    def __init__(self, out: Path):
        self.path = Path(out) / ".lock"
        self._f = None

    def __enter__(self):
        import fcntl
        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise InputError(f"{self.path.parent}: another run (pid {holder}) is writing here; wait for it "
                             "or choose another --out") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._f = f
        return self

    def __exit__(self, *exc):
        if self._f is not None:
            self.path.unlink(missing_ok=True)
            self._f.close()
            self._f = None
