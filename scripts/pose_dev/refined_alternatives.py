"""The mixed pose against the other poses the same evidence gives, and what its error follows.

    python scripts/pose_dev/refined_alternatives.py --out /tmp/alts \\
        /tmp/suite-full/hall/query-rotation=MAP [QUERIES=MAP ...]

Each QUERIES folder is localized against its MAP with the defaults (``run_queries``, OUT/<n>),
``estimate._refined_pose`` wrapped so that, wherever the refinement is refused and the mixed pose
(the refined centre with the colour's rotation) is reported, it also records: the feature pose, the
refined pose, the two blended by their information (the features' 3D-3D, the depth's point-to-plane
at the refined pose), the colour's rotation at the centre halfway between them, and two more ICP
refinements with the colour's rotation at their centre: from the feature pose reflected through the
refined centre ("mirror start") and over every pyramid level from the feature pose ("coarse to
fine"), and the centres along the depth's weakest direction that the colour's reprojection prefers
("valley", ``_valley``); with the colour keypoints' median reprojection of each. Printed, over every
such query of all the folders: each pose's position error over the inliers' range (median, p90) and
how many are within 5 cm / 5 deg, also for the mixed or the coarse-to-fine pose, whichever
reprojects better; how many wrong and correct mixed poses a gate on the distance from the mixed
pose's centre to the trimmed valley's would refuse; then, of the mixed pose, |cos| between its
error and the weakest direction of the depth's information, and the correlation of its error with
the sigma that information predicts.

A synthetic folder (``reloc-synth``; its scene.json one folder up) also gives the true pose at the
depth image's instant (``depth_delay`` after the colour's): for every mixed pose off by more than
5 cm / 5 deg, the refined pose against it, the depth's fit (rmse, fitness) at both, and where the
ICP lands when started at it (BENCHMARKS.md "Session 18", "Session 19"). A development tool: it
patches the module.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

import rgbd_reloc.runtime.localizer as localizer
import rgbd_reloc.runtime.pose.estimate as estimate
from rgbd_reloc.runtime.core.geometry import inv_se3, rotation_error_deg, se3
from rgbd_reloc.runtime.eval.metrics import frame_status
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig
from rgbd_reloc.runtime.pose.covariance import point_information
from rgbd_reloc.runtime.pose.icp import depth_evidence
from rgbd_reloc.runtime.runner import run_queries

_seen: dict = {}
_truth: dict = {}      # frame name -> (T_wc at the colour's instant, at the depth's), synthetic folders


def _depth_instants(queries: Path) -> dict:
    """``{name: (T_colour, T_depth)}`` of a synthetic query walk (the two the same on a loop walk),
    from the scene.json of the folder above it; {} for any other folder."""
    meta_path, info = queries / "meta.json", queries.parent / "scene.json"
    meta = json.loads(meta_path.read_text()).get("synthetic") if meta_path.is_file() else None
    if not meta or not info.is_file():
        return {}
    from rgbd_reloc.export.synth.scene import SceneConfig, build_scene
    scene = build_scene(int(meta["seed"]), SceneConfig.from_dict(json.loads(info.read_text())["config"]))
    if meta["walk"] not in scene.paths:
        return {}
    Tc, Td = scene.poses(meta["walk"]), scene.depth_poses(meta["walk"])
    return {f.name: (Tc[i], Td[i]) for i, f in enumerate(open_frames(queries))}


def _apart(A, B) -> tuple[float, float]:
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), rotation_error_deg(A, B)


def _blend(T_feat, T_ref, info_feat, info_depth):
    """The pose between the feature and refined poses that their informations weigh (linearised at
    the feature pose: position, then the rotation vector applied on the left)."""
    x_ref = np.concatenate([T_ref[:3, 3] - T_feat[:3, 3], cv2.Rodrigues(T_ref[:3, :3] @ T_feat[:3, :3].T)[0].ravel()])
    x = np.linalg.solve(info_feat + info_depth + 1e-9 * np.eye(6), info_depth @ x_ref)
    return se3(cv2.Rodrigues(x[3:])[0] @ T_feat[:3, :3], T_feat[:3, 3] + x[:3])


def _valley(T_ref, v, Xw, uv, intr, at_range, steps=41, reach=0.1):
    """The centre along the depth's weakest direction ``v`` through the refined centre that the
    colour decides: over ``steps`` centres within ``reach`` of the inliers' range either side, each
    with the colour's rotation, the one of least median reprojection ("valley (median)") and of
    least mean squared reprojection trimmed at 3x the refined centre's median ("valley (trimmed)")."""
    C = T_ref[:3, 3]
    poses = [estimate.colour_rotation(se3(T_ref[:3, :3], C + s * v), Xw, uv, intr)
             for s in np.linspace(-reach * at_range, reach * at_range, steps)]
    errs = [estimate._reprojection_errors(inv_se3(P), Xw, uv, intr) for P in poses]
    cap = 3.0 * max(float(np.median(errs[steps // 2])), 1e-6)
    med = [float(np.median(e)) for e in errs]
    trim = [float(np.mean(np.minimum(e, cap) ** 2)) for e in errs]
    return {"valley (median)": poses[int(np.argmin(med))], "valley (trimmed)": poses[int(np.argmin(trim))]}


def _patch():
    refine_pose, inlier_stats, refined_pose, decision = (estimate.refine_pose, estimate._inlier_stats,
                                                         estimate._refined_pose, localizer._decision)

    localize_frame = localizer.Localizer.localize_frame

    def frame(self, fr):
        _seen["name"] = fr.name
        return localize_frame(self, fr)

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
        icp = lambda start, **kw: refine_pose(_seen["depth"], _seen["intr"], _seen["cands"], start,  # noqa: E731
                                              _seen["icp"], scene=_seen["scene"], **kw)
        mirror = se3(T_feat[:3, :3], 2 * T_ref[:3, 3] - T_feat[:3, 3])
        for name, r in (("mirror start", icp(mirror)), ("coarse to fine", icp(T_feat, all_levels=True))):
            if r is not None:
                alts[name] = estimate.colour_rotation(r, Xw, uv, intr)
        alts.update(_valley(T_ref, V[:, -1], Xw, uv, intr, float(np.median(_seen["Pc"][:, 2]))))
        reproj = {k: estimate._median_reprojection(v, Xw, uv, intr) for k, v in alts.items()}
        reproj["mixed (reported)"] = estimate._median_reprojection(T, Xw, uv, intr)
        extra = {}
        truth = _truth.get(_seen.get("name"))
        if truth is not None and frame_status({"ok": True, "pose": T}, truth[0]) != "correct":
            fit = [depth_evidence(_seen["depth"], _seen["intr"], _seen["cands"], P, _seen["icp"], scene=_seen["scene"])
                   for P in (T_ref, truth[1])]
            back = icp(truth[1])
            extra["truth"] = {"refined_vs_depth_instant": _apart(T_ref, truth[1]),
                              "feature_vs_depth_instant": _apart(T_feat, truth[1]),
                              "fit_refined": [fit[0]["rmse"], fit[0]["fitness"]],
                              "fit_truth": [fit[1]["rmse"], fit[1]["fitness"]],
                              "icp_from_truth": None if back is None else _apart(back, truth[1])}
        return T, {**out, "alternatives": {k: np.asarray(v).tolist() for k, v in alts.items()},
                   "reprojection_alternatives": reproj, **extra,
                   "weak_direction": V[:, -1].tolist(), "weak_sigma": float(np.sqrt(max(w[-1], 0.0)))}

    def record(est, conf):
        d = decision(est, conf)
        det = getattr(est, "details", None) or {}
        for k in ("alternatives", "reprojection_alternatives", "truth", "weak_direction", "weak_sigma",
                  "inlier_range"):
            if k in det:
                d["x_" + k] = det[k]
        return d

    estimate.refine_pose, estimate._inlier_stats, estimate._refined_pose = refine, stats, decide
    localizer._decision = record
    localizer.Localizer.localize_frame = frame


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("pairs", nargs="+", metavar="QUERIES=MAP")
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    _patch()
    rel, status, cosines, sigmas, wrong, gap = {}, {}, [], [], [], []
    for n, pair in enumerate(a.pairs):
        queries, _, rmap = pair.partition("=")
        out = a.out / str(n)
        _truth.clear()
        _truth.update(_depth_instants(Path(queries)))
        run_queries(queries, rmap, out, pose=PoseConfig(), log=lambda m: None)
        gt = {f.name: f.pose for f in open_frames(queries)}
        for line in (out / "results.jsonl").read_text().splitlines():
            r = json.loads(line)
            d = r.get("decision") or {}
            if not r["ok"] or "x_alternatives" not in d:
                continue
            G, rng = gt[r["name"]], d["x_inlier_range"]
            alts = [("mixed (reported)", r["pose"])] + list(d["x_alternatives"].items())
            rp = d["x_reprojection_alternatives"]
            if "coarse to fine" in rp:
                pick = min(("mixed (reported)", "coarse to fine"), key=lambda k: rp[k])
                alts.append(("mixed or coarse to fine, the lower reprojection", dict(alts)[pick]))
            if "x_truth" in d:
                wrong.append((queries, r["name"], d["x_truth"]))
            for name, T in alts:
                e = np.asarray(T)[:3, 3] - G[:3, 3]
                rel.setdefault(name, []).append(float(np.linalg.norm(e)) / rng)
                status.setdefault(name, []).append(frame_status({"ok": True, "pose": T}, G) == "correct")
                if name == "valley (trimmed)":        # how far the colour's valley moves the centre
                    gap.append((float(np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(r["pose"])[:3, 3])) / rng,
                                status["mixed (reported)"][-1], Path(queries).name))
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
    if wrong:
        print("\nwrong mixed poses against the true pose at the depth's instant (position cm / rotation deg;"
              " the depth's rmse mm / fitness):")
        for q, name, t in wrong:
            cm = lambda a: f"{100 * a[0]:.1f} cm / {a[1]:.2f} deg"  # noqa: E731
            print(f"  {Path(q).parent.name}/{Path(q).name} {name}: refined {cm(t['refined_vs_depth_instant'])}, "
                  f"feature {cm(t['feature_vs_depth_instant'])}; fit at the refined pose "
                  f"{1e3 * t['fit_refined'][0]:.2f} mm / {t['fit_refined'][1]:.3f}, at the truth "
                  f"{1e3 * t['fit_truth'][0]:.2f} mm / {t['fit_truth'][1]:.3f}; ICP from the truth lands "
                  + ("nowhere" if t["icp_from_truth"] is None else cm(t["icp_from_truth"])) + " from it")
    if gap:
        print("\nthe trimmed valley's centre this far from the mixed pose's or more (over the range), as a gate "
              "would refuse: wrong / correct mixed poses, by query folder")
        for th in (0.0075, 0.0125, 0.0175):            # between the grid steps of 0.5 %
            by = {}
            for g, ok, q in gap:
                by.setdefault(q, [0, 0])[int(ok)] += int(g >= th)
            print(f"  {100 * th:.2f} %: " + ", ".join(f"{q} {w} / {c}" for q, (w, c) in by.items()))
    mixed = np.asarray(rel["mixed (reported)"])
    print(f"mixed pose: median |cos(error, the depth's weakest direction)| {np.median(cosines):.2f}; "
          f"correlation of its error with that direction's sigma {np.corrcoef(mixed, sigmas)[0, 1]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
