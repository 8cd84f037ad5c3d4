"""The mixed pose against the other poses the same evidence gives, and what its error follows.

    python scripts/pose_dev/refined_alternatives.py --out /tmp/alts \\
        /tmp/suite-full/hall/query-rotation=MAP [QUERIES=MAP ...]

Each QUERIES folder is localized against its MAP with the defaults (``run_queries``, OUT/<n>),
``estimate._refined_pose`` wrapped so that, wherever the refinement is refused and the mixed pose
(the refined centre with the colour's rotation) is reported, it also records: the feature pose, the
refined pose, the two blended by their information (the features' 3D-3D, the depth's point-to-plane
at the refined pose) and the colour's rotation at the centre halfway between them. Printed, over
every such query of all the folders: each pose's position error over the inliers' range (median,
p90) and how many are within 5 cm / 5 deg; then, of the mixed pose, |cos| between its error and the
weakest direction of the depth's information, and the correlation of its error with the sigma that
information predicts (BENCHMARKS.md "Session 18"). A development tool: it patches the module.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

import rgbd_reloc.runtime.localizer as localizer
import rgbd_reloc.runtime.pose.estimate as estimate
from rgbd_reloc.runtime.core.geometry import se3
from rgbd_reloc.runtime.eval.metrics import frame_status
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig
from rgbd_reloc.runtime.pose.covariance import point_information
from rgbd_reloc.runtime.pose.icp import depth_evidence
from rgbd_reloc.runtime.runner import run_queries

_seen: dict = {}


def _blend(T_feat, T_ref, info_feat, info_depth):
    """The pose between the feature and refined poses that their informations weigh (linearised at
    the feature pose: position, then the rotation vector applied on the left)."""
    x_ref = np.concatenate([T_ref[:3, 3] - T_feat[:3, 3], cv2.Rodrigues(T_ref[:3, :3] @ T_feat[:3, :3].T)[0].ravel()])
    x = np.linalg.solve(info_feat + info_depth + 1e-9 * np.eye(6), info_depth @ x_ref)
    return se3(cv2.Rodrigues(x[3:])[0] @ T_feat[:3, :3], T_feat[:3, 3] + x[:3])


def _patch():
    refine_pose, inlier_stats, refined_pose, decision = (estimate.refine_pose, estimate._inlier_stats,
                                                         estimate._refined_pose, localizer._decision)

    def refine(query_depth, intr, cands, T, conf, scene=None):
        _seen.update(depth=query_depth, intr=intr, cands=cands, icp=conf, scene=scene)
        return refine_pose(query_depth, intr, cands, T, conf, scene=scene)

    def stats(T, inl, qi, Xw, method, lifted, conf):
        c = inlier_stats(T, inl, qi, Xw, method, lifted, conf)
        _seen.update(Pc=c.Pc, Xin=Xw[inl])
        return c

    def decide(T_feat, T_ref, Xw, uv, intr, conf):
        T, out = refined_pose(T_feat, T_ref, Xw, uv, intr, conf)
        if "reprojection_mixed_px" not in out:       # no mixed pose was formed: nothing to compare
            return T, out
        ev = depth_evidence(_seen["depth"], _seen["intr"], _seen["cands"], T_ref, _seen["icp"], scene=_seen["scene"],
                            information=True)
        if ev is None:
            return T, out
        info_feat, info_depth = point_information(_seen["Pc"], _seen["Xin"], T_feat)[0], ev["information"]
        half = T_ref.copy()
        half[:3, 3] = 0.5 * (T_ref[:3, 3] + T_feat[:3, 3])
        cov = np.linalg.pinv(info_depth)[:3, :3]
        w, V = np.linalg.eigh(cov)
        alts = {"feature": T_feat, "refined": T_ref, "blend": _blend(T_feat, T_ref, info_feat, info_depth),
                "halfway": estimate.colour_rotation(half, Xw, uv, intr)}
        return T, {**out, "alternatives": {k: np.asarray(v).tolist() for k, v in alts.items()},
                   "weak_direction": V[:, -1].tolist(), "weak_sigma": float(np.sqrt(max(w[-1], 0.0)))}

    def record(est, conf):
        d = decision(est, conf)
        det = getattr(est, "details", None) or {}
        for k in ("alternatives", "weak_direction", "weak_sigma", "inlier_range"):
            if k in det:
                d["x_" + k] = det[k]
        return d

    estimate.refine_pose, estimate._inlier_stats, estimate._refined_pose = refine, stats, decide
    localizer._decision = record


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", metavar="QUERIES=MAP")
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    _patch()
    rel, status, cosines, sigmas = {}, {}, [], []
    for n, pair in enumerate(a.pairs):
        queries, _, rmap = pair.partition("=")
        out = a.out / str(n)
        run_queries(queries, rmap, out, pose=PoseConfig(), log=lambda m: None)
        gt = {f.name: f.pose for f in open_frames(queries)}
        for line in (out / "results.jsonl").read_text().splitlines():
            r = json.loads(line)
            d = r.get("decision") or {}
            if not r["ok"] or "x_alternatives" not in d:
                continue
            G, rng = gt[r["name"]], d["x_inlier_range"]
            for name, T in [("mixed (reported)", r["pose"])] + list(d["x_alternatives"].items()):
                e = np.asarray(T)[:3, 3] - G[:3, 3]
                rel.setdefault(name, []).append(float(np.linalg.norm(e)) / rng)
                status.setdefault(name, []).append(frame_status({"ok": True, "pose": T}, G) == "correct")
                if name == "mixed (reported)":
                    cosines.append(abs(float(np.dot(e, d["x_weak_direction"]))) / max(float(np.linalg.norm(e)), 1e-12))
                    sigmas.append(d["x_weak_sigma"] / rng)
    if not rel:
        print("no query took the mixed pose")
        return 0
    print("| pose | position error / range: median | p90 | within 5 cm / 5 deg |")
    print("|---|---|---|---|")
    for name, v in rel.items():
        print(f"| {name} | {100 * np.median(v):.2f} % | {100 * np.percentile(v, 90):.2f} % | "
              f"{sum(status[name])} of {len(v)} |")
    mixed = np.asarray(rel["mixed (reported)"])
    print(f"mixed pose: median |cos(error, the depth's weakest direction)| {np.median(cosines):.2f}; "
          f"correlation of its error with that direction's sigma {np.corrcoef(mixed, sigmas)[0, 1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
