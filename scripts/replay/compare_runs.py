"""Do two trees of reloc-run output folders give identical poses? (the behaviour-unchanged check)

    python scripts/replay/compare_runs.py REF NEW [--maps REF_CACHE NEW_CACHE]

REF and NEW hold run folders (each with results.jsonl) at the same relative paths, as
``reloc-bench suite ... --out REF`` writes them (docs/INTERFACES.md). Per frame it compares the
status, reason, pose, inlier and correspondence counts, method, retrieved keyframes, their
distances, alpha, the query statistics and the pose decision: everything but the timings. With
``--maps`` it also compares every map both caches built: the header (but its build time) and the
bytes of every array. Exit status 0 when everything is identical, 1 otherwise, with the first
differences printed.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

SKIP = {"timings_ms"}               # wall-clock: differs run to run
HEADER_SKIP = {"build_seconds", "created_unix", "checksums"}   # wall-clock; sums of the arrays compared below


def _records(path: Path) -> dict[str, dict]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            out[r["name"]] = {k: v for k, v in r.items() if k not in SKIP}
    return out


def compare_runs(ref: Path, new: Path, show: int = 10) -> tuple[int, int, list[str]]:
    """(frames compared, run folders compared, differences)."""
    diffs, frames, runs = [], 0, 0
    for rp in sorted(ref.rglob("results.jsonl")):
        rel = rp.parent.relative_to(ref)
        np_ = new / rel / "results.jsonl"
        if not np_.is_file():
            diffs.append(f"{rel}: missing in {new}")
            continue
        a, b = _records(rp), _records(np_)
        runs += 1
        if set(a) != set(b):
            diffs.append(f"{rel}: frames differ ({len(a)} against {len(b)})")
        for name in sorted(set(a) & set(b)):
            frames += 1
            if a[name] != b[name]:
                keys = sorted(k for k in set(a[name]) | set(b[name]) if a[name].get(k) != b[name].get(k))
                diffs.append(f"{rel}/{name}: {', '.join(keys)} differ")
    return frames, runs, diffs


def compare_maps(ref_cache: Path, new_cache: Path) -> tuple[int, list[str]]:
    """(maps compared, differences): the maps are matched by their cache key (folder name)."""
    diffs, n = [], 0
    for rh in sorted(ref_cache.glob("*/header.json")):
        nh = new_cache / rh.parent.name / "header.json"
        if not nh.is_file():
            diffs.append(f"map {rh.parent.name}: missing in {new_cache}")
            continue
        n += 1
        a = {k: v for k, v in json.loads(rh.read_text()).items() if k not in HEADER_SKIP}
        b = {k: v for k, v in json.loads(nh.read_text()).items() if k not in HEADER_SKIP}
        if a != b:
            diffs.append(f"map {rh.parent.name}: header keys {sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))}")
        for arr in sorted(rh.parent.glob("*.npy")):
            other = nh.parent / arr.name
            if not other.is_file() or not np.array_equal(np.load(arr, allow_pickle=False),
                                                         np.load(other, allow_pickle=False)):
                diffs.append(f"map {rh.parent.name}: {arr.name} differs")
    return n, diffs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ref", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--maps", nargs=2, type=Path, metavar=("REF_CACHE", "NEW_CACHE"))
    a = ap.parse_args(argv)
    frames, runs, diffs = compare_runs(a.ref, a.new)
    print(f"{frames} frames in {runs} runs compared")
    if a.maps:
        n, d = compare_maps(*a.maps)
        print(f"{n} maps compared (header and every array)")
        diffs += d
    for d in diffs[:20]:
        print("  " + d)
    print("identical" if not diffs else f"{len(diffs)} differences")
    return 0 if not diffs else 1


if __name__ == "__main__":
    sys.exit(main())
