"""reloc-bench: measure speed, memory and scale on this machine, side by side in one run.

  reloc-bench scale [--sizes 1000,10000,100000,1000000] [--dim D]
      retrieval over maps of synthetic descriptors: exact NumPy search against FAISS flat/IVF/HNSW
      (latency median/p90 per query, build time, memory, recall@5 against exact search)

  reloc-bench latency QUERIES --map MAP_OR_FRAMES [--features xfeat,sift] [--threads 1,0]
      end-to-end Localizer latency per stage (decode, global, retrieval, local features, pose) as
      median and p90 over the queries, queries/s, model and map load time, peak RSS; each
      configuration in its own process, all in one run, with ratios to the first

Results are printed as a Markdown table and written as JSON (--json) for BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    cols = list(rows[0])
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def cmd_scale(a) -> int:
    from ..bench_scale import bench_scale
    sizes = tuple(int(s) for s in a.sizes.split(","))
    rows = bench_scale(sizes=sizes, dim=a.dim, queries=a.queries, backends=tuple(a.backends.split(",")),
                       hnsw_max=a.hnsw_max, threads=a.threads, log=lambda s: print(s, file=sys.stderr))
    print(markdown_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"scale": rows}, indent=1) + "\n")
    if a.plot:
        from ..bench_plot import plot_scale
        plot_scale(rows, a.plot)
    return 0


def cmd_latency(a) -> int:
    from ..bench_latency import run_configs, stage_table
    from .run import default_cache_dir, resolve_map
    feats = a.features.split(",")
    threads = [int(t) or None for t in a.threads.split(",")]
    map_for = {f: resolve_map(a.map, f, a.global_desc, Path(a.cache or default_cache_dir()),
                              log=lambda s: print(s, file=sys.stderr)) for f in feats}
    configs = [{"features": f, "threads": t, "alpha": a.alpha, "topk": a.topk} for f in feats for t in threads]
    rows = run_configs(a.queries, map_for, configs, limit=a.limit, log=lambda s: print(s, file=sys.stderr))
    print(stage_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"latency": rows}, indent=1) + "\n")
    if a.plot:
        from ..bench_plot import bar_chart
        groups = {f"{r['features']} t={r['threads'] or 'all'}": {k: v["median"] for k, v in r["stages_ms"].items()
                                                                 if k not in ("total",) and "." not in k}
                  for r in rows}
        bar_chart(groups, a.plot, "Median latency per stage (ms)", "ms")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("scale", help="retrieval time and memory against map size (synthetic descriptors)")
    p.add_argument("--sizes", default="1000,10000,100000,1000000", help="map sizes in keyframes, comma-separated")
    p.add_argument("--dim", type=int, default=512, help="descriptor size of each branch (default 512)")
    p.add_argument("--queries", type=int, default=100, help="queries per size, searched one at a time")
    p.add_argument("--backends", default="numpy,faiss-flat,faiss-ivf,faiss-hnsw")
    p.add_argument("--hnsw-max", type=int, default=1_000_000, help="skip HNSW above this size (slow to build)")
    p.add_argument("--threads", type=int, default=None, help="FAISS threads (default: all cores)")
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    p.add_argument("--plot", default=None, help="write a PNG plot of query time against map size here")
    p.set_defaults(fn=cmd_scale)
    p = sub.add_parser("latency", help="per-stage latency of the Localizer on real queries, configurations side by side")
    p.add_argument("queries", help="query frame directory (e.g. kitchen-hard/query from make_split.py)")
    p.add_argument("--map", required=True, help="map folder, or frame directory (built and cached per backend)")
    p.add_argument("--features", default="xfeat", help="local backends, comma-separated (xfeat,sift,asift,orb)")
    p.add_argument("--threads", default="0", help="thread counts, comma-separated; 0 = all cores")
    p.add_argument("--alpha", default=0.5, type=lambda s: s if s == "auto" else float(s))
    p.add_argument("--topk", type=int, default=5)
    p.add_argument("--limit", type=int, default=100, help="queries measured (spread over the folder)")
    p.add_argument("--global-desc", default=None, help="global descriptor kind for maps built here")
    p.add_argument("--cache", default=None, help="map cache folder (default as reloc-run)")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None, help="write a PNG bar chart of the stage medians here")
    p.set_defaults(fn=cmd_latency)
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    return a.fn(a)


if __name__ == "__main__":
    sys.exit(main())
