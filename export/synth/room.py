"""Random indoor rooms: walls, floor, ceiling, pictures, a door, shelves, tables, cabinets, clutter.

``make_room(seed)`` draws everything from ``np.random.default_rng(seed)``: room size, materials
(real photographs of brick, gravel and grass, procedural wood, plaster, tiles, fabric, wallpaper),
framed photographs on the walls, and furniture along the walls (bookshelves with book blocks,
cabinets, desks and tables with legs, sofas, boxes of clutter on the floor and on tops). The middle
of the room is kept free of tall furniture so that cameras can walk through it.
"""
from __future__ import annotations

import numpy as np

from .scene_model import UP, Scene
from .textures import POSTER_PHOTOS, Texture, material, poster

WALL_MATERIALS = ("plaster", "wallpaper", "brick", "plaster", "wallpaper", "tiles")
FLOOR_MATERIALS = ("wood", "tiles", "fabric", "gravel", "wood")
FURNITURE_MATERIALS = ("wood", "wood", "fabric", "plaster", "tiles")


def _spines(rng: np.random.Generator, n_books: int, height_px: int = 128) -> Texture:
    """Book spines: vertical bands of random colours with title marks, one band per book."""
    widths = rng.integers(10, 26, n_books)
    w = int(np.ceil(widths.sum() / 16.0) * 16)
    img = np.zeros((height_px, w, 3), np.uint8)
    x = 0
    for bw in widths:
        c = rng.integers(20, 235, 3)
        img[:, x:x + bw] = c
        dark = (c * 0.4).astype(np.uint8)
        y = int(rng.integers(10, height_px // 3))
        img[y:y + 4, x + 2:x + bw - 2] = dark
        img[y + 10:y + 10 + int(rng.integers(8, 40)), x + bw // 2 - 1:x + bw // 2 + 2] = 255 - c
        img[:, x:x + 1] = dark
        x += bw
    img[:, x:] = img[:, :1]
    return Texture(img, texel_m=0.0, tiled=False)


class _Wall:
    """One wall as a segment seen from inside: start point, direction along it, inward normal."""

    def __init__(self, start, along, inward, length):
        self.start = np.asarray(start, float)
        self.along = np.asarray(along, float)
        self.inward = np.asarray(inward, float)
        self.length = float(length)
        self.taken: list[tuple[float, float]] = []   # door and floor furniture
        self.high: list[tuple[float, float]] = []    # pictures (above 0.9 m)

    def point(self, s: float, depth: float = 0.0, z: float = 0.0):
        return self.start + self.along * s + self.inward * depth + UP * z

    def free(self, s0: float, s1: float, tall: bool = False) -> bool:
        """Is [s0, s1] along the wall free (of the door and floor furniture; of pictures too if tall)?"""
        spans = self.taken + (self.high if tall else [])
        return s0 >= 0.05 and s1 <= self.length - 0.05 and all(s1 <= a or s0 >= b for a, b in spans)

    @property
    def yaw(self) -> float:
        """Yaw of the inward normal (a box's local +x faces into the room)."""
        return float(np.arctan2(self.inward[1], self.inward[0]))


def make_room(seed: int = 0, clutter: float = 1.0) -> Scene:
    rng = np.random.default_rng(seed)
    W, D = rng.uniform(4.0, 7.0), rng.uniform(4.0, 7.5)
    H = rng.uniform(2.5, 3.1)
    sc = Scene(bounds=((0.0, 0.0, 0.0), (W, D, H)))
    sc.ambient = float(rng.uniform(0.4, 0.55))
    # -------------------------------------------------------------- shell
    wall_kind = str(rng.choice(WALL_MATERIALS))
    accent_kind = str(rng.choice(WALL_MATERIALS))
    wall_tex = sc.add_texture(material(rng, wall_kind))
    accent_tex = sc.add_texture(material(rng, accent_kind))
    floor_tex = sc.add_texture(material(rng, str(rng.choice(FLOOR_MATERIALS))))
    ceil_tex = sc.add_texture(material(rng, "plaster"))
    walls = [_Wall((0, 0, 0), (1, 0, 0), (0, 1, 0), W), _Wall((W, 0, 0), (0, 1, 0), (-1, 0, 0), D),
             _Wall((W, D, 0), (-1, 0, 0), (0, -1, 0), W), _Wall((0, D, 0), (0, -1, 0), (1, 0, 0), D)]
    accent = int(rng.integers(4))
    for k, wl in enumerate(walls):
        sc.facing_rect(wl.point(wl.length / 2, 0.0, H / 2), wl.inward, wl.length, H,
                       accent_tex if k == accent else wall_tex, label=f"wall{k}")
    skirt_tex = sc.add_texture(material(rng, "wood"))
    for k, wl in enumerate(walls):
        sc.box(wl.point(wl.length / 2, 0.01, 0.05), (0.02, wl.length - 0.04, 0.1), wl.yaw, skirt_tex,
               label=f"skirting{k}")
    sc.facing_rect((W / 2, D / 2, 0.0), UP, W, D, floor_tex, up=(0, 1, 0), label="floor")
    sc.facing_rect((W / 2, D / 2, H), -UP, W, D, ceil_tex, up=(0, 1, 0), label="ceiling")
    # ceiling lights (lamps as bright panels) and the point lights they stand for
    n_lights = int(rng.integers(1, 4))
    lamp_tex = sc.add_texture(Texture(np.full((16, 16, 3), 250, np.uint8), texel_m=0.01))
    for i in range(n_lights):
        p = np.array([rng.uniform(0.3, 0.7) * W, rng.uniform(0.2, 0.8) * D, H - 0.02])
        sc.facing_rect(p, -UP, 0.5, 0.5, lamp_tex, up=(0, 1, 0), tint=1.3, label=f"lamp{i}")
        sc.lights.append((p - UP * 0.1, float(rng.uniform(1.2, 2.2)) * (W * D / 25.0) / n_lights ** 0.5))
    # -------------------------------------------------------------- door and pictures
    door_wall = walls[int(rng.integers(4))]
    s = rng.uniform(0.3, door_wall.length - 1.3)
    door_tex = sc.add_texture(material(rng, "wood"))
    frame_tex = sc.add_texture(material(rng, "plaster"))
    sc.box(door_wall.point(s + 0.5, 0.02, 1.03), (0.04, 1.1, 2.06), door_wall.yaw, frame_tex, label="doorframe")
    sc.facing_rect(door_wall.point(s + 0.5, 0.045, 1.0), door_wall.inward, 0.9, 2.0, door_tex, label="door")
    door_wall.taken.append((s - 0.1, s + 1.1))
    photos = list(rng.permutation(POSTER_PHOTOS))
    n_pictures = int(rng.integers(4, 9))
    picture_frame = sc.add_texture(material(rng, "wood"))
    placed = 0
    for attempt in range(60):
        if placed >= n_pictures:
            break
        wl = walls[int(rng.integers(4))]
        name = str(photos[placed % len(photos)])
        tex = poster(name)
        h_img, w_img = tex.image.shape[:2]
        width = rng.uniform(0.5, 1.4)
        height = width * h_img / w_img
        if height > 1.2:
            width, height = width * 1.2 / height, 1.2
        s0 = rng.uniform(0.1, max(0.11, wl.length - width - 0.1))
        bottom = rng.uniform(0.95, 1.3)
        zc = bottom + height / 2
        picture = (s0 - 0.05, s0 + width + 0.05)
        if not wl.free(*picture, tall=True) or bottom + height > H - 0.15:
            continue
        wl.high.append(picture)   # low furniture may stand below a picture, tall furniture not
        ti = sc.add_texture(tex)
        depth = rng.uniform(0.02, 0.05)
        sc.box(wl.point(s0 + width / 2, depth / 2, zc), (depth, width + 0.06, height + 0.06), wl.yaw,
               picture_frame, label=f"frame{placed}")
        sc.facing_rect(wl.point(s0 + width / 2, depth + 0.002, zc), wl.inward, width, height, ti,
                       label=f"picture:{name}")
        placed += 1
    # -------------------------------------------------------------- furniture along the walls
    kinds = ["shelf", "cabinet", "desk", "sofa", "boxes", "shelf", "cabinet", "table", "wall-shelf", "wall-shelf"]
    depth_max = 0.0
    for attempt in range(int(30 * clutter) + 4):
        wl = walls[int(rng.integers(4))]
        kind = str(rng.choice(kinds))
        width = {"shelf": rng.uniform(0.8, 1.6), "cabinet": rng.uniform(0.6, 1.4), "desk": rng.uniform(1.0, 1.6),
                 "sofa": rng.uniform(1.4, 2.2), "boxes": rng.uniform(0.4, 0.9), "table": rng.uniform(0.8, 1.3),
                 "wall-shelf": rng.uniform(0.6, 1.2)}[kind]
        s0 = rng.uniform(0.05, max(0.06, wl.length - width - 0.05))
        if kind == "wall-shelf":   # hangs at 1.3-1.7 m: needs the wall free of pictures, not of floor items
            if not (s0 >= 0.05 and s0 + width <= wl.length - 0.05 and all(s0 + width <= a or s0 >= b for a, b in wl.high)):
                continue
            wl.high.append((s0 - 0.05, s0 + width + 0.05))
        else:
            if not wl.free(s0, s0 + width, tall=kind in ("shelf", "desk")):
                continue
            wl.taken.append((s0, s0 + width))
        dep = _furniture(sc, rng, kind, wl, s0, width, H)
        depth_max = max(depth_max, dep)
    # -------------------------------------------------------------- a low table in the middle
    margin = depth_max + 0.45
    free = ((margin, margin), (W - margin, D - margin))
    if rng.random() < 0.7:
        cx, cy = W / 2 + rng.uniform(-0.2, 0.2) * W / 4, D / 2 + rng.uniform(-0.2, 0.2) * D / 4
        tw, td = rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9)
        _table(sc, rng, (cx, cy), (tw, td), rng.uniform(0.4, 0.5), rng.uniform(0, np.pi),
               sc.add_texture(material(rng, "wood")))
        _clutter_on(sc, rng, (cx, cy), (tw * 0.8, td * 0.8), 0.45 + 0.03, int(rng.integers(1, 4)))
    sc.free = free
    sc.description = {"seed": int(seed), "size_m": [round(W, 3), round(D, 3), round(H, 3)],
                      "walls": wall_kind, "accent_wall": accent_kind, "rectangles": len(sc.rects),
                      "pictures": placed, "lights": n_lights}
    return sc


def _table(sc: Scene, rng, center, size, height, yaw, tex):
    cx, cy = center
    tw, td = size
    top = 0.03
    sc.box((cx, cy, height - top / 2), (tw, td, top), yaw, tex, label="tabletop", bottom=True)
    ca, sa = np.cos(yaw), np.sin(yaw)
    leg = 0.04
    for sx in (-1, 1):
        for sy in (-1, 1):
            lx, ly = sx * (tw / 2 - leg), sy * (td / 2 - leg)
            p = (cx + ca * lx - sa * ly, cy + sa * lx + ca * ly, (height - top) / 2)
            sc.box(p, (leg, leg, height - top), yaw, tex, label="leg")


def _clutter_on(sc: Scene, rng, center, area, z, n):
    """n small boxes (some printed with photographs) standing on a surface at height z."""
    for i in range(n):
        bw, bd, bh = rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.3), rng.uniform(0.05, 0.3)
        x = center[0] + rng.uniform(-0.5, 0.5) * max(area[0] - bw, 0)
        y = center[1] + rng.uniform(-0.5, 0.5) * max(area[1] - bd, 0)
        tex = sc.add_texture(material(rng, str(rng.choice(("wood", "fabric", "tiles", "wallpaper")))))
        front = None
        if rng.random() < 0.5:
            front = sc.add_texture(poster(str(rng.choice(POSTER_PHOTOS))))
        sc.box((x, y, z + bh / 2), (bw, bd, bh), rng.uniform(0, np.pi), tex, label="clutter", front_texture=front)


def _furniture(sc: Scene, rng, kind: str, wl: _Wall, s0: float, width: float, H: float) -> float:
    """Place one piece of furniture against a wall; returns how far it reaches into the room."""
    yaw = wl.yaw
    mat = sc.add_texture(material(rng, str(rng.choice(FURNITURE_MATERIALS))))
    mid = s0 + width / 2
    if kind == "shelf":
        depth, height = rng.uniform(0.28, 0.4), rng.uniform(1.2, 2.0)
        wood = sc.add_texture(material(rng, "wood"))
        board = 0.025
        # sides, top, back
        for side in (s0 + board / 2, s0 + width - board / 2):
            sc.box(wl.point(side, depth / 2, height / 2), (depth, board, height), yaw, wood, label="shelf-side")
        sc.box(wl.point(mid, depth / 2, height - board / 2), (depth, width, board), yaw, wood, label="shelf-top")
        sc.facing_rect(wl.point(mid, 0.01, height / 2), wl.inward, width - 2 * board, height, mat, label="shelf-back")
        n_shelves = int(rng.integers(3, 6))
        gap = height / n_shelves
        for k in range(n_shelves):
            z = k * gap
            sc.box(wl.point(mid, depth / 2, z + board / 2), (depth, width - 2 * board, board), yaw, wood,
                   label="shelf-board")
            # blocks of books (and sometimes a box) on the board
            s = s0 + board + rng.uniform(0.0, 0.1)
            while s < s0 + width - board - 0.12:
                bw = min(rng.uniform(0.12, 0.5), s0 + width - board - s)
                bh = rng.uniform(0.55, 0.9) * (gap - board)
                bd = depth * rng.uniform(0.6, 0.95)
                n_books = max(2, int(bw / 0.018))
                spines = sc.add_texture(_spines(rng, n_books))
                book_tex = sc.add_texture(material(rng, "plaster"))
                sc.box(wl.point(s + bw / 2, bd / 2 + 0.01, z + board + bh / 2), (bd, bw, bh), yaw, book_tex,
                       label="books", front_texture=spines)
                s += bw + rng.uniform(0.0, 0.15)
        return depth
    if kind == "cabinet":
        depth, height = rng.uniform(0.4, 0.6), rng.uniform(0.6, 0.9)
        sc.box(wl.point(mid, depth / 2, height / 2), (depth, width, height), yaw, mat, label="cabinet")
        handle = sc.add_texture(material(rng, "tiles"))
        n_doors = max(1, int(width / 0.45))
        for k in range(n_doors):
            sd = s0 + (k + 0.5) * width / n_doors
            sc.box(wl.point(sd, depth + 0.01, height * 0.75), (0.02, 0.12, 0.03), yaw, handle, label="handle")
        _clutter_on(sc, rng, tuple(wl.point(mid, depth / 2)[:2]), (width * 0.8, depth * 0.6), height,
                    int(rng.integers(0, 4)))
        return depth
    if kind in ("desk", "table"):
        depth = rng.uniform(0.6, 0.8) if kind == "desk" else rng.uniform(0.7, 1.0)
        height = rng.uniform(0.7, 0.78)
        p = wl.point(mid, depth / 2 + 0.02)
        _table(sc, rng, (p[0], p[1]), (depth, width), height, yaw, mat)
        _clutter_on(sc, rng, (p[0], p[1]), (depth * 0.8, width * 0.8), height, int(rng.integers(1, 5)))
        if kind == "desk" and rng.random() < 0.7:   # a screen
            scr = sc.add_texture(poster(str(rng.choice(POSTER_PHOTOS))))
            sw = rng.uniform(0.45, 0.7)
            q = wl.point(mid + rng.uniform(-0.2, 0.2) * width, 0.15, height + 0.05 + 0.4 * sw * 0.6)
            dark = sc.add_texture(Texture(np.full((16, 16, 3), 30, np.uint8), texel_m=0.01))
            sc.box(q, (0.03, sw, sw * 0.6), yaw, dark, label="screen", front_texture=scr)
        return depth + 0.02
    if kind == "sofa":
        depth = rng.uniform(0.8, 1.0)
        seat_h, back_h = rng.uniform(0.4, 0.48), rng.uniform(0.75, 0.9)
        fab = sc.add_texture(material(rng, "fabric"))
        sc.box(wl.point(mid, depth / 2, seat_h / 2), (depth, width - 0.3, seat_h), yaw, fab, label="sofa-seat")
        sc.box(wl.point(mid, 0.1, back_h / 2), (0.2, width - 0.3, back_h), yaw, fab, label="sofa-back")
        for side in (s0 + 0.075, s0 + width - 0.075):
            sc.box(wl.point(side, depth / 2, 0.3), (depth, 0.15, 0.6), yaw, fab, label="sofa-arm")
        for k in range(int(rng.integers(0, 3))):
            cush = sc.add_texture(material(rng, "fabric"))
            sc.box(wl.point(s0 + 0.3 + rng.uniform(0, width - 0.6), 0.3, seat_h + 0.18), (0.12, 0.4, 0.35),
                   yaw + rng.uniform(-0.2, 0.2), cush, label="cushion")
        return depth
    if kind == "wall-shelf":   # a board on the wall with books and boxes on it
        depth, z = rng.uniform(0.2, 0.3), rng.uniform(1.3, 1.7)
        wood = sc.add_texture(material(rng, "wood"))
        sc.box(wl.point(mid, depth / 2, z - 0.015), (depth, width, 0.03), yaw, wood, label="wall-shelf", bottom=True)
        s = s0 + rng.uniform(0.0, 0.1)
        while s < s0 + width - 0.1:
            bw = min(rng.uniform(0.1, 0.4), s0 + width - s)
            bh, bd = rng.uniform(0.15, 0.3), depth * rng.uniform(0.6, 0.95)
            spines = sc.add_texture(_spines(rng, max(2, int(bw / 0.018))))
            book_tex = sc.add_texture(material(rng, "plaster"))
            sc.box(wl.point(s + bw / 2, bd / 2 + 0.01, z + bh / 2), (bd, bw, bh), yaw, book_tex,
                   label="books", front_texture=spines)
            s += bw + rng.uniform(0.02, 0.2)
        return 0.0     # above head-free height: the walk may pass below it
    # a stack of boxes
    z = 0.0
    depth = 0.0
    for k in range(int(rng.integers(1, 4))):
        bw = width * rng.uniform(0.6, 1.0)
        bd, bh = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.45)
        tex = sc.add_texture(material(rng, str(rng.choice(("wood", "fabric", "wallpaper")))))
        front = sc.add_texture(poster(str(rng.choice(POSTER_PHOTOS)))) if rng.random() < 0.6 else None
        sc.box(wl.point(mid + rng.uniform(-0.05, 0.05), bd / 2 + 0.02, z + bh / 2), (bd, bw, bh),
               yaw + rng.uniform(-0.15, 0.15), tex, label="box", front_texture=front)
        z += bh
        depth = max(depth, bd + 0.05)
    return depth
