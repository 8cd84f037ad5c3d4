"""reloc-bench: measure speed, memory and scale on this machine, side by side in one run.

  reloc-bench scale [--sizes 1000,10000,100000,1000000] [--dim D]
      retrieval over maps of synthetic descriptors: exact NumPy search against FAISS flat/IVF/HNSW
      (latency median/p90 per query, build time, memory, recall@5 against exact search)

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
    return ap


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    return a.fn(a)


if __name__ == "__main__":
    sys.exit(main())
