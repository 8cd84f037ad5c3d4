"""Synthetic shapes with their corner labels, drawn on the fly for MagicPoint (SuperPoint paper,
DeTone et al. 2018, section 4): lines, polygons, several overlapping polygons, stars,
checkerboards, cubes, ellipses (no corners) and plain noise (no corners).

``draw_shape(rng, kind, h, w) -> (gray uint8 (h, w), corners (N, 2) float32 (x, y))``. A corner
is a point where two or more straight edges of the drawing meet, or a segment's end: the
unambiguous interest points of the paper. Lines neither cross nor touch, and
every label is visible: several polygons keep clear of each other, so that no crossing of edges
makes a corner without a label. ``random_shape`` picks the kind uniformly.
"""
from __future__ import annotations

import cv2
import numpy as np

KINDS = ("lines", "polygon", "polygons", "star", "checkerboard", "cube", "ellipses", "noise")
MIN_CONTRAST = 50     # grey levels between a shape and the background median: every edge stays visible


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A grey level plus smooth noise: blurred random values at a few coarse scales."""
    base = rng.uniform(30, 225)
    img = np.full((h, w), base, np.float32)
    for cells in (4, 16):
        n = rng.normal(0, rng.uniform(1, 6), (max(2, h * cells // w), cells)).astype(np.float32)
        img += cv2.resize(n, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(img, 0, 255)


def _contrast_colour(rng: np.random.Generator, bg: float) -> float:
    """A grey level at least MIN_CONTRAST away from ``bg``."""
    ranges = [(lo, hi) for lo, hi in ((0.0, bg - MIN_CONTRAST), (bg + MIN_CONTRAST, 255.0)) if hi > lo]
    if not ranges:
        return 255.0 if bg < 128 else 0.0
    lo, hi = ranges[int(rng.integers(len(ranges)))]
    return float(rng.uniform(lo, hi))


def _distinct_levels(rng: np.random.Generator, bg: float, n: int, gap: float = 35.0) -> list[float]:
    """``n`` grey levels at least ``gap`` from the background median and from each other (the faces
    of a cube, the squares of a board: every edge between any two of them stays visible)."""
    for _ in range(200):
        v = rng.uniform(0, 255, n)
        allv = np.r_[v, bg]
        d = np.abs(allv[:, None] - allv[None, :]) + np.eye(n + 1) * 1e3
        if d.min() >= gap:
            return [float(x) for x in v]
    return [float(x) for x in np.linspace(0, 255, n + 2)[1:-1]]


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return (orient(p1, p2, q1) != orient(p1, p2, q2)) and (orient(q1, q2, p1) != orient(q1, q2, p2))


def _min_dist_to_segment(p, a, b) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-9), 0, 1)
    return float(np.linalg.norm(a + t * ab - p))


def _lines(rng, img, h, w):
    bg = float(np.median(img))
    segs: list[tuple[np.ndarray, np.ndarray]] = []
    for _ in range(int(rng.integers(1, 6)) * 4):          # attempts
        if len(segs) >= 5:
            break
        a = rng.uniform([0, 0], [w - 1, h - 1])
        b = rng.uniform([0, 0], [w - 1, h - 1])
        if np.linalg.norm(a - b) < min(h, w) / 5:
            continue
        # no crossings and no end close to another segment: each labelled point is an end
        if any(_segments_cross(a, b, c, d) or min(_min_dist_to_segment(a, c, d), _min_dist_to_segment(b, c, d),
                                                  _min_dist_to_segment(c, a, b), _min_dist_to_segment(d, a, b)) < 4
               for c, d in segs):
            continue
        segs.append((a, b))
        cv2.line(img, tuple(np.round(a).astype(int)), tuple(np.round(b).astype(int)),
                 _contrast_colour(rng, bg), int(rng.integers(2, 4)), cv2.LINE_AA)
    return [p for s in segs for p in s], []


def _polygon_points(rng, h, w, size=None):
    n = int(rng.integers(3, 9))
    r = size if size is not None else rng.uniform(0.15, 0.45) * min(h, w)
    c = rng.uniform([r, r], [w - r, h - r])           # every vertex inside the image
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    # vertices spread in angle so that no two collapse into one corner
    ang = np.sort(ang[0] + np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(-0.3, 0.3, n) * np.pi / n)
    rad = r * rng.uniform(0.5, 1.0, n)
    pts = c + np.stack([np.cos(ang) * rad, np.sin(ang) * rad], axis=1)
    return pts


def _interior_angles_ok(pts, min_deg=25.0, max_deg=165.0, min_edge=6.0) -> bool:
    """A vertex with a very sharp or very flat angle, or closer than ``min_edge`` pixels to the next
    one, is not a clear corner."""
    n = len(pts)
    if np.min(np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1)) < min_edge:
        return False
    for i in range(n):
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        u, v = a - b, c - b
        cosang = np.dot(u, v) / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-9)
        ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
        if not min_deg <= ang <= max_deg:
            return False
    return True


def _draw_polygon(rng, img, h, w, size=None, taken=None):
    """A polygon with clear corners; with ``taken`` (a mask of earlier polygons), one that keeps
    clear of them, so that no edge crossing makes an unlabelled corner."""
    bg = float(np.median(img))
    mask = np.zeros((h, w), np.uint8)
    for _ in range(20):
        pts = _polygon_points(rng, h, w, size)
        if not _interior_angles_ok(pts):
            continue
        mask[:] = 0
        ip = np.round(pts * 16).astype(np.int32)[None]
        cv2.fillPoly(mask, ip, 255, cv2.LINE_AA, shift=4)
        if taken is None or not np.any(cv2.dilate(mask, np.ones((7, 7), np.uint8)) & taken):
            break
    else:
        return [], None
    cv2.fillPoly(img, ip, _contrast_colour(rng, bg), cv2.LINE_AA, shift=4)
    return list(pts), mask


def _polygon(rng, img, h, w):
    pts, _ = _draw_polygon(rng, img, h, w)
    return pts, []


def _polygons(rng, img, h, w):
    taken = np.zeros((h, w), np.uint8)
    pts = []
    for _ in range(int(rng.integers(2, 5))):
        p, mask = _draw_polygon(rng, img, h, w, size=rng.uniform(0.12, 0.3) * min(h, w), taken=taken)
        if mask is not None:
            taken |= mask
            pts += p
    return pts, []


def _star(rng, img, h, w):
    bg = float(np.median(img))
    n = int(rng.integers(3, 8))
    r = rng.uniform(0.2, 0.45) * min(h, w)
    c = rng.uniform([r, r], [w - r, h - r])
    ang = rng.uniform(0, 2 * np.pi) + np.linspace(0, 2 * np.pi, n, endpoint=False) \
        + rng.uniform(-0.25, 0.25, n) * 2 * np.pi / n
    ends = c + np.stack([np.cos(ang), np.sin(ang)], axis=1) * (r * rng.uniform(0.5, 1.0, n))[:, None]
    # 2 px: a 1-px ray blurs below the contrast, thicker rays merge into a blob at the centre
    col, th = _contrast_colour(rng, bg), 2
    for e in ends:
        cv2.line(img, tuple(np.round(c).astype(int)), tuple(np.round(e).astype(int)), col, th, cv2.LINE_AA)
    return [c, *ends], []


def _random_homography(rng, h, w, strength=0.25):
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    dst = src + rng.uniform(-strength, strength, (4, 2)).astype(np.float32) * np.float32([w, h])
    return cv2.getPerspectiveTransform(src, dst)


def _checkerboard(rng, img, h, w):
    rows, cols = int(rng.integers(3, 7)), int(rng.integers(3, 7))
    cell = rng.uniform(0.6, 1.2) * min(h / rows, w / cols)
    board_h, board_w = rows * cell, cols * cell
    x0, y0 = (w - board_w) / 2, (h - board_h) / 2
    c1, c2 = _distinct_levels(rng, float(np.median(img)), 2, MIN_CONTRAST)
    ys = y0 + np.arange(rows + 1) * cell
    xs = x0 + np.arange(cols + 1) * cell
    H = _random_homography(rng, h, w)
    def warp(p):
        return cv2.perspectiveTransform(np.float32(p).reshape(-1, 1, 2), H).reshape(-1, 2)
    for i in range(rows):
        for j in range(cols):
            q = warp([[xs[j], ys[i]], [xs[j + 1], ys[i]], [xs[j + 1], ys[i + 1]], [xs[j], ys[i + 1]]])
            cv2.fillPoly(img, np.round(q * 16).astype(np.int32)[None], c1 if (i + j) % 2 else c2, cv2.LINE_AA,
                         shift=4)
    grid = warp([[x, y] for y in ys for x in xs])
    return list(grid), []


def _cube(rng, img, h, w):
    bg = float(np.median(img))
    size = rng.uniform(0.15, 0.3) * min(h, w)
    c = rng.uniform([size * 1.5, size * 1.5], [w - size * 1.5, h - size * 1.5])
    base = rng.uniform(0, 2 * np.pi)
    ang = base + np.array([0, 2 * np.pi / 3, 4 * np.pi / 3]) + rng.uniform(-0.35, 0.35, 3)
    vec = np.stack([np.cos(ang), np.sin(ang)], axis=1) * (size * rng.uniform(0.6, 1.3, 3))[:, None]
    a, b, d = vec
    faces = [(c, c + a, c + a + b, c + b), (c, c + b, c + b + d, c + d), (c, c + d, c + d + a, c + a)]
    shades = _distinct_levels(rng, bg, 3)
    for f, s in zip(faces, shades):
        cv2.fillPoly(img, np.round(np.array(f) * 16).astype(np.int32)[None], s, cv2.LINE_AA, shift=4)
    return [c, c + a, c + b, c + d, c + a + b, c + b + d, c + d + a], []


def _ellipses(rng, img, h, w):
    bg = float(np.median(img))
    for _ in range(int(rng.integers(1, 6))):
        ax = rng.uniform(0.05, 0.25, 2) * min(h, w)
        c = rng.uniform([0, 0], [w, h])
        cv2.ellipse(img, (int(c[0]), int(c[1])), (int(ax[0]), int(ax[1])), float(rng.uniform(0, 180)), 0, 360,
                    _contrast_colour(rng, bg), -1, cv2.LINE_AA)
    return [], []


def _noise(rng, img, h, w):
    img += rng.normal(0, rng.uniform(5, 30), (h, w)).astype(np.float32)
    return [], []


_DRAW = {"lines": _lines, "polygon": _polygon, "polygons": _polygons, "star": _star,
         "checkerboard": _checkerboard, "cube": _cube, "ellipses": _ellipses, "noise": _noise}


def draw_shape(rng: np.random.Generator, kind: str, h: int = 120, w: int = 160) -> tuple[np.ndarray, np.ndarray]:
    """One drawing of ``kind`` on a noisy background -> (gray uint8 (h, w), corners (N, 2) float32)."""
    if kind not in _DRAW:
        raise ValueError(f"unknown shape kind {kind!r}; one of {', '.join(KINDS)}")
    img = _background(rng, h, w)
    pts, _ = _DRAW[kind](rng, img, h, w)
    pts = [np.asarray(p, np.float64) for p in pts]
    sigma = rng.uniform(0, 0.8)
    if sigma > 0.2:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    corners = np.array(pts, np.float32).reshape(-1, 2)
    inside = (corners[:, 0] >= 0) & (corners[:, 0] <= w - 1) & (corners[:, 1] >= 0) & (corners[:, 1] <= h - 1)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), corners[inside]


def random_shape(rng: np.random.Generator, h: int = 120, w: int = 160) -> tuple[np.ndarray, np.ndarray]:
    return draw_shape(rng, KINDS[int(rng.integers(len(KINDS)))], h, w)
