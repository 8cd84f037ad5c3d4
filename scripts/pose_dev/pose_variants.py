"""One query folder against one map under several PoseConfig variants, side by side.

    python scripts/pose_dev/pose_variants.py QUERIES MAP --out /tmp/variants \\
        --variant icp='{"refine_check": false}' --variant rotation='{"refine_check": true}' \\
        --variant pnp='{"refine_check": true, "refused_refinement": "pnp"}'

Each variant is a ``reloc-run`` output folder (OUT/NAME, resumable) from ``run_queries`` with
``pose=PoseConfig(**overrides)``; prints full success (5 cm / 5 deg), precision, share reported and
the median errors of each, then every query whose status (correct within 5 cm / 5 deg, wrong,
refused) differs from the first variant's, with both reasons.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from rgbd_reloc.runtime.eval.metrics import frame_status
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig, with_overrides
from rgbd_reloc.runtime.runner import run_queries


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("queries")
    ap.add_argument("map")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=JSON",
                    help="PoseConfig overrides as JSON (icp: a dict of IcpConfig fields)")
    ap.add_argument("--alpha", default="auto")
    a = ap.parse_args(argv)
    print("| variant | full 5cm/5deg | precision | reported | med t cm | med r deg |")
    print("|---|---|---|---|---|---|")
    gt = {f.name: f.pose for f in open_frames(a.queries)}
    statuses = {}
    for spec in a.variant:
        name, _, js = spec.partition("=")
        conf = with_overrides(PoseConfig(), **json.loads(js or "{}"))
        s = run_queries(a.queries, a.map, a.out / name, alpha=a.alpha, pose=conf, log=lambda m: None)
        m = s["metrics"]
        print(f"| {name} | {100 * m['success_5cm_5deg']:.1f} % | {100 * m['precision_5cm_5deg']:.1f} % | "
              f"{100 * m['reported']:.1f} % | {m['median_translation_cm']:.2f} | {m['median_rotation_deg']:.2f} |")
        statuses[name] = _statuses(a.out / name, gt)
    first, *rest = statuses
    for name in rest:
        for q, (st, why) in statuses[name].items():
            st0, why0 = statuses[first].get(q, ("-", ""))
            if st != st0:
                print(f"{name} {q}: {st0} -> {st} [{why0}] -> [{why}]")
    return 0


def _statuses(run, gt) -> dict:
    """query name -> (``metrics.frame_status``, reason) of a run folder's results.jsonl."""
    records = (json.loads(line) for line in (Path(run) / "results.jsonl").read_text().splitlines())
    return {r["name"]: (frame_status(r, gt[r["name"]]), r["reason"][:100]) for r in records if r["name"] in gt}


if __name__ == "__main__":
    raise SystemExit(main())
