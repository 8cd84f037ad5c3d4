"""Per-frame latency of every run of a ``reloc-bench suite`` output folder, defaults beside the
plain baseline: median / mean / p90 / max of results.jsonl ``total`` (ms), as a markdown table.

    python scripts/speed/suite_latency.py SUITE_OUT
"""
import glob
import json
import sys

import numpy as np

rows = {}
for path in sorted(glob.glob(f"{sys.argv[1]}/*/*/results.jsonl")):
    protocol, run = path.split("/")[-3], path.split("/")[-2]
    with open(path) as f:
        t = np.array([json.loads(line)["timings_ms"]["total"] for line in f if line.strip()])
    rows.setdefault(protocol, {})[run.split("-alpha")[0]] = \
        f"{np.median(t):.1f} / {t.mean():.1f} / {np.percentile(t, 90):.1f} / {t.max():.1f}"
print("| protocol | defaults | baseline |\n|---|---|---|")
for protocol, r in rows.items():
    print(f"| {protocol} | {r.get('default', '')} | {r.get('baseline', '')} |")
