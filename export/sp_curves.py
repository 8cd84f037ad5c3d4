"""Training curves of ``reloc-train superpoint`` stages as one PNG, drawn with OpenCV (the
project has no plotting dependency).

    python -m rgbd_reloc.export.sp_curves MAGICPOINT_DIR SUPERPOINT_DIR --out curves.png

One panel per figure a log carries (losses, held-out figures), x = step, one line per stage folder.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

PANEL_W, PANEL_H, MARGIN = 420, 260, 48
COLOURS = [(200, 80, 20), (30, 140, 30), (30, 30, 200), (150, 30, 150), (0, 150, 200)]
SKIP = {"step", "seconds", "stage", "conf", "config"}


def read_log(folder) -> list[dict]:
    p = Path(folder) / "log.jsonl" if Path(folder).is_dir() else Path(folder)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no training log")
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


def _panel(name: str, series: list[tuple[str, np.ndarray, np.ndarray]]) -> np.ndarray:
    img = np.full((PANEL_H, PANEL_W, 3), 255, np.uint8)
    xs = np.concatenate([s[1] for s in series])
    ys = np.concatenate([s[2] for s in series])
    x0, x1 = float(xs.min()), float(max(xs.max(), xs.min() + 1))
    y0, y1 = float(ys.min()), float(ys.max())
    if y1 - y0 < 1e-9:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad
    left, right, top, bottom = MARGIN, PANEL_W - 10, 24, PANEL_H - 30

    def px(x, y):
        return (int(left + (x - x0) / (x1 - x0) * (right - left)), int(bottom - (y - y0) / (y1 - y0) * (bottom - top)))
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    for t in np.linspace(y0, y1, 5):
        cv2.putText(img, f"{t:.3g}", (2, px(x0, t)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (60, 60, 60), 1, cv2.LINE_AA)
    for t in np.linspace(x0, x1, 5):
        cv2.putText(img, f"{t:.0f}", (px(t, y0)[0] - 12, bottom + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (60, 60, 60), 1,
                    cv2.LINE_AA)
    cv2.putText(img, name, (left, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (label, x, y) in enumerate(series):
        col = COLOURS[k % len(COLOURS)]
        pts = np.array([px(a, b) for a, b in zip(x, y)], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, col, 1, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, tuple(int(v) for v in p), 2, col, -1)
        cv2.putText(img, label, (right - 150, top + 14 + 13 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.36, col, 1, cv2.LINE_AA)
    return img


def plot(folders, out, labels=None) -> Path:
    logs = [read_log(f) for f in folders]
    labels = labels or [Path(f).name for f in folders]
    keys: list[str] = []
    for log in logs:
        for e in log:
            for k, v in e.items():
                if k not in SKIP and isinstance(v, (int, float)) and k not in keys:
                    keys.append(k)
    panels = []
    for k in keys:
        series = []
        for lab, log in zip(labels, logs):
            pts = [(e["step"], e[k]) for e in log if k in e and isinstance(e[k], (int, float))]
            if pts:
                a = np.array(pts, np.float64)
                series.append((lab, a[:, 0], a[:, 1]))
        if series:
            panels.append(_panel(k, series))
    if not panels:
        raise ValueError("the logs hold no figures to plot")
    cols = 3
    while len(panels) % cols:
        panels.append(np.full_like(panels[0], 255))
    grid = np.vstack([np.hstack(panels[i:i + cols]) for i in range(0, len(panels), cols)])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rgbd_reloc.export.sp_curves", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", help="stage folders (or their log.jsonl)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--label", action="append", default=None, help="a label per folder (default: its name)")
    a = p.parse_args(argv)
    try:
        print(f"wrote {plot(a.folders, a.out, a.label)}")
    except (FileNotFoundError, ValueError) as e:
        print(f"sp_curves: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
