"""How far queries are from their nearest map keyframe, as a share of the map's median depth.

    python scripts/pose_dev/query_distance.py MAP_FRAMES QUERY_FRAMES [MAP_FRAMES QUERY_FRAMES ...]

The nearest keyframe turned less than 30 degrees from the query; p10 / median / p90 over the
queries (BENCHMARKS.md, "Session 11": what held-out keyframes are compared with)."""
import sys

import numpy as np
from rgbd_reloc.runtime.core.geometry import rotation_error_deg
from rgbd_reloc.runtime.io.frames import open_frames

for mp, qp in zip(sys.argv[1::2], sys.argv[2::2]):
    M = open_frames(mp); Q = open_frames(qp)
    Tm = np.stack([f.pose for f in M]); 
    med = np.median([np.median(f.depth()[::8, ::8][f.depth()[::8, ::8] > 0]) for f in list(M)[::10]])
    d = []; a = []
    for f in Q:
        dd = np.linalg.norm(Tm[:, :3, 3] - f.pose[:3, 3], axis=1)
        # nearest keyframe by a combined metric: distance, among those within 30 deg
        ang = np.array([rotation_error_deg(T, f.pose) for T in Tm])
        ok = ang < 30
        d.append(dd[ok].min() / med if ok.any() else np.inf); a.append(ang[np.argmin(dd)])
    d = np.array(d)
    print(qp, f"median depth {med:.2f}; nearest keyframe within 30 deg, share of median depth: p10 {np.percentile(d,10):.3f} median {np.median(d):.3f} p90 {np.percentile(d,90):.3f}")
