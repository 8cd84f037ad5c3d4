"""reloc-run: relocalize every frame of a query directory in a map, and score it when it has ground truth.

  reloc-run QUERIES --map MAP_OR_FRAMES [--out DIR] [--features NAME] [--alpha 0.5|auto] [--topk 5]
                                       [--precision fp32|fp16|int8]
  reloc-run --demo                 the embedded demo scene: build its map, localize its queries, print the table
  reloc-run --live --map MAP       an OAK camera (depthai), frame by frame

MAP_OR_FRAMES is a map folder (reloc-map build) or a frame directory with poses, which is built into
a map on first use and cached (--cache-dir). DIR receives poses.txt (TUM lines of the localized
frames), results.jsonl (one line per frame as it is done; a rerun skips frames already there),
summary.json and, with --viz, match pictures and a top-down trajectory plot.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..frames import FrameFormatError, open_frames
from ..geometry import tum_line
from ..localizer import BACKENDS, DIVERSITY, GLOBAL_KINDS, Localizer, default_features, default_global
from ..mapfile import PRECISIONS, MapFormatError, MapMismatchError, build_map, read_header
from ..onnx_model import ENGINES
from ..metrics import evaluate, format_table
from ..pose import POSE_PRESETS, PoseConfig, pose_preset
from .common import progress

RUN_FORMAT = "rgbd-reloc-run/1"


def default_cache_dir() -> Path:
    base = os.environ.get("RELOC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "rgbd-reloc")
    return Path(base) / "maps"


def _fingerprint(root: Path) -> str:
    """What identifies a frame directory's content cheaply: its index and pose files, sizes and times."""
    h = hashlib.sha256(str(root.resolve()).encode())
    for name in ("frames.csv", "poses.txt", "meta.json", "intrinsics.json", "rgb.txt", "depth.txt",
                 "groundtruth.txt"):
        p = root / name
        if p.is_file():
            h.update(name.encode() + p.read_bytes())
    if not (root / "frames.csv").is_file() and not (root / "rgb.txt").is_file():  # 7-Scenes: list the files
        for p in sorted(root.glob("frame-*.pose.txt")):
            st = p.stat()
            h.update(f"{p.name}{st.st_size}{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _models_tag(features: str, global_desc: str, precision: str = "fp32") -> str:
    """Short hash of the installed ONNX models (of this precision) a map of these settings is built
    with, so that a cached map is rebuilt, not refused, after the models change."""
    from ..onnx_model import default_model_path, sha256_file
    kinds = ([features] if features in ("xfeat", "superpoint") else []) + \
        {"netvlad": ["global-rgb", "global-depth"], "hybrid": ["global-rgb"]}.get(global_desc, [])
    h = hashlib.sha256()
    for kind in kinds:
        try:
            h.update(sha256_file(default_model_path(kind, precision)).encode())
        except (FileNotFoundError, ValueError):
            h.update(b"missing")
    return h.hexdigest()[:8]


def resolve_map(map_arg, features: str | None, global_desc: str | None, cache_dir: Path,
                max_features: int = 2000, threads: int | None = None, log=print,
                precision: str | None = None) -> Path:
    """A map folder as it is, or a frame directory built into a cached map (reused when already built).

    A map is built with the ``precision`` ONNX variants (None: fp32); the cache key names the
    precision and hashes those models, so each precision has its own cached map."""
    p = Path(map_arg)
    if (p / "header.json").is_file():
        return p
    if not p.is_dir():
        raise FileNotFoundError(f"{p}: no such map folder or frame directory")
    open_frames(p)  # reports a malformed frame directory with the file at fault
    features = features or default_features()
    global_desc = global_desc or default_global()
    precision = precision or "fp32"
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; one of {', '.join(PRECISIONS)}")
    key = (f"{p.resolve().name}-{_fingerprint(p)}-{features}-{global_desc}-{max_features}-{precision}-"
           f"{_models_tag(features, global_desc, precision)}")
    out = Path(cache_dir) / key
    if (out / "header.json").is_file():
        try:
            read_header(out)
            log(f"map: cached {out}")
            return out
        except MapFormatError:
            pass
    log(f"map: building {out} from {p} ({features}, {global_desc}, {precision}); done once, then cached")
    out.parent.mkdir(parents=True, exist_ok=True)
    return build_map(p, out, features=features, global_desc=global_desc, max_features=max_features,
                     threads=threads, progress=progress, log=log, precision=precision)


def _read_results(path: Path) -> list[dict]:
    out = []
    if not path.is_file():
        return out
    with open(path) as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s:
                continue
            try:
                out.append(json.loads(s))
            except json.JSONDecodeError:
                # An interrupted run may leave a partial last line; anything else is damage.
                if n == sum(1 for _ in open(path)):
                    break
                raise ValueError(f"{path}:{n}: not a JSON line; move the file away to start over") from None
    return out


def run_queries(queries, map_path, out_dir, features: str | None = None, alpha="0.5", topk: int = 5,
                threads: int | None = None, viz_dir=None, limit: int | None = None,
                global_desc: str | None = None, cache_dir=None, refine: str | None = None,
                tum_camera: str | None = None, diversity=DIVERSITY, log=print, precision: str | None = None,
                engine: str = "auto", pose: str | PoseConfig = "default") -> dict:
    """Localize every query frame, writing results as they come; returns the summary (with metrics if GT).

    ``precision`` (fp32, fp16, int8; None: the map's) picks the ONNX model variants; ``engine``
    (auto, onnxruntime, openvino) runs them. ``pose``: a named pose configuration (``pose.pose_preset``:
    default or baseline) or a ``PoseConfig``; ``refine`` overrides its refinement."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = open_frames(queries, tum_camera=tum_camera)
    mpath = resolve_map(map_path, features, global_desc, Path(cache_dir or default_cache_dir()), threads=threads,
                        log=log, precision=precision)
    a = alpha if alpha == "auto" else float(alpha)
    t_load = time.perf_counter()
    conf = pose_preset(pose) if isinstance(pose, str) else pose
    if refine is not None:
        conf = replace(conf, refine=refine)
    loc = Localizer.from_map(mpath, features=features, alpha=a, topk=topk, threads=threads, pose_config=conf,
                             diversity=diversity, precision=precision, engine=engine)
    load_ms = (time.perf_counter() - t_load) * 1e3
    settings = {"format": RUN_FORMAT, "queries": str(Path(queries).resolve()), "map": str(Path(mpath).resolve()),
                "features": loc.map.header["features"]["backend"], "global": loc.map.header["global"]["type"],
                "precision": loc.precision, "engine": loc.engine, "alpha": a, "topk": int(topk), "refine": conf.refine,
                "pose": pose if isinstance(pose, str) else "custom",
                "diversity": None if diversity is None else [float(x) for x in diversity]}
    run_json = out / "run.json"
    if run_json.is_file():
        old = json.loads(run_json.read_text())
        old.setdefault("precision", "fp32")  # run folders from before the precision was recorded
        old.setdefault("engine", "onnxruntime")  # ... and the engine
        old.setdefault("pose", "default")  # ... and the pose configuration
        if old != settings:
            diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
            raise ValueError(f"{out}: holds the results of another run ({diff}); choose another --out")
    else:
        run_json.write_text(json.dumps(settings, indent=1) + "\n")
    res_path = out / "results.jsonl"
    done = {r["name"]: r for r in _read_results(res_path)}
    frames = list(src)[:limit] if limit else list(src)
    todo = [f for f in frames if f.name not in done]
    if done:
        log(f"resuming: {len(frames) - len(todo)} of {len(frames)} frames already in {res_path}")
    # Rewrite the file without a possibly torn last line before appending.
    with open(res_path, "w") as f:
        for r in done.values():
            f.write(json.dumps(r) + "\n")
    viz = None
    if viz_dir:
        from ..viz import match_image, write_png
        viz = Path(viz_dir)
    with open(res_path, "a") as f:
        for fr in progress(todo, desc="localize", total=len(todo)):
            rec = {"name": fr.name, "index": fr.index, "timestamp": fr.timestamp}
            try:
                r = loc.localize_frame(fr)
                rec.update(r.to_dict())
                if viz is not None and r.retrieved:
                    color, depth = fr.rgbd()
                    _viz_matches(loc, color, depth, fr.intrinsics, r, viz / f"{fr.name}.png", match_image,
                                 write_png)
            except (FrameFormatError, ValueError) as e:
                rec.update({"ok": False, "status": "error", "reason": str(e), "pose": None, "retrieved": []})
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done[fr.name] = rec
    results = [done[f.name] for f in frames if f.name in done]
    with open(out / "poses.txt", "w") as f:
        for r in results:
            if r.get("ok"):
                f.write(tum_line(r["timestamp"], np.asarray(r["pose"])) + "\n")
    summary = dict(settings)
    summary.update({"frames": len(results), "localized": sum(bool(r.get("ok")) for r in results),
                    "errors": sum(r.get("status") == "error" for r in results), "map_load_ms": round(load_ms, 1)})
    stages = sorted({k for r in results for k in r.get("timings_ms", {})})
    summary["timings_ms"] = {k: {"median": round(float(np.median(v)), 2), "mean": round(float(np.mean(v)), 2)}
                             for k in stages
                             for v in [[r["timings_ms"][k] for r in results if k in r.get("timings_ms", {})]]}
    reasons = {}
    for r in results:
        if not r.get("ok"):
            key = str(r.get("reason", "")).split("(")[0].strip()
            reasons[key] = reasons.get(key, 0) + 1
    summary["not_localized_reasons"] = reasons
    gt = {f.name: f.pose for f in frames if f.pose is not None}
    if gt:
        kf = {str(n): np.asarray(T) for n, T in zip(loc.map.names, loc.map.T_wc)}
        summary["metrics"] = evaluate(results, gt, kf)
        if viz is not None:
            from ..viz import trajectory_plot, write_png
            est = {r["name"]: np.asarray(r["pose"]) for r in results if r.get("ok")}
            img = trajectory_plot(gt, est, np.asarray(loc.map.T_wc)[:, :3, 3], title=Path(queries).name)
            write_png(viz / "trajectory.png", img)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    return summary


def _viz_matches(loc: Localizer, color, depth, intr, r, path, match_image, write_png, max_lines: int = 200) -> None:
    """Query vs its top retrieved keyframe: mutual-ratio matches (recomputed for the picture), green
    where the reported pose maps the query's 3D point within 5 cm of the keyframe's, red elsewhere."""
    from ..geometry import lift_keypoints, transform
    from ..matching import match_mutual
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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("queries", nargs="?", help="query frame directory (native, TUM RGB-D or 7-Scenes)")
    ap.add_argument("--map", help="map folder, or a frame directory with poses to build (and cache) a map from")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default: reloc-run-<queries folder name>; --demo: a temporary folder)")
    ap.add_argument("--features", choices=BACKENDS, default=None,
                    help="local features; must be the map's (default: the map's, or for a frame directory xfeat "
                         "when its model is installed, else sift)")
    ap.add_argument("--global", dest="global_desc", choices=GLOBAL_KINDS, default=None,
                    help="global descriptors when a map is built from frames: hybrid (NetVLAD RGB + depth "
                         "thumbnail; default when the ONNX RGB branch is installed), netvlad, thumbnail")
    ap.add_argument("--alpha", default="0.5", help="Net-AF weight of RGB in [0, 1], or 'auto' (default 0.5)")
    ap.add_argument("--topk", type=int, default=5, help="keyframes retrieved per query (default 5)")
    ap.add_argument("--precision", choices=PRECISIONS, default=None,
                    help="ONNX model variants (models/<stem>.<precision>.onnx); must be the map's "
                         "(default: the map's; fp32 when a map is built from frames)")
    ap.add_argument("--engine", choices=list(ENGINES), default="auto",
                    help="what runs the ONNX models: auto (default: OpenVINO's CPU runtime when the openvino extra "
                         "is installed, in bf16 where the CPU computes bf16 natively, else onnxruntime), onnxruntime, "
                         "openvino (the same files in f32; XFeat's network 20.3 against 36.2 ms for onnxruntime at two "
                         "threads on this project's Xeon), or openvino-bf16 (end to end 44.0 against 57.3 ms for "
                         "openvino there, the same full success but for one -nocolor query; BENCHMARKS.md)")
    ap.add_argument("--refine", choices=["none", "pnp", "icp", "pnp+icp"], default=None,
                    help="pose refinement after RANSAC (default: the pose stage's, PoseConfig.refine)")
    ap.add_argument("--pose", choices=POSE_PRESETS, default="default",
                    help="pose stage: default, or baseline (the plain pipeline: RANSAC-Kabsch, no refinement, no "
                         "depth-only fallback, a gate of the inlier count alone; for comparison)")
    ap.add_argument("--diversity", default=",".join(f"{x:g}" for x in DIVERSITY), metavar="METRES,DEGREES|none",
                    help="pass over retrieved keyframes this close to a better-ranked one (default %(default)s; "
                         "none: plain top-k)")
    ap.add_argument("--tum-camera", choices=["fr1", "fr2", "fr3"], default=None,
                    help="TUM queries without intrinsics.json: the published freiburg camera")
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N query frames")
    ap.add_argument("--viz", type=Path, default=None, help="write match pictures and trajectory.png here")
    ap.add_argument("--cache-dir", type=Path, default=None,
                    help=f"where maps built from frame directories are kept (default {default_cache_dir()})")
    ap.add_argument("--demo", action="store_true", help="run the embedded demo scene (no other input needed)")
    ap.add_argument("--live", action="store_true", help="localize an OAK camera's frames live (needs depthai)")
    ap.add_argument("--record", type=Path, default=None, help="with --live: also record the frames here")
    ap.add_argument("--replay", type=Path, default=None,
                    help="with --live: play this frame directory as if it were the camera (no device needed)")
    return ap


def _parse_diversity(text: str):
    if text.strip().lower() == "none":
        return None
    try:
        m, d = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--diversity must be METRES,DEGREES or none, got {text!r}") from None
    return (m, d)


def _check_alpha(text: str):
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"--alpha must be 'auto' or a number in [0, 1], got {text!r}")
    return text


def main(argv=None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    try:
        _check_alpha(a.alpha)
        if a.live:
            if not a.map:
                ap.error("--live needs --map")
            from ..live import run_live
            alpha = a.alpha if a.alpha == "auto" else float(a.alpha)
            if a.replay is None:  # no camera: say so within seconds, before building a map from frames
                from ..oak import OakError, require_device
                try:
                    require_device()
                except OakError as e:
                    print(f"reloc-run: error: {e}", file=sys.stderr)
                    return 2
            mpath = resolve_map(a.map, a.features, a.global_desc, Path(a.cache_dir or default_cache_dir()),
                                threads=a.threads, log=log, precision=a.precision)
            return int(run_live(mpath, out_dir=a.out, record_dir=a.record, replay=a.replay, max_frames=a.limit,
                                features=a.features, alpha=alpha, topk=a.topk, threads=a.threads,
                                precision=a.precision) or 0)
        if a.demo:
            from ..demo import demo_dir
            root = Path(demo_dir())
            queries, map_arg = root / "query", root / "map"
            out = a.out or Path(tempfile.mkdtemp(prefix="reloc-demo-"))
        else:
            if not a.queries or not a.map:
                ap.error("give QUERIES and --map (or --demo, or --live --map)")
            queries, map_arg = Path(a.queries), a.map
            out = a.out or Path(f"reloc-run-{Path(queries).resolve().name}")
        s = run_queries(queries, map_arg, out, features=a.features, alpha=a.alpha, topk=a.topk, threads=a.threads,
                        viz_dir=a.viz, limit=a.limit, global_desc=a.global_desc, cache_dir=a.cache_dir,
                        refine=None if a.refine is None else ("" if a.refine == "none" else a.refine),
                        tum_camera=a.tum_camera, diversity=_parse_diversity(a.diversity), log=log,
                        precision=a.precision, engine=a.engine, pose=a.pose)
    except (FrameFormatError, MapFormatError, MapMismatchError, ValueError, FileNotFoundError, FileExistsError) as e:
        print(f"reloc-run: error: {e}", file=sys.stderr)
        return 2
    print(f"{s['localized']} of {s['frames']} frames localized; results in {out}")
    t = s.get("timings_ms", {}).get("total")
    if t:
        print(f"time per frame: median {t['median']:.0f} ms, mean {t['mean']:.0f} ms")
    if "metrics" in s:
        label = (f"{Path(queries).resolve().parent.name}/{Path(queries).name} {s['features']} {s['precision']} "
                 f"alpha={s['alpha']}")
        print(format_table([(label, s["metrics"])]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
