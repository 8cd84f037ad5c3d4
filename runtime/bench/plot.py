"""Benchmark charts drawn with OpenCV (the runtime has no plotting library): PNG files for BENCHMARKS.md."""
from __future__ import annotations

import math

import cv2
import numpy as np

COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
           (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]  # BGR


FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(img, s, org, scale=0.45, colour=(0, 0, 0), thick=1):
    cv2.putText(img, s, (int(org[0]), int(org[1])), FONT, scale, colour, thick, cv2.LINE_AA)


def line_chart(series: dict[str, list[tuple[float, float]]], path, title: str, xlabel: str, ylabel: str,
               logx: bool = True, logy: bool = True, size=(760, 480)) -> None:
    """One line per series of (x, y) points; log axes by default; decade grid lines."""
    w, h = size
    left, right, top, bottom = 70, 170, 55, 55
    img = np.full((h, w, 3), 255, np.uint8)
    pts = [p for s in series.values() for p in s if p[1] > 0]
    fx = (lambda v: math.log10(v)) if logx else (lambda v: v)
    fy = (lambda v: math.log10(v)) if logy else (lambda v: v)
    xs = [fx(p[0]) for p in pts]
    ys = [fy(p[1]) for p in pts]
    x0, x1 = (math.floor(min(xs)), math.ceil(max(xs))) if logx else (0.0, max(xs) * 1.05)
    y0, y1 = (math.floor(min(ys)), math.ceil(max(ys))) if logy else (0.0, max(ys) * 1.1)
    if x1 == x0:
        x1 = x0 + 1
    if y1 == y0:
        y1 = y0 + 1

    def px(x, y):
        return (left + (fx(x) - x0) / (x1 - x0) * (w - left - right),
                h - bottom - (fy(y) - y0) / (y1 - y0) * (h - top - bottom))

    for e in range(int(y0), int(y1) + 1) if logy else np.linspace(y0, y1, 6):
        yv = 10 ** e if logy else e
        _, yy = px(10 ** x0 if logx else x0, yv)
        cv2.line(img, (left, int(yy)), (w - right, int(yy)), (225, 225, 225), 1)
        _text(img, f"{yv:g}", (5, yy + 4))
    for e in range(int(x0), int(x1) + 1) if logx else np.linspace(x0, x1, 6):
        xv = 10 ** e if logx else e
        xx, _ = px(xv, 10 ** y0 if logy else y0)
        cv2.line(img, (int(xx), top), (int(xx), h - bottom), (225, 225, 225), 1)
        _text(img, f"{xv:g}", (xx - 15, h - bottom + 18))
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for i, (name, s) in enumerate(series.items()):
        c = COLOURS[i % len(COLOURS)]
        p = [tuple(int(v) for v in px(x, y)) for x, y in sorted(s) if y > 0]
        for a, b in zip(p, p[1:]):
            cv2.line(img, a, b, c, 2, cv2.LINE_AA)
        for q in p:
            cv2.circle(img, q, 4, c, -1, cv2.LINE_AA)
        _text(img, name, (w - right + 12, top + 20 + 20 * i), colour=c, thick=2)
    _text(img, title, (left, 25), 0.6, thick=2)
    _text(img, xlabel, (left + (w - left - right) // 2 - 40, h - 15))
    _text(img, ylabel, (5, top - 8))
    cv2.imwrite(str(path), img)


def bar_chart(groups: dict[str, dict[str, float]], path, title: str, ylabel: str, size=None) -> None:
    """Stacked bars: one bar per group (e.g. a configuration), one stack segment per stage. A group's
    name is written under its bar one word a line; the picture widens with the number of groups."""
    w, h = size or (max(820, 240 + 62 * len(groups)), 480)
    left, right, top, bottom = 60, 180, 40, 90
    img = np.full((h, w, 3), 255, np.uint8)
    stages = list(dict.fromkeys(s for g in groups.values() for s in g))
    ymax = max(sum(g.values()) for g in groups.values()) * 1.1 or 1.0
    n = len(groups)
    bw = (w - left - right) / max(n, 1)
    for t in np.linspace(0, ymax, 6):
        yy = int(h - bottom - t / ymax * (h - top - bottom))
        cv2.line(img, (left, yy), (w - right, yy), (225, 225, 225), 1)
        _text(img, f"{t:.0f}", (5, yy + 4))
    for i, (gname, g) in enumerate(groups.items()):
        base = 0.0
        x0 = int(left + i * bw + 0.15 * bw)
        x1 = int(left + (i + 1) * bw - 0.15 * bw)
        for j, s in enumerate(stages):
            v = g.get(s, 0.0)
            ya = int(h - bottom - base / ymax * (h - top - bottom))
            yb = int(h - bottom - (base + v) / ymax * (h - top - bottom))
            cv2.rectangle(img, (x0, yb), (x1, ya), COLOURS[j % len(COLOURS)], -1)
            base += v
        _text(img, f"{base:.0f}", (x0, int(h - bottom - base / ymax * (h - top - bottom)) - 5))
        for k, word in enumerate(gname.split()[:5]):
            _text(img, word[:9], (x0 - 4, h - bottom + 16 + 14 * k), 0.38)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for j, s in enumerate(stages):
        c = COLOURS[j % len(COLOURS)]
        cv2.rectangle(img, (w - right + 10, top + 10 + 20 * j), (w - right + 24, top + 22 + 20 * j), c, -1)
        _text(img, s, (w - right + 30, top + 21 + 20 * j))
    _text(img, title, (left, 25), 0.6, thick=2)
    _text(img, ylabel, (5, top - 8))
    cv2.imwrite(str(path), img)


def plot_latency(rows: list[dict], path) -> None:
    """``reloc-bench latency`` rows as stacked bars, one per configuration: the calling thread's
    timeline (with parallel stages the local features overlap the rest, and only the wait for them
    is on that timeline, so each bar adds up to about the total)."""
    short = {"onnxruntime": "ort", "openvino": "ov", "openvino-bf16": "ov-bf16"}
    groups = {}
    for r in rows:
        skip = {"total", "local_features"} if r.get("parallel") else {"total"}
        name = (f"{r['features']} {short.get(r.get('engine'), r.get('engine'))} {r.get('precision', 'fp32')} "
                f"t={r['threads'] or 'all'} {'par' if r.get('parallel') else 'seq'}")
        groups[name] = {k: v["median"] for k, v in r["stages_ms"].items() if k not in skip and "." not in k}
    bar_chart(groups, path, "Median latency per stage (ms); parallel: the calling thread's stages", "ms")


def plot_scale(rows: list[dict], path) -> None:
    series: dict[str, list] = {}
    for r in rows:   # rows of an IVF sweep (``nprobe``, ``rerank``) are a series per setting
        key = r["backend"] if "nprobe" not in r else f"{r['backend']} {r['nprobe']}:{r['rerank']}"
        series.setdefault(key, []).append((r["keyframes"], r["query_ms_median"]))
    line_chart(series, path, "Retrieval time per query against map size", "keyframes",
               "ms per query (median)")
