"""The full suite's walks with each map's gate multipliers replaced (BENCHMARKS.md, "Session 11").

    python scripts/pose_dev/gate_variants.py VARIANT OUT [MULTS.json [POSE]]

VARIANT ``header``: the maps' own multipliers; any other name: those of MULTS.json
({"desk": {"kabsch": {...}, "icp": {...}}, "room": ..., "hall": ..., "tum-rpy": {}}), none given:
the shipped gate on every map. Suite: /tmp/suite-full (``reloc-synth suite /tmp/suite-full --size full``)."""
import json
import sys
from pathlib import Path

import rgbd_reloc.runtime.localizer as L
from rgbd_reloc.runtime.runner import run_queries

variant, out = sys.argv[1], Path(sys.argv[2])
mults = json.loads(Path(sys.argv[3]).read_text()) if len(sys.argv) > 3 else {}
suite = Path("/tmp/suite-full")
S = json.loads((suite / "suite.json").read_text())
pose = sys.argv[4] if len(sys.argv) > 4 else "default"
for p in S["protocols"]:
    scale = p["map"].split("/")[0]
    if variant != "header":
        m = mults.get(scale, {})
        L.gate_multipliers = lambda header, m=m: m
    s = run_queries(suite / p["query"], suite / p["map"], out / p["name"], pose=pose, alpha="auto", log=lambda *a: None)
    met = s["metrics"]
    print(f"{p['name']:14s} full {met['success_5cm_5deg']*100:5.1f} precision {met.get('precision_5cm_5deg', float('nan'))*100:5.1f} reported {met.get('reported', float('nan'))*100:5.1f}", flush=True)
