"""Which queries one pose configuration localizes and another refuses, over a suite's runs, and why.

    python scripts/pose_dev/config_diff.py RUNS [RUNS ...] [--refused default] [--other baseline] [--scale suite|none]

``RUNS``: ``--out`` folders of ``reloc-bench suite`` (``RUNS/<protocol>/<config>-alpha-.../``),
whose ``summary.json`` names each protocol's query folder. For every query that the ``--refused``
configuration did not report and the ``--other`` did, prints the protocol, the query, the refusal
and the other's error; then the refusals tallied over all the folders, split by whether the other's pose was correct.
Correct: within 5 cm and 5 deg, or with ``--scale suite`` within 5 cm times the protocol's scale in
the suite's ``suite.json`` (desk 0.25, room 1, hall 2; 1 for a protocol not in it), the figure of
BENCHMARKS.md "Session 24".
"""
from __future__ import annotations

import argparse
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error
from rgbd_reloc.runtime.io.frames import open_frames


def _records(run: Path) -> dict:
    return {r["name"]: r for r in (json.loads(line) for line in (run / "results.jsonl").read_text().splitlines())}


def _run(protocol_dir: Path, config: str) -> Path | None:
    found = sorted(p for p in protocol_dir.glob(f"{config}-alpha-*") if (p / "results.jsonl").is_file())
    return found[0] if found else None


def _suite_scales(query_dir: Path) -> dict:
    """Protocol name -> scale of the suite.json above a query folder (empty when there is none)."""
    for up in (query_dir.parent, query_dir.parent.parent):
        f = up / "suite.json"
        if f.is_file():
            return {p["name"]: float(p.get("scale", 1.0)) for p in json.loads(f.read_text()).get("protocols", [])}
    return {}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--refused", default="default", help="the configuration whose refusals are listed")
    ap.add_argument("--other", default="baseline", help="the configuration that reported a pose")
    ap.add_argument("--scale", choices=("suite", "none"), default="none",
                    help="suite: correct within 5 cm x the protocol's suite scale; none: within 5 cm")
    ap.add_argument("--only", default="", help="protocol name prefix, e.g. desk")
    a = ap.parse_args(argv)
    tally = {True: Counter(), False: Counter()}
    for pdir in sorted(p for runs in a.runs for p in runs.iterdir() if p.is_dir() and p.name.startswith(a.only)):
        ra, rb = _run(pdir, a.refused), _run(pdir, a.other)
        if ra is None or rb is None:
            continue
        query = Path(json.loads((ra / "summary.json").read_text())["queries"])
        scale = _suite_scales(query).get(pdir.name, 1.0) if a.scale == "suite" else 1.0
        gt = {f.name: f.pose for f in open_frames(query) if f.pose is not None}
        A, B = _records(ra), _records(rb)
        for name, r in A.items():
            b = B.get(name)
            if r.get("ok") or b is None or not b.get("ok") or name not in gt:
                continue
            T = np.asarray(b["pose"], np.float64)
            t, d = translation_error(T, gt[name]), rotation_error_deg(T, gt[name])
            right = bool(t <= 0.05 * scale and d <= 5.0)
            why = re.sub(r"\s*\(.*", "", r["reason"].split(";")[0]).strip()
            tally[right][why] += 1
            print(f"{pdir.parent.name}/{pdir.name} {name} {a.other} {'correct' if right else 'wrong'} ({100 * t:.1f} cm, {d:.1f} deg) | "
                  f"{a.refused}: {r['reason'][:140]}")
    for right in (True, False):
        print(f"\nrefused by {a.refused}, {a.other}'s pose {'correct' if right else 'wrong'}: "
              f"{sum(tally[right].values())}")
        for why, n in tally[right].most_common():
            print(f"  {n:4d}  {why}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
