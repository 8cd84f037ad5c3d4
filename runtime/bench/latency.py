"""End-to-end latency of the Localizer per stage, one configuration per child process, side by side.

Each configuration (feature backend, threads, engine, parallel stages, alpha, top-k, model precision)
runs in its own Python process so that its thread settings and its peak resident memory are its own.
The parent runs them in ``rounds``: in each round every configuration, one after the other, takes its
share of the queries (every ``rounds``-th), so that a change of the machine's speed during the run
falls on every configuration alike. It tabulates medians, p90s and ratios over all the rounds, the
map's size on disk and load time (also per 1000 keyframes) and the peak RSS.

``memory_breakdown`` (``python -m rgbd_reloc.runtime.bench.latency memory QUERIES --map MAP``) says
where the resident memory goes: the process's RSS after the imports, after the three ONNX sessions,
after opening the map, after building the Localizer and after localizing the queries.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ..core.log import emitter

STAGE_ORDER = ("decode", "global_rgb_wait", "global_rgb", "global_depth", "retrieval", "local_features", "views",
               "pose_prep", "local_features_wait", "pose", "total")


def rss_mib() -> dict:
    """Resident memory of this process now (MiB): total, anonymous, file-backed, and the peak so far."""
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
                    out[{"VmRSS": "rss", "RssAnon": "anon", "RssFile": "file", "VmHWM": "peak"}[key]] = \
                        round(int(rest.split()[0]) / 1024.0, 1)
    except OSError:  # not Linux: the peak is all getrusage knows
        pass
    out.setdefault("peak", round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1))
    return out


def map_disk_bytes(map_path) -> int:
    return sum(p.stat().st_size for p in Path(map_path).iterdir() if p.is_file())


def drop_page_cache(map_path) -> bool:
    """Ask the kernel to drop the map files' pages from the page cache (a cold open); False if it cannot."""
    if not hasattr(os, "posix_fadvise"):
        return False
    for p in Path(map_path).iterdir():
        if p.is_file():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)
    return True


def _percentiles(xs) -> dict:
    a = np.asarray(xs, dtype=np.float64)
    return {"median": round(float(np.median(a)), 2), "p90": round(float(np.percentile(a, 90)), 2),
            "mean": round(float(a.mean()), 2), "max": round(float(a.max()), 2)}


# The LocalizerConfig fields a latency configuration may set (the rest keep their defaults).
CONFIG_FIELDS = ("features", "threads", "alpha", "topk", "precision", "engine", "parallel")


def run_one(queries: str, map_path: str, config: dict, limit: int, warmup: int = 3, part: int = 0,
            parts: int = 1) -> dict:
    """Measure one configuration (``LocalizerConfig`` fields, as JSON) in this process (called in
    the child), on share ``part`` of ``parts`` of the ``limit`` queries; ``stages_raw`` keeps every
    query's stage times."""
    import cv2

    from ..config import LocalizerConfig
    from ..io.frames import open_frames
    from ..localizer import Localizer
    from ..map.format import load_map
    conf = LocalizerConfig(**config)
    threads = conf.threads
    if threads:
        cv2.setNumThreads(int(threads))
    rss_start = rss_mib()
    t = time.perf_counter()
    load_map(map_path)
    map_load_ms = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    loc = Localizer.from_map(map_path, conf)
    load_ms = (time.perf_counter() - t) * 1e3
    rss_loaded = rss_mib()
    src = open_frames(queries)
    frames = [src[i] for i in np.linspace(0, len(src) - 1, min(limit, len(src))).round().astype(int)]
    frames = frames[int(part)::max(int(parts), 1)]
    stages: dict[str, list] = {}
    ok = 0
    warm = frames[:warmup]
    for n, fr in enumerate(warm + frames):
        # decode included: Localizer.localize_frame times it, and overlaps it with the features
        # when the stages run in parallel
        res = loc.localize_frame(fr)
        if n < len(warm):
            continue
        ok += bool(res.ok)
        tm = dict(res.timings)
        for k, v in tm.items():
            stages.setdefault(k, []).append(v)
    total = np.asarray(stages["total"])
    K = len(loc.map)
    size = map_disk_bytes(map_path)
    rss_end = rss_mib()
    loc.close()
    return {"features": loc.extractor.name, "global": loc.map.header["global"]["type"], "threads": threads,
            "alpha": conf.alpha, "topk": conf.topk, "precision": loc.map.header.get("precision", "fp32"),
            "engine": loc.engine, "parallel": loc.parallel,
            "queries": len(frames), "localized": ok, "map_keyframes": K,
            "map_load_ms": round(map_load_ms, 1), "localizer_load_ms": round(load_ms, 1),
            "map_load_ms_per_1000_keyframes": round(map_load_ms * 1000.0 / max(K, 1), 1),
            "map_bytes": size, "map_mb_per_1000_keyframes": round(size / 1e6 * 1000.0 / max(K, 1), 1),
            "queries_per_s": round(1000.0 / float(total.mean()), 2),
            "rss_mib": {"start": rss_start, "localizer_loaded": rss_loaded, "end": rss_end},
            "peak_rss_mib": rss_end["peak"],  # VmHWM: ru_maxrss would carry the parent's peak over fork+exec
            "stages_ms": {k: _percentiles(v) for k, v in stages.items()},
            "stages_raw": {k: [round(float(x), 3) for x in v] for k, v in stages.items()}}


def memory_breakdown(queries: str, map_path: str, precision: str | None = None, limit: int = 20,
                     threads: int | None = None, alpha="auto", topk: int = 5, view_cache: int | None = None,
                     cold: bool = False) -> dict:
    """Where this process's resident memory goes, stage by stage (run it in a fresh process).

    Builds what ``Localizer.from_map`` builds, one piece at a time, and reads the RSS after each:
    the imports, the three ONNX sessions, the map opened (memory-mapped), the Localizer built over
    it (search index, keyframe views), the first query (onnxruntime's buffers) and ``limit`` queries.
    With ``cold`` the map's pages are dropped from the page cache first, so that the open and the
    first query read it from the disk.
    """
    stages = [("python + numpy", rss_mib())]
    import cv2  # noqa: F401
    import onnxruntime  # noqa: F401

    from .. import localizer as L
    from ..io.frames import open_frames
    from ..map.format import check_compatible, load_map, read_header
    stages.append(("imports (cv2, onnxruntime, runtime)", rss_mib()))
    h = read_header(map_path)
    kw = {} if precision is None else {"precision": precision}
    extractor = L.map_local_extractor(h, threads=threads, **kw)
    g_rgb, g_dep = L.make_global_descriptors(h["global"]["type"], threads=threads, extractor=extractor, **kw)
    stages.append(("3 ONNX sessions", rss_mib()))
    dropped = drop_page_cache(map_path) if cold else False
    t = time.perf_counter()
    rmap = load_map(map_path)
    map_load_ms = (time.perf_counter() - t) * 1e3
    check_compatible(h, map_path, extractor.describe(), g_rgb.describe(), g_dep.describe())
    stages.append(("map opened (load_map)", rss_mib()))
    t = time.perf_counter()
    lkw = {} if view_cache is None else {"view_cache": view_cache}
    loc = L.Localizer(rmap, extractor, g_rgb, g_dep, alpha=alpha, topk=topk, **lkw)
    init_ms = (time.perf_counter() - t) * 1e3
    stages.append(("Localizer built (index, views)", rss_mib()))
    src = open_frames(queries)
    frames = [src[i] for i in np.linspace(0, len(src) - 1, min(limit, len(src))).round().astype(int)]
    ok = 0
    query_ms = []
    for n, fr in enumerate(frames):
        color, depth = fr.color(), fr.depth()
        t = time.perf_counter()
        ok += bool(loc.localize(color, depth, src.intrinsics).ok)
        query_ms.append((time.perf_counter() - t) * 1e3)
        if n == 0:
            stages.append(("first query", rss_mib()))
    stages.append((f"after {len(frames)} queries", rss_mib()))
    K = len(rmap)
    size = map_disk_bytes(map_path)
    return {"map": str(map_path), "map_keyframes": K, "precision": rmap.header.get("precision", "fp32"),
            "queries": len(frames), "localized": ok, "map_bytes": size,
            "map_mb_per_1000_keyframes": round(size / 1e6 * 1000.0 / max(K, 1), 1),
            "map_load_ms": round(map_load_ms, 1), "localizer_init_ms": round(init_ms, 1), "cold": dropped,
            "first_query_ms": round(query_ms[0], 1) if query_ms else None,
            "median_query_ms": round(float(np.median(query_ms)), 1) if query_ms else None,
            "views_cached": len(getattr(loc, "_views", getattr(loc, "views", []))),
            "stages": [{"stage": name, **r} for name, r in stages],
            "peak_rss_mib": rss_mib()["peak"]}


def breakdown_table(b: dict) -> str:
    """Markdown: RSS after each stage and what the stage added."""
    out = ["| stage | RSS MiB | + MiB | anon | file | peak |", "|---|---|---|---|---|---|"]
    last = 0.0
    for s in b["stages"]:
        out.append(f"| {s['stage']} | {s.get('rss', '')} | {s.get('rss', 0) - last:+.1f} | {s.get('anon', '')} | "
                   f"{s.get('file', '')} | {s['peak']} |")
        last = s.get("rss", 0.0)
    return "\n".join(out)


def _merge_rounds(parts: list[dict]) -> dict:
    """One configuration's rounds as one row: stage times pooled, counts summed, the worst peak."""
    row = dict(parts[0])
    raw: dict[str, list] = {}
    for p in parts:
        for k, v in p["stages_raw"].items():
            raw.setdefault(k, []).extend(v)
    row["stages_raw"] = raw
    row["stages_ms"] = {k: _percentiles(v) for k, v in raw.items()}
    row["queries"] = sum(p["queries"] for p in parts)
    row["localized"] = sum(p["localized"] for p in parts)
    row["rounds"] = len(parts)
    row["peak_rss_mib"] = max(p["peak_rss_mib"] for p in parts)
    for k in ("map_load_ms", "localizer_load_ms", "map_load_ms_per_1000_keyframes"):
        row[k] = round(float(np.median([p[k] for p in parts])), 1)
    row["queries_per_s"] = round(1000.0 / float(np.mean(raw["total"])), 2)
    return row


def run_configs(queries, map_for: dict, configs: list[dict], limit: int = 100, log=None,
                rounds: int = 1) -> list[dict]:
    """Run each configuration in child processes, ``rounds`` times interleaved (module doc);
    ``map_for[(features, precision, global)]`` (or ``map_for[(features, precision)]``, or
    ``map_for[features]``) is the map folder to use."""
    log = emitter(log, "bench")
    rounds = max(int(rounds), 1)
    parts: list[list[dict]] = [[] for _ in configs]
    for rnd in range(rounds):
        for i, c in enumerate(configs):
            key = (c["features"], c.get("precision") or "fp32")
            mp = map_for.get((*key, c.get("global")), map_for.get(key, map_for.get(c["features"])))
            spec = {"queries": str(queries), "map_path": str(mp), "limit": limit, "part": rnd, "parts": rounds,
                    "config": {k: c[k] for k in CONFIG_FIELDS if c.get(k) is not None}}
            env = dict(os.environ)
            if c.get("threads"):
                for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                    env[var] = str(c["threads"])
            log(f"latency{f' round {rnd + 1}/{rounds}' if rounds > 1 else ''}: {c} ...")
            r = subprocess.run([sys.executable, "-m", "rgbd_reloc.runtime.bench.latency", json.dumps(spec)],
                               capture_output=True, text=True, env=env)
            if r.returncode != 0:
                raise RuntimeError(f"latency run {c} failed:\n{r.stderr[-3000:]}")
            parts[i].append(json.loads(r.stdout.strip().splitlines()[-1]))
    rows = [_merge_rounds(p) for p in parts]
    for row in rows:
        st = row["stages_ms"]
        log(f"  {row['features']} {row['engine']} {row['precision']} threads={row['threads'] or 'all'} "
            f"parallel={row['parallel']}: total median {st['total']['median']} ms, p90 {st['total']['p90']} ms, "
            f"{row['localized']}/{row['queries']} localized, peak RSS {row['peak_rss_mib']} MiB, "
            f"map {row['map_keyframes']} keyframes, {row['map_mb_per_1000_keyframes']} MB and "
            f"{row['map_load_ms_per_1000_keyframes']} ms to open per 1000 keyframes")
    return rows


def stage_table(rows: list[dict]) -> str:
    """Markdown: the CPU, then one row per configuration: median (p90) ms per stage, the total per
    frame as median / mean / p90 / max, and the ratio to the first."""
    from ..core.cpu import cpu_model
    stages = [s for s in STAGE_ORDER if any(s in r["stages_ms"] for r in rows)]
    head = (["features", "global", "engine", "precision", "threads", "parallel"] + stages
            + ["total median / mean / p90 / max"]
            + ["q/s", "x first", "peak RSS MiB", "keyframes", "map MB /1k kf", "map load ms /1k kf", "localized"])
    out = [f"CPU: {cpu_model()}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = rows[0]["stages_ms"]["total"]["median"] if rows else 1.0
    for r in rows:
        st = r["stages_ms"]
        cells = [r["features"], r.get("global", ""), r.get("engine", "onnxruntime"), r.get("precision", "fp32"),
                 str(r["threads"] or "all"), "yes" if r.get("parallel") else "no"]
        cells += [f"{st[s]['median']} ({st[s]['p90']})" if s in st else "" for s in stages]
        t = st["total"]
        cells.append(" / ".join(f"{t.get(k, float('nan')):.1f}" for k in ("median", "mean", "p90", "max")))
        cells += [str(r["queries_per_s"]), f"{st['total']['median'] / base:.2f}", str(r["peak_rss_mib"]),
                  str(r.get("map_keyframes", "")), str(r.get("map_mb_per_1000_keyframes", "")),
                  str(r.get("map_load_ms_per_1000_keyframes", "")), f"{r['localized']}/{r['queries']}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _main(argv: list[str]) -> int:
    if argv and argv[0] == "memory":
        import argparse
        ap = argparse.ArgumentParser(prog="python -m rgbd_reloc.runtime.bench.latency memory",
                                     description=memory_breakdown.__doc__)
        ap.add_argument("queries")
        ap.add_argument("--map", required=True)
        ap.add_argument("--precision", default=None, choices=["fp32", "fp16", "int8"])
        ap.add_argument("--limit", type=int, default=20)
        ap.add_argument("--threads", type=int, default=None)
        ap.add_argument("--alpha", default="auto", type=lambda s: s if s == "auto" else float(s))
        ap.add_argument("--topk", type=int, default=5)
        ap.add_argument("--view-cache", type=int, default=None)
        ap.add_argument("--cold", action="store_true", help="drop the map's pages from the page cache first")
        ap.add_argument("--json", default=None)
        a = ap.parse_args(argv[1:])
        b = memory_breakdown(a.queries, a.map, precision=a.precision, limit=a.limit, threads=a.threads,
                             alpha=a.alpha, topk=a.topk, view_cache=a.view_cache, cold=a.cold)
        print(breakdown_table(b))
        print(f"peak RSS {b['peak_rss_mib']} MiB; map {b['map_keyframes']} keyframes, {b['map_bytes'] / 1e6:.1f} MB "
              f"({b['map_mb_per_1000_keyframes']} MB per 1000), opened in {b['map_load_ms']} ms"
              f"{' (cold page cache)' if b['cold'] else ''}, Localizer built in {b['localizer_init_ms']} ms; "
              f"first query {b['first_query_ms']} ms, median {b['median_query_ms']} ms; "
              f"{b['localized']}/{b['queries']} localized")
        if a.json:
            Path(a.json).write_text(json.dumps(b, indent=1) + "\n")
        return 0
    spec = json.loads(argv[0])
    print(json.dumps(run_one(**spec)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
