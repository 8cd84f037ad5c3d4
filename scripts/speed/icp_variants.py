"""The depth-only fallback under IcpConfig variants: reported / good / ICP ms on a query folder (BENCHMARKS.md, "Session 7").
    python scripts/speed/icp_variants.py MAP QUERIES N '{"name": {"max_points": 1200}}'
"""
import sys, time, json, numpy as np
from dataclasses import replace
from rgbd_reloc.runtime import Localizer
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.core.geometry import translation_error, rotation_error_deg
mapp, qdir, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
variants = json.loads(sys.argv[4])
src = open_frames(qdir); frames = list(src)[:n]
base = Localizer.from_map(mapp, engine="onnxruntime", alpha="auto", parallel=False)
for name, ch in variants.items():
    loc = Localizer(base.map, base.extractor, base.global_rgb, base.global_depth, base.config.updated(
        pose=replace(base.config.pose, icp=replace(base.config.pose.icp, **{k: tuple(v) if isinstance(v, list) else v for k, v in ch.items()}))))
    ok = good = 0; ts = []; icpt = []
    for f in frames:
        r = loc.localize_frame(f)
        ts.append(r.timings["total"]); icpt.append(r.timings.get("pose.icp", 0))
        if r.ok:
            ok += 1
            if f.pose is not None and translation_error(r.pose, f.pose) < 0.05 and rotation_error_deg(r.pose, f.pose) < 5: good += 1
    print(f"{name:24s} reported {ok}/{len(frames)} good {good} total med {np.median(ts):.0f} mean {np.mean(ts):.0f} max {np.max(ts):.0f} icp mean {np.mean(icpt):.0f}", flush=True)
