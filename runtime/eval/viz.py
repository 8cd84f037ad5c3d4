"""Pictures of a run, drawn with OpenCV only: match images and a top-down trajectory plot."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

GREEN, RED, GRAY, BLUE, WHITE, BLACK = (60, 180, 60), (50, 50, 230), (170, 170, 170), (200, 120, 40), \
    (255, 255, 255), (0, 0, 0)


def match_image(query_bgr: np.ndarray, key_bgr: np.ndarray, q_uv: np.ndarray, k_uv: np.ndarray,
                inlier: np.ndarray | None = None, title: str = "", height: int = 360) -> np.ndarray:
    """Query and keyframe side by side (same height), a line per match (green inlier, red other).

    ``q_uv`` and ``k_uv`` are in each image's own pixels; images of different sizes are rescaled.
    """
    def fit(img):
        s = height / img.shape[0]
        out = cv2.resize(img, (int(round(img.shape[1] * s)), height), interpolation=cv2.INTER_LINEAR)
        if out.ndim == 2:
            out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
        return out, s

    a, sa = fit(query_bgr)
    b, sb = fit(key_bgr)
    canvas = np.concatenate([a, b], axis=1)
    off = a.shape[1]
    inlier = np.ones(len(q_uv), bool) if inlier is None else np.asarray(inlier, bool)
    for (u0, v0), (u1, v1), ok in zip(np.asarray(q_uv), np.asarray(k_uv), inlier):
        p0 = (int(round(u0 * sa)), int(round(v0 * sa)))
        p1 = (int(round(u1 * sb)) + off, int(round(v1 * sb)))
        cv2.line(canvas, p0, p1, GREEN if ok else RED, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, GREEN if ok else RED, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, GREEN if ok else RED, -1, cv2.LINE_AA)
    if title:
        banner = np.zeros((26, canvas.shape[1], 3), np.uint8)
        cv2.putText(banner, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
        canvas = np.concatenate([banner, canvas], axis=0)
    return canvas


def _plane_axes(points: np.ndarray) -> tuple[int, int]:
    """The two world axes with the widest spread (a top-down view of a room's floor plan)."""
    spread = np.ptp(points, axis=0) if len(points) else np.ones(3)
    a, b = np.argsort(-spread)[:2]
    return int(min(a, b)), int(max(a, b))


def trajectory_plot(gt: dict, est: dict, keyframes: np.ndarray | None = None, size: int = 800,
                    title: str = "") -> np.ndarray:
    """Top-down plot: map keyframes (gray), ground truth (green), estimates (red) joined to their truth.

    ``gt`` and ``est`` map a query name to a camera position (3,) or a 4x4 pose.
    """
    def pos(T):
        T = np.asarray(T, dtype=np.float64)
        return T[:3, 3] if T.shape == (4, 4) else T.reshape(3)

    g = {k: pos(v) for k, v in gt.items()}
    e = {k: pos(v) for k, v in est.items() if v is not None}
    kf = np.zeros((0, 3)) if keyframes is None else np.asarray(keyframes, dtype=np.float64).reshape(-1, 3)
    allp = np.concatenate([kf] + [np.stack(list(d.values())) for d in (g, e) if d] or [np.zeros((1, 3))])
    ax0, ax1 = _plane_axes(allp)
    lo, hi = allp[:, [ax0, ax1]].min(0), allp[:, [ax0, ax1]].max(0)
    margin = 40
    ext = np.maximum(hi - lo, 1e-6)
    scale = (size - 2 * margin) / float(ext.max())
    width = int(round(ext[0] * scale)) + 2 * margin
    height = max(int(round(ext[1] * scale)) + 2 * margin + 60, 260)
    img = np.full((height, max(width, 420), 3), 255, np.uint8)

    def px(p):
        q = (p[[ax0, ax1]] - lo) * scale + margin
        return int(round(q[0])), int(round(height - 30 - q[1]))

    for p in kf:
        cv2.circle(img, px(p), 2, GRAY, -1, cv2.LINE_AA)
    for name, p in g.items():
        if name in e:
            cv2.line(img, px(p), px(e[name]), RED, 1, cv2.LINE_AA)
        cv2.circle(img, px(p), 3, GREEN, -1, cv2.LINE_AA)
    for p in e.values():
        cv2.drawMarker(img, px(p), RED, cv2.MARKER_CROSS, 7, 1, cv2.LINE_AA)
    axes = "xyz"
    legend = [(GRAY, "map keyframes"), (GREEN, "ground truth"), (RED, "estimate")]
    for i, (c, text) in enumerate(legend):
        cv2.circle(img, (20, 20 + 20 * i), 5, c, -1, cv2.LINE_AA)
        cv2.putText(img, text, (32, 25 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, BLACK, 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}  ({axes[ax0]} right, {axes[ax1]} up, 1 m = {scale:.0f} px)",
                (20, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, BLACK, 1, cv2.LINE_AA)
    return img


def write_png(path, img: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: cannot write PNG")
    return path
