"""End-to-end A/B of two code states, interleaved query by query in one process.

    python scripts/bench_dev/ab_e2e.py --ref 8000bb0 --rounds 4 \
        [--map /tmp/maps/kh-xfeat-hybrid] [--queries /tmp/splits/kitchen-hard/query]

The runtime of commit ``--ref`` (``git archive`` into a temporary folder, imported as a package of
its own) and the work tree's both build a ``Localizer`` with the defaults on the same map and read
every query through ``Localizer.localize_frame``; each query runs under both, the order alternating,
``--rounds`` times. This VM's speed drifts up to ~1.6x within minutes, so only such side-by-side
figures compare code: the medians of every stage, the per-query ratio of the medians, and the
full success (5 cm / 5 deg) of the first round.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
STAGES = ("decode", "global_rgb", "retrieval", "views", "pose_prep", "local_features",
          "local_features_wait", "pose", "pose.match", "pose.kabsch", "pose.refine", "pose.icp")


def load_ref(commit: str, root: Path):
    """The ``runtime`` package of ``commit``, imported as ``rgbd_ref.runtime``."""
    pkg = root / "rgbd_ref"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    archive = subprocess.run(["git", "-C", str(REPO), "archive", commit, "runtime"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(pkg)], input=archive, check=True)
    sys.path.insert(0, str(root))
    import rgbd_ref.runtime.io.frames as frames
    import rgbd_ref.runtime.localizer as localizer
    return localizer, frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", required=True, help="the commit to compare the work tree against")
    ap.add_argument("--map", default="/tmp/maps/kh-xfeat-hybrid",
                    help="map folder, or a frame directory whose cached map (reloc-run's) to use")
    ap.add_argument("--cache-dir", default=None, help="map cache for --map given as a frame directory "
                    "(default: reloc-run's)")
    ap.add_argument("--queries", default="/tmp/splits/kitchen-hard/query", help="query frame directory")
    ap.add_argument("--limit", type=int, default=100, help="queries, spread over the folder")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)

    from rgbd_reloc.runtime.core.cpu import cpu_model
    from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
    from rgbd_reloc.runtime.io.frames import open_frames
    from rgbd_reloc.runtime.localizer import Localizer
    from rgbd_reloc.runtime.mapping.cache import default_cache_dir, resolve_map

    print(f"CPU: {cpu_model()}")
    args.map = str(resolve_map(args.map, None, None, Path(args.cache_dir) if args.cache_dir else default_cache_dir()))

    with tempfile.TemporaryDirectory() as tmp:
        ref_loc, ref_frames = load_ref(args.ref, Path(tmp))
        locs = {"ref": ref_loc.Localizer.from_map(args.map, alpha="auto", topk=5),
                "work": Localizer.from_map(args.map, alpha="auto", topk=5)}
        frames = {"ref": list(ref_frames.open_frames(args.queries)), "work": list(open_frames(args.queries))}
        n = len(frames["work"])
        sel = list(range(0, n, max(1, n // args.limit)))[: args.limit]
        for k, loc in locs.items():                     # warm-up: compile, caches
            for i in sel[:4]:
                loc.localize_frame(frames[k][i])
        res = {k: {i: [] for i in sel} for k in locs}
        for r in range(args.rounds):
            for i in sel:
                for k in (("ref", "work") if (i + r) % 2 else ("work", "ref")):
                    res[k][i].append(locs[k].localize_frame(frames[k][i]))
        for k in locs:
            tms = [o.timings for i in sel for o in res[k][i]]
            med = {s: round(float(np.median([t.get(s, 0.0) for t in tms])), 2) for s in STAGES}
            total = [t["total"] for t in tms]
            good = sum(1 for i in sel if res[k][i][0].ok
                       and translation_error(res[k][i][0].pose, frames["work"][i].pose) <= 0.05
                       and rotation_error_deg(res[k][i][0].pose, frames["work"][i].pose) <= 5.0)
            name = f"{k} ({args.ref})" if k == "ref" else "work tree"
            print(f"{name}: total median {np.median(total):.2f} ms, mean {np.mean(total):.1f}, "
                  f"p90 {np.percentile(total, 90):.1f}, max {np.max(total):.1f}; {med}")
            print(f"   full success {good} / {len(sel)}, reported {sum(res[k][i][0].ok for i in sel)}")
        ratio = [np.median([o.timings["total"] for o in res["ref"][i]])
                 / np.median([o.timings["total"] for o in res["work"][i]]) for i in sel]
        print(f"ref / work tree per query: median {np.median(ratio):.3f}x")
        same = sum(1 for i in sel for a, b in zip(res["ref"][i], res["work"][i])
                   if a.ok == b.ok and (a.pose is None or np.array_equal(a.pose, b.pose)))
        print(f"identical answers: {same} of {len(sel) * args.rounds}")
        for loc in locs.values():
            getattr(loc, "close", lambda: None)()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
