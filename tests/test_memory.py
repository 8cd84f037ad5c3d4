"""Memory of the Localizer on real kitchen frames: lazy keyframe views, bounded cache, peak RSS.

The Localizer reads a keyframe's features, points and depth from the map only when the keyframe is
retrieved (docs/bench_memory.md). These tests check that this changes no answer (the same poses as
views built for every keyframe up front, also after the cache has pushed views out and read them
again) and that a child process that loads a map and localizes a few queries stays under a peak
RSS bound measured on this project's models.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.localizer import Localizer
from rgbd_reloc.runtime.map.format import load_map, read_rows
from rgbd_reloc.runtime.mapping.build import build_map
from rgbd_reloc.runtime.pose.view import KeyframeView

MAP_IDX = range(0, 150, 5)          # 30 keyframes
QUERY_IDX = (2, 33, 61, 88, 117, 146)
# Peak-RSS map: 100 keyframes spread over the whole kitchen, XFeat 2000 + NetVLAD (as shipped).
RSS_MAP_IDX = range(0, 1000, 10)
RSS_QUERY_IDX = (5, 155, 305, 455, 605, 755, 905)
# Measured (docs/bench_memory.md, "Tests"), 2 threads, this map and these queries. The bound is on
# private (anonymous) memory: the file-backed part of RSS (shared libraries, the mapped map) is not
# the code's doing and depends on the page cache. The private memory of the networks themselves
# depends on the CPU and the engine's precision (bf16 where the CPU has it), so what tells lazy views
# from every view built up front (the former Localizer) is the difference between the two processes,
# held against the bytes of the views the lazy one does not build; the total is held to the product's
# goal (400 MB).
ANON_BOUND_MIB = 205
RSS_BOUND_MIB = 381       # 400 MB


@pytest.fixture(scope="module")
def kitchen(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    path = tmp_path_factory.mktemp("mem") / "kitchen.map"
    build_map(src.with_indices(MAP_IDX), path, features="xfeat", max_features=1024, calib_frames=10)
    return src, path


def _eager_views(path) -> list[KeyframeView]:
    """Every keyframe's view built up front from a map read wholly into memory (the former Localizer)."""
    m = load_map(path, mmap=False)
    small = m.small_intrinsics
    out = []
    for k in range(len(m)):
        a, b = int(m.kp_offsets[k]), int(m.kp_offsets[k + 1])
        from rgbd_reloc.runtime.features.base import Features
        feats = Features(m.keypoints[a:b], m.descriptors[a:b].astype(np.float32), m.scores[a:b])
        out.append(KeyframeView(str(m.names[k]), np.asarray(m.T_wc[k]), feats, m.points_w[a:b].astype(np.float64),
                                m.valid[a:b].astype(bool), m.depth_small[k].astype(np.float32) / 1000.0, small))
    return out


def test_lazy_views_give_the_same_poses_as_eager_ones(kitchen):
    src, path = kitchen
    queries = [src[i] for i in QUERY_IDX]
    eager = Localizer.from_map(path, alpha="auto", topk=3)
    views = _eager_views(path)
    eager.view = lambda k: views[int(k)]
    # The smallest cache (top-k): views are pushed out and read again between queries.
    lazy = Localizer.from_map(path, alpha="auto", topk=3, view_cache=3)
    ref = [eager.localize(q.color(), q.depth(), q.intrinsics) for q in queries]
    for rnd in range(2):
        got = [lazy.localize(q.color(), q.depth(), q.intrinsics) for q in queries]
        for q, r, g in zip(queries, ref, got):
            assert (g.ok, g.retrieved, g.inliers, g.method) == (r.ok, r.retrieved, r.inliers, r.method), q.name
            if r.ok:
                np.testing.assert_array_equal(g.pose, r.pose, err_msg=f"{q.name}, round {rnd}")
        assert len(lazy._views) <= 3
    assert sum(r.ok for r in ref) >= 5


def test_views_are_read_on_demand_and_not_through_the_mapping(kitchen):
    _, path = kitchen
    loc = Localizer.from_map(path, topk=2, view_cache=4)
    assert len(loc._views) == 0                      # nothing read before a query needs it
    m = loc.map
    k = len(m) // 2
    v = loc.view(k)
    a, b = int(m.kp_offsets[k]), int(m.kp_offsets[k + 1])
    np.testing.assert_array_equal(v.features.descriptors, np.asarray(m.descriptors[a:b], np.float32))
    np.testing.assert_array_equal(v.points_w, np.asarray(m.points_w[a:b], np.float64))
    np.testing.assert_array_equal(v.depth, np.asarray(m.depth_small[k], np.float32) / 1000.0)
    assert v.features.descriptors.dtype == np.float32 and v.points_w.dtype == np.float64
    for arr, src in ((v.features.keypoints, m.keypoints), (v.features.scores, m.scores)):
        assert not np.shares_memory(arr, src)       # a private copy: the map's pages are not kept mapped
    assert loc.view(k) is v                         # cached, with its ICP target (KeyframeView.cache)
    for j in range(5):
        loc.view(j)
    assert len(loc._views) == 4 and k not in loc._views
    # read_rows at the ends of a file and empty ranges.
    for name in ("keypoints", "valid", "depth_small"):
        arr = getattr(m, name)
        for lo, hi in ((0, 1), (len(arr) - 3, len(arr)), (5, 5)):
            np.testing.assert_array_equal(read_rows(arr, lo, hi), np.asarray(arr[lo:hi]))


_CHILD = textwrap.dedent("""
    import json, sys
    from rgbd_reloc.runtime.bench.latency import rss_mib
    from rgbd_reloc.runtime.io.frames import open_frames
    from rgbd_reloc.runtime.localizer import Localizer
    map_path, frames, idx, eager = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4] == "eager"
    loc = Localizer.from_map(map_path, alpha="auto", threads=2, **({"view_cache": 10**6} if eager else {}))
    if eager:
        for k in range(len(loc.map)):
            loc.view(k)
    src = open_frames(frames)
    by = {f.index: f for f in src}
    ok = sum(loc.localize(by[i].color(), by[i].depth(), src.intrinsics).ok for i in idx)
    print(json.dumps({"ok": ok, "views": len(loc._views), **rss_mib()}))
""")


@pytest.fixture(scope="module")
def rss_map(kitchen_dir, tmp_path_factory):
    src = open_frames(kitchen_dir)
    path = tmp_path_factory.mktemp("rss") / "kitchen-100.map"
    build_map(src.with_indices(RSS_MAP_IDX), path, features="xfeat", global_desc="netvlad", max_features=2000,
              calibrate=True, calib_frames=10)
    return path


def _view_mib(map_path) -> float:
    """MiB of every keyframe's view together: the arrays ``KeyframeView`` holds (float32 keypoints,
    descriptors and scores, float64 points, the valid mask, the float32 small depth)."""
    m = load_map(map_path)
    n = len(m.keypoints)
    per_kp = 4 * (2 + m.descriptors.shape[1] + 1) + 8 * 3 + 1
    return (n * per_kp + 4 * m.depth_small[0].size * len(m)) / 2**20


def _child_peak(map_path, kitchen_dir, mode) -> dict:
    # Two threads everywhere: per-thread buffers of onnxruntime and BLAS scale with the thread count.
    env = dict(os.environ, OMP_NUM_THREADS="2", OPENBLAS_NUM_THREADS="2", MKL_NUM_THREADS="2")
    r = subprocess.run([sys.executable, "-c", _CHILD, str(map_path), str(kitchen_dir), json.dumps(RSS_QUERY_IDX),
                        mode], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_peak_rss_of_a_localizing_process_stays_under_the_bound(rss_map, kitchen_dir):
    if not sys.platform.startswith("linux"):
        pytest.skip("reads /proc/self/status")
    lazy = _child_peak(rss_map, kitchen_dir, "lazy")
    assert lazy["ok"] >= 5, lazy
    assert lazy["views"] <= 16
    assert lazy["anon"] <= ANON_BOUND_MIB, f"private memory {lazy['anon']} MiB over {ANON_BOUND_MIB} MiB: {lazy}"
    assert lazy["peak"] <= RSS_BOUND_MIB, f"peak RSS {lazy['peak']} MiB over the {RSS_BOUND_MIB} MiB bound: {lazy}"
    # The measure can see the former behaviour (every keyframe's view resident): the eager process
    # holds at least half the bytes of the views the lazy one left unbuilt on top of its memory.
    eager = _child_peak(rss_map, kitchen_dir, "eager")
    assert eager["views"] == len(RSS_MAP_IDX)
    unbuilt = _view_mib(rss_map) * (len(RSS_MAP_IDX) - lazy["views"]) / len(RSS_MAP_IDX)
    assert eager["anon"] - lazy["anon"] > 0.5 * unbuilt, (eager, lazy, unbuilt)
