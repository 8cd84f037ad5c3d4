"""End-to-end latency of the Localizer per stage, one configuration per child process, side by side.

Each configuration (feature backend, threads, alpha, top-k) runs in its own Python process so that
its thread settings and its peak resident memory are its own; the parent runs them one after the
other on the same queries and tabulates medians, p90s and ratios.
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

STAGE_ORDER = ("decode", "global_rgb", "global_depth", "retrieval", "local_features", "pose", "total")


def _percentiles(xs) -> dict:
    a = np.asarray(xs, dtype=np.float64)
    return {"median": round(float(np.median(a)), 2), "p90": round(float(np.percentile(a, 90)), 2)}


def run_one(queries: str, map_path: str, features: str | None, threads: int | None, alpha, topk: int,
            limit: int, warmup: int = 3) -> dict:
    """Measure one configuration in this process (called in the child)."""
    import cv2

    from .frames import open_frames
    from .localizer import Localizer
    from .mapfile import load_map
    if threads:
        cv2.setNumThreads(int(threads))
    t = time.perf_counter()
    load_map(map_path)
    map_load_ms = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    loc = Localizer.from_map(map_path, features=features, alpha=alpha, topk=topk, threads=threads)
    load_ms = (time.perf_counter() - t) * 1e3
    src = open_frames(queries)
    frames = [src[i] for i in np.linspace(0, len(src) - 1, min(limit, len(src))).round().astype(int)]
    stages: dict[str, list] = {}
    ok = 0
    for n, fr in enumerate(frames[:warmup] + frames):
        t = time.perf_counter()
        color, depth = fr.color(), fr.depth()
        decode = (time.perf_counter() - t) * 1e3
        res = loc.localize(color, depth, src.intrinsics)
        if n < warmup:
            continue
        ok += bool(res.ok)
        tm = dict(res.timings)
        tm["decode"] = decode
        tm["total"] = tm.get("total", 0.0) + decode
        for k, v in tm.items():
            stages.setdefault(k, []).append(v)
    total = np.asarray(stages["total"])
    return {"features": loc.extractor.name, "threads": threads, "alpha": alpha, "topk": topk,
            "queries": len(frames), "localized": ok, "map_keyframes": len(loc.map),
            "map_load_ms": round(map_load_ms, 1), "localizer_load_ms": round(load_ms, 1),
            "queries_per_s": round(1000.0 / float(total.mean()), 2),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            "stages_ms": {k: _percentiles(v) for k, v in stages.items()}}


def run_configs(queries, map_for: dict, configs: list[dict], limit: int = 100, log=print) -> list[dict]:
    """Run each configuration in a child process; ``map_for[features]`` is the map folder to use."""
    rows = []
    for c in configs:
        spec = {"queries": str(queries), "map_path": str(map_for[c["features"]]), "features": c["features"],
                "threads": c.get("threads"), "alpha": c.get("alpha", 0.5), "topk": c.get("topk", 5),
                "limit": limit}
        env = dict(os.environ)
        if c.get("threads"):
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                env[var] = str(c["threads"])
        log(f"latency: {c} ...")
        r = subprocess.run([sys.executable, "-m", "rgbd_reloc.runtime.bench_latency", json.dumps(spec)],
                           capture_output=True, text=True, env=env)
        if r.returncode != 0:
            raise RuntimeError(f"latency run {c} failed:\n{r.stderr[-3000:]}")
        row = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(row)
        st = row["stages_ms"]
        log(f"  total median {st['total']['median']} ms, p90 {st['total']['p90']} ms, "
            f"{row['localized']}/{row['queries']} localized, peak RSS {row['peak_rss_mib']} MiB")
    return rows


def stage_table(rows: list[dict]) -> str:
    """Markdown: one row per configuration, median (p90) ms per stage, and the ratio to the first."""
    stages = [s for s in STAGE_ORDER if any(s in r["stages_ms"] for r in rows)]
    head = ["features", "threads"] + stages + ["q/s", "x first", "peak RSS MiB", "localized"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = rows[0]["stages_ms"]["total"]["median"] if rows else 1.0
    for r in rows:
        st = r["stages_ms"]
        cells = [r["features"], str(r["threads"] or "all")]
        cells += [f"{st[s]['median']} ({st[s]['p90']})" if s in st else "" for s in stages]
        cells += [str(r["queries_per_s"]), f"{st['total']['median'] / base:.2f}", str(r["peak_rss_mib"]),
                  f"{r['localized']}/{r['queries']}"]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    spec = json.loads(sys.argv[1])
    print(json.dumps(run_one(**spec)))
