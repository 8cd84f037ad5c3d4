"""The gate calibration's held-out attempts of a map, as ``_choose_gate`` sees them.

    python scripts/pose_dev/gate_attempts.py MAP OUT.json [N_HELD_OUT]

OUT.json: the chosen multipliers, every attempt's evidence and whether it was correct, and the
shipped bounds at the map's scale (BENCHMARKS.md, "Session 11")."""
import json
import sys
from dataclasses import replace
from pathlib import Path

from rgbd_reloc.runtime.features.factory import map_local_extractor
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.map.format import load_map
from rgbd_reloc.runtime.mapping import calibrate as C
from rgbd_reloc.runtime.pose.config import PoseConfig, scale_factor, scaled
from rgbd_reloc.runtime.pose.view import keyframe_view

m = load_map(sys.argv[1]); out = sys.argv[2]; n = int(sys.argv[3]) if len(sys.argv) > 3 else C.GATE_FRAMES
src = open_frames(m.header["source"]["path"]); byname = {f.name: f for f in src}; names = [str(x) for x in m.names]
ext = map_local_extractor(m.header, precision=m.precision)
conf = PoseConfig(); med = m.median_depth() or conf.ref_depth; conf = scaled(conf, scale_factor(med, conf.ref_depth))
ref = (m.header.get("pose_reference") or {}).get("instant")
conf = replace(conf, refine_check=ref != "depth")
views = [keyframe_view(m, k) for k in range(len(m))]
got = {}
orig = C._choose_gate
def cap(attempts, conf):
    got["a"] = attempts; return orig(attempts, conf)
C._choose_gate = cap
res = C.calibrate_gate(views, lambda k: byname[names[k]].rgbd(), m.intrinsics, ext, conf, med, n=n)
Path(out).write_text(json.dumps({"result": res, "attempts": [(mm, ev, g) for mm, ev, g in got["a"]],
                                 "conf": {"min_depth_fitness": conf.min_depth_fitness,
                                          "max_depth_violation": conf.max_depth_violation}}, default=float))
print(json.dumps(res["methods"], default=float))
