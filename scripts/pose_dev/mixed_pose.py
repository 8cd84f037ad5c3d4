"""The mixed pose (the refined centre with the colour's rotation) against the feature pose it replaced.

    python scripts/pose_dev/mixed_pose.py RUNS

RUNS: the ``--out`` of ``reloc-bench suite /tmp/suite-full`` (RUNS/<protocol>/default-alpha-auto).
For every reported pose whose refinement was refused and replaced by the mixed pose: how many of
the mixed and of the feature poses (``decision.pose_unrefined``) are within 5 cm / 5 deg under a few
rules, the median rotation errors per walk, and the frames where the two differ
(BENCHMARKS.md, "Session 11")."""
import json
import re
import sys
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.io.frames import open_frames

S = json.loads(Path('/tmp/suite-full/suite.json').read_text())
runs = sys.argv[1]
out = []
for p in S['protocols']:
    gt = {f.name: f.pose for f in open_frames('/tmp/suite-full/' + p['query'])}
    for l in Path(f"{runs}/{p['name']}/default-alpha-auto/results.jsonl").read_text().splitlines():
        r = json.loads(l)
        s = r['decision'].get('refinement', '')
        if not r['ok'] or "colour's rotation at the depth's pose: reprojection" not in s: continue
        m = re.findall(r"reprojection ([\d.]+) -> ([\d.]+) px", s)
        e0, e1 = map(float, m[0]); ec = float(m[1][1])
        Tm = np.array(r['pose']); Tf = np.array(r['decision']['pose_unrefined']); G = gt[r['name']]
        sc = r['decision']['scale']
        em = (translation_error(Tm, G), rotation_error_deg(Tm, G)); ef = (translation_error(Tf, G), rotation_error_deg(Tf, G))
        out.append((p['name'], r['name'], e0, ec, em, ef, sc))
ok = lambda e: e[0] <= .05 and e[1] <= 5
for rule in ("mixed always", "feature always", "mixed if ec<=e0", "mixed if ec<=1.05e0"):
    good = 0
    for pn, n, e0, ec, em, ef, sc in out:
        use_m = {"mixed always": True, "feature always": False, "mixed if ec<=e0": ec <= e0, "mixed if ec<=1.05e0": ec <= 1.05 * e0}[rule]
        good += ok(em if use_m else ef)
    print(rule, good, "of", len(out))
by = {}
for pn, n, e0, ec, em, ef, sc in out:
    k = pn.split('-')[1]
    d = by.setdefault(k, [[], []]); d[0].append(em[1]); d[1].append(ef[1])
for k, (a, b) in by.items(): print(k, "median rot mixed", np.median(a).round(2), "feature", np.median(b).round(2), len(a))
for pn, n, e0, ec, em, ef, sc in out:
    if ok(em) != ok(ef): print(pn, n, e0, ec, [round(x, 3) for x in em], [round(x, 3) for x in ef])
