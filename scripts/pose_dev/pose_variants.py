"""One query folder against one map under several PoseConfig variants, side by side.

    python scripts/pose_dev/pose_variants.py QUERIES MAP --out /tmp/variants \\
        --variant icp='{"refine_check": false}' --variant rotation='{"refine_check": true}' \\
        --variant pnp='{"refine_check": true, "refused_refinement": "pnp"}'

Each variant is a ``reloc-run`` output folder (OUT/NAME, resumable) from ``run_queries`` with
``pose=PoseConfig(**overrides)``; prints full success (5 cm / 5 deg), precision, share reported and
the median errors of each.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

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
    for spec in a.variant:
        name, _, js = spec.partition("=")
        conf = with_overrides(PoseConfig(), **json.loads(js or "{}"))
        s = run_queries(a.queries, a.map, a.out / name, alpha=a.alpha, pose=conf, log=lambda m: None)
        m = s["metrics"]
        print(f"| {name} | {100 * m['success_5cm_5deg']:.1f} % | {100 * m['precision_5cm_5deg']:.1f} % | "
              f"{100 * m['reported']:.1f} % | {m['median_translation_cm']:.2f} | {m['median_rotation_deg']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
