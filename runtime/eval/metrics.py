"""The relocalization metrics of shared/README.md, from per-frame results and ground truth.

Per protocol: translation success (<= 5 cm), rotation success (<= 5 deg), full success (both), the
same at 10 cm / 10 deg, median translation (cm) and rotation (deg) errors over all queries with a
query without pose counted as infinite, retrieval recall@1 and @5 (a retrieved keyframe is right
within 30 cm and 30 deg of the query's true pose), the precision of the reported poses (share of
them within 5 cm / 5 deg) and the share of queries reported as localized.

With a ``length_scale`` (the map's median depth over the kitchen's 1.88 m, the factor the pose
stage scales its lengths by), full success and precision also at 5 cm times that factor and 5 deg:
the same accuracy relative to the scene at every range (a desk at a third of the kitchen's range
held to a third of 5 cm). The 5 cm figure stays the headline; this one says how much of a
difference between scales is the fixed 5 cm being looser at a desk and stricter at a hall.

``covariance_coverage``: how well the reported covariances describe the errors, the share of
reported poses whose position (and rotation) error lies inside the 95 % ellipsoid of its covariance.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.geometry import rotation_error_deg, translation_error
from ..pose.covariance import CHI2_3_95, mahalanobis

RETRIEVAL_T, RETRIEVAL_R = 0.30, 30.0
SUCCESS_T, SUCCESS_R = 0.05, 5.0        # full success: within 5 cm and 5 degrees


def _pose_errors(T_est, T_gt) -> tuple[float, float]:
    """(translation metres, rotation degrees); (inf, inf) when there is no estimate."""
    if T_est is None:
        return math.inf, math.inf
    return translation_error(np.asarray(T_est), T_gt), rotation_error_deg(np.asarray(T_est), T_gt)


def frame_status(record: dict, T_gt) -> str:
    """One results.jsonl record against its ground truth: "correct" (a pose within 5 cm and 5
    degrees), "wrong" (a pose outside) or "refused" (none)."""
    if not record.get("ok") or record.get("pose") is None:
        return "refused"
    t, a = _pose_errors(np.asarray(record["pose"], dtype=np.float64), np.asarray(T_gt))
    return "correct" if t <= SUCCESS_T and a <= SUCCESS_R else "wrong"


def evaluate(results: list[dict], ground_truth: dict, keyframe_poses: dict | None = None,
             length_scale: float | None = None) -> dict:
    """The metrics over the queries that have ground truth.

    ``results``: dicts with ``name``, ``ok``, ``pose`` (4x4 nested list or array, or None) and
    ``retrieved`` (keyframe names, nearest first). ``ground_truth``: query name -> T_wc.
    ``keyframe_poses``: keyframe name -> T_wc (needed for the recall figures). ``length_scale``:
    the factor of ``success_scaled`` and ``precision_scaled`` (module doc); None: not given.
    """
    rows = [r for r in results if r["name"] in ground_truth]
    n = len(rows)
    te, re_, reported, r1, r5 = [], [], [], [], []
    for r in rows:
        gt = np.asarray(ground_truth[r["name"]])
        pose = r.get("pose") if r.get("ok") else None
        t, a = _pose_errors(None if pose is None else np.asarray(pose, dtype=np.float64), gt)
        te.append(t)
        re_.append(a)
        reported.append(pose is not None)
        if keyframe_poses is not None:
            hits = []
            for name in r.get("retrieved", [])[:5]:
                K = keyframe_poses.get(name)
                hits.append(K is not None and translation_error(K, gt) <= RETRIEVAL_T
                            and rotation_error_deg(K, gt) <= RETRIEVAL_R)
            r1.append(bool(hits[:1] and hits[0]))
            r5.append(any(hits))
    te, re_, reported = np.array(te, float), np.array(re_, float), np.array(reported, bool)

    def share(mask) -> float:
        return float(np.mean(mask)) if n else float("nan")

    s5 = (te <= SUCCESS_T) & (re_ <= SUCCESS_R)
    out = {
        "queries": n,
        "translation_success_5cm": share(te <= SUCCESS_T),
        "rotation_success_5deg": share(re_ <= SUCCESS_R),
        "success_5cm_5deg": share(s5),
        "success_10cm_10deg": share((te <= 0.10) & (re_ <= 10.0)),
        "median_translation_cm": float(np.median(te) * 100) if n else float("nan"),
        "median_rotation_deg": float(np.median(re_)) if n else float("nan"),
        "reported": share(reported),
        "precision_5cm_5deg": float(s5[reported].mean()) if reported.any() else float("nan"),
        "reported_count": int(reported.sum()),
    }
    if length_scale is not None:
        if not length_scale > 0:
            raise ValueError(f"length_scale must be positive, got {length_scale!r}")
        ss = (te <= SUCCESS_T * length_scale) & (re_ <= SUCCESS_R)
        out.update(length_scale=float(length_scale), success_scaled=share(ss),
                   precision_scaled=float(ss[reported].mean()) if reported.any() else float("nan"))
    if keyframe_poses is not None:
        out["recall_at_1"] = share(np.array(r1, bool))
        out["recall_at_5"] = share(np.array(r5, bool))
    return out


COLUMNS = [
    ("full 5cm/5deg", "success_5cm_5deg", "pct"),
    ("trans 5cm", "translation_success_5cm", "pct"),
    ("rot 5deg", "rotation_success_5deg", "pct"),
    ("10cm/10deg", "success_10cm_10deg", "pct"),
    ("med t cm", "median_translation_cm", "num"),
    ("med r deg", "median_rotation_deg", "num"),
    ("recall@1", "recall_at_1", "pct"),
    ("recall@5", "recall_at_5", "pct"),
    ("precision", "precision_5cm_5deg", "pct"),
    ("reported", "reported", "pct"),
    ("full 5cm x scale", "success_scaled", "pct"),
]


def _fmt(v, kind) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if kind == "pct":
        return f"{100 * v:.1f} %"
    return "inf" if math.isinf(v) else f"{v:.2f}"


def format_table(metrics: dict | list[tuple[str, dict]], markdown: bool = True) -> str:
    """A markdown table: one row per (label, metrics) pair, or one unlabeled row for a single dict."""
    rows = [("queries", metrics)] if isinstance(metrics, dict) else list(metrics)
    head = ["run", "n"] + [c[0] for c in COLUMNS]
    body = [[label, str(m.get("queries", ""))] + [_fmt(m.get(key), kind) for _, key, kind in COLUMNS]
            for label, m in rows]
    if not markdown:
        widths = [max(len(r[i]) for r in [head] + body) for i in range(len(head))]
        return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in [head] + body)
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def covariance_coverage(records: list[dict], ground_truth: dict) -> dict:
    """``{"poses", "position", "rotation"}``: of the reported poses with a covariance and a ground
    truth (``name -> T_wc``), how many, and the shares whose position error (map frame) and rotation
    error (rotation vector of R_est R_gt^T) lie inside the 95 % ellipsoid of their covariance
    (``e^T S^-1 e <= CHI2_3_95``); a wrong pose reported as localized counts as outside when its
    ellipsoid does not reach the truth. NaN shares when there is no such pose."""
    import cv2
    inside_p, inside_r = [], []
    for r in records:
        T_gt = ground_truth.get(r.get("name"))
        if not r.get("ok") or r.get("covariance") is None or T_gt is None:
            continue
        T = np.asarray(r["pose"], np.float64)
        S = np.asarray(r["covariance"], np.float64).reshape(6, 6)
        e = T[:3, 3] - np.asarray(T_gt)[:3, 3]
        w = cv2.Rodrigues(T[:3, :3] @ np.asarray(T_gt)[:3, :3].T)[0].ravel()
        inside_p.append(float(mahalanobis(S[:3, :3], e)) <= CHI2_3_95)
        inside_r.append(float(mahalanobis(S[3:, 3:], w)) <= CHI2_3_95)
    n = len(inside_p)
    return {"poses": n, "position": float(np.mean(inside_p)) if n else float("nan"),
            "rotation": float(np.mean(inside_r)) if n else float("nan")}
