"""RANSAC-Kabsch on synthetic correspondences, the work tree against a commit, median ms.

    python scripts/speed/ransac_sizes.py [--ref COMMIT] [--runs 40]

Each case is n correspondences of which a share are inliers (4 mm noise), the others 0.5 m off;
the runs alternate between the two code states. Also checks that both return the same inliers,
rotation and iteration count (BENCHMARKS.md, "Session 9").
"""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
CASES = ((1500, 0.8), (800, 0.6), (400, 0.6), (1500, 0.1), (600, 0.1), (150, 0.2))


def ref_geometry(commit: str, tmp: Path):
    """``runtime/core/geometry.py`` of ``commit``, loaded as a module of its own."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:runtime/core/geometry.py"], check=True,
                         capture_output=True, text=True).stdout
    src = src.replace("from ..", "from rgbd_reloc.runtime.").replace("from .", "from rgbd_reloc.runtime.core.")
    path = tmp / "geometry_ref.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("geometry_ref", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["geometry_ref"] = mod            # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default="HEAD~1", help="the commit to compare against (default %(default)s)")
    ap.add_argument("--runs", type=int, default=40)
    a = ap.parse_args(argv)
    from rgbd_reloc.runtime.core import geometry as work
    with tempfile.TemporaryDirectory() as tmp:
        ref = ref_geometry(a.ref, Path(tmp))
        rng = np.random.default_rng(1)
        kw = dict(threshold=0.03, confidence=0.9999, max_iterations=2000)
        for n, share in CASES:
            good = int(n * share)
            P = rng.normal(size=(n, 3)) * 2 + [3, 1, 2]
            Q = P + rng.normal(size=(n, 3)) * 0.5
            Q[:good] = P[:good] + rng.normal(size=(good, 3)) * 0.004
            ra, rb = ref.ransac_kabsch(P, Q, **kw), work.ransac_kabsch(P, Q, **kw)
            same = (ra is None and rb is None) or (ra is not None and rb is not None and ra.iterations == rb.iterations
                                                   and np.array_equal(ra.inliers, rb.inliers)
                                                   and np.allclose(ra.R, rb.R, atol=1e-12))
            ta, tb = [], []
            for _ in range(a.runs):
                for f, ts in ((ref.ransac_kabsch, ta), (work.ransac_kabsch, tb)):
                    t = time.perf_counter()
                    f(P, Q, **kw)
                    ts.append((time.perf_counter() - t) * 1e3)
            its = None if rb is None else rb.iterations
            print(f"n {n:5d} inliers {share:4.0%} iterations {its}: {a.ref} {np.median(ta):6.2f} ms, "
                  f"work tree {np.median(tb):6.2f} ms; same result: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
