"""On the real kitchen-hard protocol (the shared tool's split, the map built as a user builds it):
the covariance's calibration against the trusted queries, and the same run from a ROS 2 bag.

- Of the localized trusted queries, the share whose position error lies inside the 95 % ellipsoid
  of the reported covariance is between 85 % and 99 % (issue 16's bar).
- ``reloc-run`` on a bag (mcap) of the query frames localizes the same frames to the same poses,
  with the same full success, as on the frame directory.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from rgbd_reloc.runtime.bench.suite import read_results, read_trusted
from rgbd_reloc.runtime.eval.metrics import covariance_coverage
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.mapping.build import build_map
from rgbd_reloc.runtime.runner import run_queries


@pytest.fixture(scope="module")
def hard(make_split_tool, tmp_path_factory):
    root = tmp_path_factory.mktemp("kh")
    subprocess.run([sys.executable, str(make_split_tool), "kitchen-hard", str(root / "kitchen-hard")],
                   check=True, capture_output=True)
    split = root / "kitchen-hard"
    mpath = build_map(split / "map", root / "map", features="xfeat")
    run = root / "run-dir"
    s = run_queries(split / "query", mpath, run, log=lambda m: None)
    return split, mpath, run, s


def test_covariance_covers_the_trusted_queries(hard):
    split, _, run, s = hard
    keep = read_trusted(split / "query" / "trusted.txt")
    gt = {f.name: f.pose for f in open_frames(split / "query") if f.index in keep}
    cov = covariance_coverage(read_results(run), gt)
    assert cov["poses"] >= 55, cov                    # the trusted queries localized (59 of 59 in BENCHMARKS.md)
    assert 0.85 <= cov["position"] <= 0.99, cov
    assert cov["rotation"] >= 0.85, cov


def test_a_bag_of_the_queries_localizes_alike(hard, tmp_path):
    from rgbd_reloc.runtime.ros.bag import write_frames_bag
    split, mpath, run, s = hard
    write_frames_bag(split / "query", tmp_path / "q-bag", storage="mcap")
    sb = run_queries(tmp_path / "q-bag", mpath, tmp_path / "run-bag", log=lambda m: None,
                     bag={"cache_dir": tmp_path / "bags"})
    assert sb["frames"] == s["frames"] == 100
    assert sb["metrics"]["success_5cm_5deg"] == s["metrics"]["success_5cm_5deg"] >= 0.9
    a = {r["timestamp"]: r for r in read_results(run)}
    b = {r["timestamp"]: r for r in read_results(tmp_path / "run-bag")}
    assert sorted(a) == pytest.approx(sorted(b), abs=1e-6)
    same = 0
    for ta, tb in zip(sorted(a), sorted(b)):
        ra, rb = a[ta], b[tb]
        assert ra["ok"] == rb["ok"], (ra["name"], ra["reason"], rb["reason"])
        if ra["ok"]:
            same += np.allclose(ra["pose"], rb["pose"], atol=1e-6)
    assert same == sum(r["ok"] for r in a.values())
