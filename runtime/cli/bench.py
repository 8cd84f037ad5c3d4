"""reloc-bench: measure speed, memory and scale on this machine, side by side in one run.

  reloc-bench scale [--sizes 1000,10000,100000,1000000] [--dim D]
      retrieval over maps of synthetic descriptors: exact NumPy search against FAISS flat/IVF/HNSW
      (latency median/p90 per query, build time, memory, recall@5 against exact search)

  reloc-bench latency QUERIES --map MAP_OR_FRAMES [--features xfeat,sift] [--threads 1,0]
      end-to-end Localizer latency per stage (decode, global, retrieval, local features, pose) as
      median and p90 over the queries, queries/s, model and map load time, peak RSS; each
      configuration in its own process, all in one run, with ratios to the first

  reloc-bench models QUERIES [--runs 30] [--limit 10] [--threads 1,0] [--backends ...]
      each shipped network (xfeat, global-rgb, global-depth) at fp32/fp16/int8 under onnxruntime
      and OpenVINO, the xfeat extractor whole and the OpenCV extractors (orb, sift, asift),
      interleaved in one process on the same frames: median/p90, ratios, parity against
      onnxruntime fp32, load average, optional onnxruntime profile. The torch eager rows come
      from the export side: `python -m rgbd_reloc.export.bench models QUERIES ...` (same options)

  reloc-bench suite SUITE_DIR [--configs default,baseline] [--alpha auto|0.5] [--protocol NAME=MAP:QUERY]
                    [--engine auto|onnxruntime|openvino|openvino-bf16]
      every pose configuration on every protocol of a suite (reloc-synth suite) and of any other
      map/query pair given: full success, precision, share reported, median rotation error, and
      full success on the trusted queries where the query folder lists them (trusted.txt)

Results are printed as a Markdown table and written as JSON (--json) for BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from ..core.choices import ENGINES, GLOBAL_KINDS, LOCAL_FEATURES, PRECISIONS
from ..core.errors import FrameError, InputError
from .options import cache_options, run_cli, threads_options


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(c for r in rows for c in r))     # every row's columns, first seen first
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(str(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out)


def cmd_scale(a) -> int:
    from ..bench.scale import bench_scale
    sizes = tuple(int(s) for s in a.sizes.split(","))
    dim = tuple(int(x) for x in a.dim.split(","))
    ivf = [tuple(int(v) for v in x.split(":")) for x in a.ivf_settings.split(",")] if a.ivf_settings else None
    rows = bench_scale(sizes=sizes, dim=dim[0] if len(dim) == 1 else dim, queries=a.queries, ivf_settings=ivf, backends=tuple(a.backends.split(",")),
                       hnsw_max=a.hnsw_max, threads=a.threads, log=lambda s: print(s, file=sys.stderr))
    print(markdown_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"scale": rows}, indent=1) + "\n")
    if a.plot:
        from ..bench.plot import plot_scale
        plot_scale(rows, a.plot)
    return 0


def cmd_latency(a) -> int:
    from ..bench.latency import run_configs, stage_table
    from ..mapping.cache import default_cache_dir, resolve_map
    feats = a.features.split(",")
    threads = [int(t) or None for t in a.threads.split(",")]
    engines = a.engine.split(",")
    precisions = a.precision.split(",")
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    gds = a.global_desc.split(",") if a.global_desc else [None]
    bad = [g for g in gds if g is not None and g not in GLOBAL_KINDS]
    if bad:
        raise InputError(f"--global-desc takes {', '.join(GLOBAL_KINDS)} (comma-separated), got {', '.join(bad)}")
    # one map per (features, precision, global): a frame directory is built and cached once for each
    map_for = {(f, p, g): resolve_map(a.map, f, g, Path(a.cache or default_cache_dir()), log=log, precision=p)
               for f in feats for p in precisions for g in gds}
    modes = {"auto": None, "1": True, "on": True, "0": False, "off": False}
    bad = [v for v in a.parallel.split(",") if v not in modes]
    if bad:
        raise InputError(f"--parallel takes auto, on, off (comma-separated), got {', '.join(bad)}")
    parallel = [modes[v] for v in a.parallel.split(",")]
    configs = [{"features": f, "threads": t, "alpha": a.alpha, "topk": a.topk, "engine": e, "precision": p,
                "parallel": par, "global": g}
               for f in feats for p in precisions for g in gds for e in engines for t in threads for par in parallel]
    rows = run_configs(a.queries, map_for, configs, limit=a.limit, log=log, rounds=a.rounds)
    print(stage_table(rows))
    if a.json:
        Path(a.json).write_text(json.dumps({"latency": rows}, indent=1) + "\n")
    if a.plot:
        from ..bench.plot import plot_latency
        plot_latency(rows, a.plot)
    return 0


def cmd_models(a) -> int:
    from ..bench.models import bench_models, markdown
    checkpoints = {}
    for spec in a.torch_checkpoint or []:
        kind, sep, path = spec.partition("=")
        if not sep or kind not in ("global-rgb", "global-depth"):
            raise InputError(f"--torch-checkpoint wants global-rgb=PATH or global-depth=PATH, got {spec!r}")
        checkpoints[kind] = path
    if not Path(a.queries).exists():
        raise FrameError(f"{a.queries}: query frame folder not found")
    profile = {"auto": "auto", "all": "all", "off": False}[a.profile]
    command = f"{a.prog} models " + shlex.join(a.argv) if a.argv is not None else None
    res = bench_models(a.queries, networks=a.networks.split(","), precisions=a.precisions.split(","),
                       threads=a.threads, backends=a.backends.split(","), runs=a.runs, limit=a.limit,
                       max_features=a.features, warmup=a.warmup, gap_ms=a.gap_ms, xfeat_weights=a.xfeat_weights,
                       checkpoints=checkpoints, opencv=a.opencv.split(",") if a.opencv else (),
                       profile=profile, command=command, log=lambda s: print(s, file=sys.stderr), twins=a.twins)
    print(markdown(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def cmd_suite(a) -> int:
    from ..bench.suite import check_alpha, parse_protocol, read_suite, run_suite, select, suite_table
    from ..core.cpu import cpu_model
    from ..pose.config import POSE_PRESETS
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    check_alpha(a.alpha)
    configs = [c for c in a.configs.split(",") if c]
    bad = [c for c in configs if c not in POSE_PRESETS]
    if bad or not configs:
        raise InputError(f"--configs takes pose configurations of {', '.join(POSE_PRESETS)}, got {a.configs!r}")
    protocols = select(read_suite(a.suite), [n for n in (a.protocols or "").split(",") if n]) if a.suite else []
    protocols += [parse_protocol(s) for s in a.protocol or []]
    if not protocols:
        raise InputError("give SUITE_DIR (a folder with suite.json) or --protocol NAME=MAPDIR:QUERYDIR")
    names = [p.name for p in protocols]
    if len(set(names)) != len(names):
        raise InputError(f"protocol names must be distinct, got {', '.join(names)}")
    out = Path(a.out) if a.out else (Path(a.suite) / "runs" if a.suite else Path("reloc-bench-suite"))
    rows = run_suite(protocols, out, configs=configs, alpha=a.alpha, cache_dir=a.cache_dir, threads=a.threads,
                     limit=a.limit, log=log, precision=a.precision, features=a.features,
                     global_desc=a.global_desc, engine=a.engine)
    cpu = cpu_model()
    engines = sorted({r["engine"] for r in rows if r.get("engine")})
    print(f"CPU: {cpu}")
    print(f"engine {', '.join(engines) or '-'}; alpha {a.alpha}; models {a.precision}; local features "
          f"{a.features or 'default'}; global {a.global_desc or 'default'}; runs in {out}")
    print()
    print(suite_table(rows, configs))
    if a.json:
        Path(a.json).write_text(json.dumps({"cpu": cpu, "engines": engines, "alpha": a.alpha,
                                            "precision": a.precision, "features": a.features,
                                            "global": a.global_desc, "configs": configs,
                                            "suite": rows},
                                           indent=1, default=float) + "\n")
    return 1 if any("error" in r for r in rows) else 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("scale", help="retrieval time and memory against map size (synthetic descriptors)")
    p.add_argument("--sizes", default="1000,10000,100000,1000000", help="map sizes in keyframes, comma-separated")
    p.add_argument("--dim", default="4096,768",
                   help="descriptor sizes: RGB,DEPTH, or one size for both (default 4096,768: the hybrid pair's "
                        "NetVLAD RGB branch and depth thumbnail)")
    p.add_argument("--queries", type=int, default=100, help="queries per size, searched one at a time")
    p.add_argument("--backends", default="numpy,faiss-flat,faiss-ivf,faiss-ivfpq,faiss-hnsw",
                   help="search backends compared (maps too large for float32 are held in float16 and only "
                        "faiss-ivfpq, which keeps compressed codes, runs on them)")
    p.add_argument("--hnsw-max", type=int, default=1_000_000, help="skip HNSW above this size (slow to build)")
    p.add_argument("--ivf-settings", default=None, metavar="NPROBE:RERANK,...",
                   help="for the IVF backends, one row per setting of lists probed and candidates re-ranked "
                        "(e.g. 16:256,64:1024; default: the index's own)")
    p.add_argument("--threads", type=int, default=None, help="FAISS threads (default: all cores)")
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    p.add_argument("--plot", default=None, help="write a PNG plot of query time against map size here")
    p.set_defaults(fn=cmd_scale)
    p = sub.add_parser("latency", help="per-stage latency of the Localizer on real queries, configurations side by side")
    p.add_argument("queries", help="query frame directory (e.g. kitchen-hard/query from make_split.py)")
    p.add_argument("--map", required=True, help="map folder, or frame directory (built and cached per backend)")
    p.add_argument("--features", default="xfeat", help="local backends, comma-separated (xfeat,sift,asift,orb)")
    p.add_argument("--threads", default="0", help="thread counts, comma-separated; 0 = all cores")
    p.add_argument("--engine", default="auto",
                   help="ONNX engines, comma-separated: auto (default: openvino when installed, else onnxruntime), "
                        "onnxruntime, openvino (needs the openvino extra)")
    p.add_argument("--precision", default="fp32",
                   help="model precisions, comma-separated: fp32, fp16, int8 (a map per precision: give a "
                        "frame directory as --map to build and cache them)")
    p.add_argument("--alpha", default="auto", type=lambda s: s if s == "auto" else float(s),
                   help="Net-AF weight of RGB in [0, 1], or 'auto' (default: the map's calibration)")
    p.add_argument("--topk", type=int, default=5)
    p.add_argument("--limit", type=int, default=100, help="queries measured (spread over the folder)")
    p.add_argument("--parallel", default="auto",
                   help="parallel stages, comma-separated: auto (two or more cores), on, off (Localizer(parallel=))")
    p.add_argument("--rounds", type=int, default=3,
                   help="interleaved rounds: each configuration takes every ROUNDS-th query in each round, so that "
                        "a change of machine speed during the run hits every configuration alike (default 3)")
    p.add_argument("--global-desc", default=None,
                   help="global descriptor kinds for maps built here, comma-separated (e.g. hybrid,shared; "
                        "default: reloc-map build's)")
    p.add_argument("--cache", default=None, help="map cache folder (default as reloc-run)")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None, help="write a PNG bar chart of the stage medians here")
    p.set_defaults(fn=cmd_latency)
    p = sub.add_parser("models", help="each network under each backend/precision/thread count, torch eager and "
                                      "OpenCV beside it, interleaved in one run on the same frames")
    p.add_argument("queries", help="frame directory whose frames are the inputs (e.g. kitchen-hard/query)")
    p.add_argument("--runs", type=int, default=30, help="interleaved rounds measured (median/p90 over them)")
    p.add_argument("--limit", type=int, default=10, help="frames used, spread over the folder; rounds cycle through them")
    p.add_argument("--threads", default="1,0", help="thread counts, comma-separated; 0 = all cores")
    p.add_argument("--networks", default="xfeat,global-rgb,global-depth")
    p.add_argument("--precisions", default="fp32,fp16,int8")
    p.add_argument("--backends", default="onnxruntime,openvino,openvino-bf16,torch,opencv",
                   help="subset of onnxruntime,openvino,openvino-bf16,torch,opencv (openvino-bf16: the fp32 files "
                        "under OpenVINO's bf16 precision hint; torch only through python -m "
                        "rgbd_reloc.export.bench models; missing optional ones are skipped with a note)")
    p.add_argument("--opencv", default="orb,sift,asift", help="OpenCV extractors (empty: none)")
    p.add_argument("--features", type=int, default=2000, help="keypoint cap of every local extractor")
    p.add_argument("--warmup", type=int, default=3, help="unmeasured rounds first")
    p.add_argument("--gap-ms", type=float, default=5.0, help="pause before each timed call (lets spinning pools park)")
    p.add_argument("--xfeat-weights", default=None, help="XFeat torch checkpoint (default ../shared/weights/xfeat/xfeat.pt)")
    p.add_argument("--torch-checkpoint", action="append", default=None, metavar="KIND=PATH",
                   help="a global branch's training checkpoint for its torch row (default: rebuilt from the ONNX file)")
    p.add_argument("--profile", choices=["auto", "all", "off"], default="auto",
                   help="onnxruntime profile per network: auto = where ORT fp32 is < 2x faster than torch eager")
    p.add_argument("--json", default=None, help="write the whole result as JSON here")
    p.set_defaults(fn=cmd_models)
    p = sub.add_parser("suite", help="pose configurations side by side on every protocol of a suite "
                                     "(reloc-synth suite) and on other map/query pairs",
                       parents=[threads_options(), cache_options()])
    p.add_argument("suite", nargs="?", help="folder with suite.json (reloc-synth suite OUT)")
    p.add_argument("--protocol", action="append", metavar="NAME=MAPDIR:QUERYDIR",
                   help="another protocol (repeatable), e.g. "
                        "kitchen-hard=/tmp/splits/kitchen-hard/map:/tmp/splits/kitchen-hard/query")
    p.add_argument("--protocols", default=None,
                   help="only these protocols of the suite, comma-separated (default: all; --protocol ones always run)")
    p.add_argument("--configs", default="default,baseline",
                   help="pose configurations, comma-separated (default %(default)s; see reloc-run --pose)")
    p.add_argument("--alpha", default="auto", help="Net-AF weight of RGB in [0, 1], or 'auto' (default: the map's calibration)")
    p.add_argument("--out", default=None,
                   help="where the runs go, OUT/<protocol>/<config>-alpha-<alpha>[-<precision>][-<features>] "
                        "(default SUITE_DIR/runs)")
    p.add_argument("--limit", type=int, default=None, help="only the first N queries of each protocol")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="ONNX model variants the maps are built with and the queries run by (default %(default)s); "
                        "runs of another than fp32 go to folders named with it")
    p.add_argument("--features", choices=LOCAL_FEATURES, default=None,
                   help="local features the maps are built with (default: xfeat when installed, else sift); "
                        "runs with a named backend go to folders named with it")
    p.add_argument("--global", dest="global_desc", choices=GLOBAL_KINDS, default=None,
                   help="global descriptors the maps are built with (default: hybrid; see reloc-map build "
                        "--global); runs with a named one go to folders named with it")
    p.add_argument("--engine", choices=list(ENGINES), default="auto",
                   help="what runs the ONNX models, for the maps and the queries (default auto, as reloc-run "
                        "--engine); runs with another go to folders named with it, and a bf16 engine's maps "
                        "are cached apart")
    p.add_argument("--json", default=None, help="write the rows as JSON here")
    p.set_defaults(fn=cmd_suite)
    return ap


def main(argv=None, twins=None, prog: str = "reloc-bench") -> int:
    """``twins``: the export side's torch eager twins for ``models`` (``python -m
    rgbd_reloc.export.bench models`` passes them; the runtime never imports torch)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    a = build_parser().parse_args(argv)
    a.argv = argv[1:] if argv and argv[0] == "models" else None
    a.twins, a.prog = twins, prog
    return run_cli(f"{prog} {a.cmd}" if getattr(a, "cmd", None) else prog, lambda: a.fn(a))


if __name__ == "__main__":
    sys.exit(main())
