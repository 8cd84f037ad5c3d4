"""Every walk of a suite under several PoseConfig variants, the engine forced, status changes listed.

    python scripts/pose_dev/suite_variants.py SUITE OUT CACHE FEATURES NAME=JSON [NAME=JSON ...]

SUITE: a ``reloc-synth suite`` folder; OUT/<protocol>/<NAME>: each variant's ``reloc-run`` folder
(resumable); CACHE: the map cache; FEATURES: the local features the maps are built with (``-``:
the default). Maps and queries run on OpenVINO f32 (``--engine openvino``), so that figures compare
across CPUs with and without bf16. Prints correct and wrong (5 cm / 5 deg) per walk and variant,
then every query whose status differs from the first variant's, with both reasons
(BENCHMARKS.md "Session 27"; ``pose_variants.py`` does the same for one query folder).
"""
import json
import sys
from pathlib import Path

from pose_variants import _statuses      # this folder: the same status of a run folder's records
from rgbd_reloc.runtime.bench.suite import read_suite
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.mapping.cache import resolve_map
from rgbd_reloc.runtime.pose.config import PoseConfig, with_overrides
from rgbd_reloc.runtime.runner import run_queries

ENGINE = "openvino"


def main(argv) -> int:
    if len(argv) < 5:
        print(__doc__)
        return 2
    suite, out, cache = Path(argv[0]), Path(argv[1]), Path(argv[2])
    features = None if argv[3] == "-" else argv[3]
    variants = [a.partition("=")[::2] for a in argv[4:]]
    total = {}
    for p in read_suite(suite):
        mp = resolve_map(p.map, features, None, cache, engine=ENGINE)
        gt = {f.name: f.pose for f in open_frames(p.query)}
        status = {}
        for name, js in variants:
            run = out / p.name / name
            run_queries(p.query, mp, run, pose=with_overrides(PoseConfig(), **json.loads(js or "{}")),
                        engine=ENGINE, log=lambda m: None)
            status[name] = _statuses(run, gt)
            good = sum(s == "correct" for s, _ in status[name].values())
            bad = sum(s == "wrong" for s, _ in status[name].values())
            t = total.setdefault(name, [0, 0])
            t[0] += good
            t[1] += bad
            print(f"{p.name} {name}: correct {good} wrong {bad} of {len(status[name])}", flush=True)
        first = variants[0][0]
        for name, _ in variants[1:]:
            for q, (s, why) in status[name].items():
                s0, why0 = status[first][q]
                if s != s0:
                    print(f"  {p.name} {name} {q}: {s0} -> {s} [{why0}] -> [{why}]", flush=True)
    print("total (correct, wrong):", total)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
