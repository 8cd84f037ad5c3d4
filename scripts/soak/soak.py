"""Soak: many queries through one Localizer and through reloc-run, watching memory, file handles
and speed (issue 15; figures in BENCHMARKS.md).

    python scripts/soak/soak.py OUT [--queries 10000] [--window 500]

Uses the embedded demo scene (its 16 queries, cycled). Part 1 calls ``Localizer.localize_frame``
``--queries`` times in this process; part 2 writes a native frame folder listing the demo's query
images ``--queries`` times (distinct indices and timestamps, images referenced) and runs
``reloc-run`` over it in a child process, sampled from outside. Each part prints, per window of queries: the resident set (VmRSS), the
open file descriptors and the median time per query; then the growth from the first window to
the last.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def report(name: str, rows: list[dict]) -> dict:
    first, last = rows[0], rows[-1]
    out = {"part": name, "queries": sum(r["n"] for r in rows), "windows": rows,
           "rss_growth_pct": round(100 * (last["rss_mib"] - first["rss_mib"]) / first["rss_mib"], 2),
           "fd_growth": last["fds"] - first["fds"],
           "median_ms_first_last": [first["median_ms"], last["median_ms"]]}
    print(f"{name}: {out['queries']} queries; RSS {first['rss_mib']:.1f} -> {last['rss_mib']:.1f} MiB "
          f"({out['rss_growth_pct']:+.2f} %), open files {first['fds']} -> {last['fds']}, median "
          f"{first['median_ms']:.1f} -> {last['median_ms']:.1f} ms per query")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--window", type=int, default=500)
    ap.add_argument("--only", choices=["localizer", "run"], default=None, help="run one part only")
    a = ap.parse_args(argv)
    from rgbd_reloc.runtime import Localizer, open_frames
    from rgbd_reloc.runtime.io.demo import demo_dir
    from rgbd_reloc.runtime.mapping.cache import resolve_map
    a.out.mkdir(parents=True, exist_ok=True)
    root = demo_dir()
    log = lambda m: None  # noqa: E731
    mpath = resolve_map(root / "map", None, None, a.out / "cache", log=log)
    model = next((x.split(":", 1)[1].strip() for x in Path("/proc/cpuinfo").read_text().splitlines()
                  if x.startswith("model name")), platform.machine())
    print(f"CPU: {model}, {os.cpu_count()} cores; map {mpath}")
    queries = open_frames(root / "query")

    parts = []
    if a.only != "run":
        parts.append(_localizer_part(Localizer, mpath, queries, a))
    if a.only != "localizer":
        parts.append(_run_part(mpath, queries, a))
    (a.out / "soak.json").write_text(json.dumps(parts, indent=1) + "\n")
    return 0


def _localizer_part(Localizer, mpath, queries, a) -> dict:
    """Part 1: one Localizer, localize_frame in a loop."""
    loc = Localizer.from_map(mpath, alpha="auto")
    rows, times = [], []
    for i in range(a.queries):
        t = time.perf_counter()
        loc.localize_frame(queries[i % len(queries)])
        times.append((time.perf_counter() - t) * 1e3)
        if (i + 1) % a.window == 0:
            rows.append({"n": len(times), "rss_mib": round(rss_mib(), 1), "fds": fds(),
                         "median_ms": round(float(np.median(times)), 2)})
            times = []
    loc.close()
    return report("Localizer", rows)


def _run_part(mpath, queries, a) -> dict:
    """Part 2: reloc-run in a child process over a folder listing the queries again and again."""
    qdir = a.out / "queries"
    qdir.mkdir(exist_ok=True)
    (qdir / "meta.json").write_text(json.dumps({"format": "rgbd-reloc-frames/1", "depth_scale": queries.depth_scale}))
    (qdir / "intrinsics.json").write_text(json.dumps(queries.intrinsics.to_dict()))
    with open(qdir / "frames.csv", "w") as f:
        f.write("index,timestamp,color,depth\n")
        for i in range(a.queries):
            fr = queries[i % len(queries)]
            f.write(f"{i},{i / 30.0:.6f},{Path(fr.color_path).resolve()},{Path(fr.depth_path).resolve()}\n")
    import subprocess
    import sys
    res = a.out / "run" / "results.jsonl"
    p = subprocess.Popen([sys.executable, "-m", "rgbd_reloc.runtime.cli.run", str(qdir), "--map", str(mpath),
                          "--out", str(a.out / "run"), "--alpha", "auto"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows, last_n, last_t = [], 0, time.perf_counter()
    while p.poll() is None:
        time.sleep(0.5)
        n = res.read_text().count("\n") if res.is_file() else 0
        if n - last_n >= a.window:
            try:
                st = Path(f"/proc/{p.pid}/status").read_text()
                rss = int(next(x for x in st.splitlines() if x.startswith("VmRSS:")).split()[1]) / 1024.0
                nfd = len(os.listdir(f"/proc/{p.pid}/fd"))
            except (FileNotFoundError, StopIteration, ProcessLookupError):
                break
            now = time.perf_counter()
            rows.append({"n": n - last_n, "rss_mib": round(rss, 1), "fds": nfd,
                         "median_ms": round((now - last_t) * 1e3 / (n - last_n), 2)})   # mean of the window
            last_n, last_t = n, now
    assert p.wait() == 0, "reloc-run failed"
    return report("reloc-run (one process, sampled from outside; ms = window mean)", rows)


if __name__ == "__main__":
    raise SystemExit(main())
