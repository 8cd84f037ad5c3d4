"""A z-buffer renderer for scenes of textured rectangles, exact in depth, in NumPy and OpenCV.

For a plane ``n . X = d`` (camera frame) the inverse depth along the ray of pixel ``(u, v)`` is
affine in the pixel coordinates: ``1/z = (n . K^-1 [u v 1]) / d``. So each visible rectangle is
rasterised by filling its (near-clipped) projected polygon, evaluating that affine function over the
polygon's bounding box and keeping the nearest surface per pixel. Colour is then fetched once per
visible rectangle with ``cv2.warpPerspective``: the texture-to-image map of a plane is a homography
(``K [R u, R v, R o + t]``), sampled from the mip level whose texel best matches the pixel footprint.
Lighting is Lambertian from point lights plus ambient, computed per pixel from the exact depth and
the surface normal. Pixel centres are at integer coordinates (OpenCV), as in ``backproject_depth``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from rgbd_reloc.runtime.core.camera import Intrinsics

from .scene_model import Scene

NEAR_M = 0.05


@dataclass
class Render:
    color: np.ndarray       # HxWx3 uint8 BGR (lit)
    depth: np.ndarray       # HxW float32 metres, exact, 0 where nothing was hit
    face: np.ndarray        # HxW int32 index of the visible rectangle, -1 where none
    cos_incidence: np.ndarray  # HxW float32 |cos| between viewing ray and surface normal


def _clip_near(P: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N x 3, camera frame) to z >= near."""
    out = []
    n = len(P)
    for i in range(n):
        a, b = P[i], P[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders one ``Scene`` through one pinhole camera; ``render(T_wc)`` per frame."""

    def __init__(self, scene: Scene, intrinsics: Intrinsics):
        self.scene = scene
        self.intr = intrinsics
        self.K = intrinsics.K
        rects = scene.rects
        self.origin = np.array([r.origin for r in rects], np.float64)
        self.u = np.array([r.u for r in rects], np.float64)          # unit vectors along texture columns
        self.v = np.array([r.v for r in rects], np.float64)          # ... and rows
        self.size = np.array([r.size for r in rects], np.float64)    # metres along u, v
        self.normal = np.array([r.normal for r in rects], np.float64)
        self.corners = np.stack([self.origin,
                                 self.origin + self.u * self.size[:, :1],
                                 self.origin + self.u * self.size[:, :1] + self.v * self.size[:, 1:],
                                 self.origin + self.v * self.size[:, 1:]], axis=1)   # F x 4 x 3
        self.pyramids = scene.pyramids
        w, h = intrinsics.width, intrinsics.height
        self._ucol = np.arange(w, dtype=np.float32)
        self._vrow = np.arange(h, dtype=np.float32)
        gu, gv = np.meshgrid(self._ucol, self._vrow)
        self._rays = np.stack([(gu - intrinsics.cx) / intrinsics.fx, (gv - intrinsics.cy) / intrinsics.fy], -1)
        self._rx, self._ry = np.ascontiguousarray(self._rays[..., 0]), np.ascontiguousarray(self._rays[..., 1])
        self._r2 = ((self._rays ** 2).sum(-1) + np.float32(1.0)).astype(np.float32)
        self._rinv = (1.0 / np.sqrt(self._r2)).astype(np.float32)

    # ------------------------------------------------------------------ geometry pass

    def _visible_candidates(self, R_cw, t_cw, C):
        facing = np.einsum("fi,fi->f", C[None, :] - self.origin, self.normal) > 1e-9
        Pc = self.corners @ R_cw.T + t_cw                                     # F x 4 x 3
        z = Pc[..., 2]
        front = z.max(axis=1) > NEAR_M
        w, h = self.intr.width, self.intr.height
        allin = z.min(axis=1) > NEAR_M
        zs = np.where(z > NEAR_M, z, 1.0)
        u = self.intr.fx * Pc[..., 0] / zs + self.intr.cx
        v = self.intr.fy * Pc[..., 1] / zs + self.intr.cy
        off = allin & ((u.max(1) < -1) | (u.min(1) > w) | (v.max(1) < -1) | (v.min(1) > h))
        keep = np.nonzero(facing & front & ~off)[0]
        return keep, Pc

    def render(self, T_wc: np.ndarray) -> Render:
        intr = self.intr
        w, h = intr.width, intr.height
        T_wc = np.asarray(T_wc, np.float64)
        R_cw = T_wc[:3, :3].T
        C = T_wc[:3, 3]
        t_cw = -R_cw @ C
        keep, Pc = self._visible_candidates(R_cw, t_cw, C)
        invz = np.zeros((h, w), np.float32)
        face = np.full((h, w), -1, np.int32)
        fx, fy, cx, cy = intr.fx, intr.fy, intr.cx, intr.cy
        boxes = []
        plane_d = np.zeros(len(self.origin))
        for f in keep:
            P = Pc[f]
            if P[:, 2].min() < NEAR_M:
                P = _clip_near(P, NEAR_M)
                if len(P) < 3:
                    continue
            uv = np.stack([fx * P[:, 0] / P[:, 2] + cx, fy * P[:, 1] / P[:, 2] + cy], 1)
            x0 = max(0, int(np.floor(uv[:, 0].min())))
            x1 = min(w, int(np.ceil(uv[:, 0].max())) + 1)
            y0 = max(0, int(np.floor(uv[:, 1].min())))
            y1 = min(h, int(np.ceil(uv[:, 1].max())) + 1)
            if x1 <= x0 or y1 <= y0:
                continue
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            pts = np.round((uv - (x0, y0)) * 16.0).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
            n_c = R_cw @ self.normal[f]
            d = float(n_c @ (R_cw @ self.origin[f] + t_cw))
            if abs(d) < 1e-9:
                continue                       # the camera lies in the plane
            a, b = n_c[0] / (fx * d), n_c[1] / (fy * d)
            c = (n_c[2] - n_c[0] * cx / fx - n_c[1] * cy / fy) / d
            iz = (np.float32(a) * self._ucol[x0:x1])[None, :] + \
                 (np.float32(b) * self._vrow[y0:y1] + np.float32(c))[:, None]
            # 1/z is affine over the polygon, so its extremes are at the vertices; clamping keeps
            # pixels that rasterisation rounds in (polygons seen nearly edge-on) from extrapolating
            iz = np.clip(iz, np.float32(1.0 / P[:, 2].max()), np.float32(1.0 / P[:, 2].min()))
            zb = invz[y0:y1, x0:x1]
            upd = cv2.bitwise_and(cv2.compare(iz, zb, cv2.CMP_GT), mask)
            cv2.copyTo(iz, upd, zb)
            np.copyto(face[y0:y1, x0:x1], np.int32(f), where=upd.view(bool))
            plane_d[f] = d
            boxes.append((f, x0, x1, y0, y1, n_c, float(np.mean(P[:, 2]))))
        depth = np.zeros((h, w), np.float32)
        hit = face >= 0
        np.divide(1.0, invz, out=depth, where=hit & (invz > 0))
        color = self._texture_pass(boxes, face, R_cw, t_cw)
        cos_inc, shade = self._shading(face, invz, depth, R_cw, t_cw, plane_d)
        lit = cv2.multiply(color, cv2.merge([shade, shade, shade]), dtype=cv2.CV_8U)
        return Render(lit, depth, face, cos_inc)

    # ------------------------------------------------------------------ colour pass

    def _texture_pass(self, boxes, face, R_cw, t_cw) -> np.ndarray:
        intr = self.intr
        color = np.zeros((intr.height, intr.width, 3), np.uint8)
        K = self.K
        for f, bx0, bx1, by0, by1, n_c, zc in boxes:
            sub = cv2.compare(face[by0:by1, bx0:bx1], int(f), cv2.CMP_EQ)
            x, y, ww, hh = cv2.boundingRect(sub)
            if ww == 0 or hh == 0:
                continue
            x0, x1, y0, y1 = bx0 + x, bx0 + x + ww, by0 + y, by0 + y + hh
            sub = sub[y:y + hh, x:x + ww]
            rect = self.scene.rects[f]
            pyr = self.pyramids[rect.texture]
            th, tw = pyr[0].shape[:2]
            if rect.tiled:
                tu = tv = rect.texel_m
            else:
                tu, tv = self.size[f, 0] / tw, self.size[f, 1] / th
            # mip level: texels per pixel at the polygon's mean depth, widened on oblique views
            ray = np.array([((x0 + x1) / 2 - intr.cx) / intr.fx, ((y0 + y1) / 2 - intr.cy) / intr.fy, 1.0])
            cosv = abs(float(n_c @ ray)) / np.linalg.norm(ray)
            ratio = zc / intr.fx / min(tu, tv) / np.sqrt(max(cosv, 0.15))
            level = int(np.clip(np.floor(np.log2(max(ratio, 1.0)) + 0.3), 0, len(pyr) - 1))
            s = 2.0 ** level
            o = (s - 1.0) / 2.0
            U = R_cw @ self.u[f] * tu
            V = R_cw @ self.v[f] * tv
            O = R_cw @ self.origin[f] + t_cw
            # texel (a, b) of level L sits at base texel (s a + o, s b + o)
            H = K @ np.column_stack([U * s, V * s, O + o * (U + V)])
            H = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64) @ H
            border = cv2.BORDER_WRAP if rect.tiled else cv2.BORDER_REFLECT
            warped = cv2.warpPerspective(pyr[level], np.linalg.inv(H), (x1 - x0, y1 - y0),
                                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border)
            if rect.tint != 1.0:
                warped = cv2.convertScaleAbs(warped, alpha=rect.tint)
            cv2.copyTo(warped, sub, color[y0:y1, x0:x1])
        return color

    # ------------------------------------------------------------------ lighting

    def _shading(self, face, invz, depth, R_cw, t_cw, plane_d):
        """Per-pixel |cos incidence| and light factor (ambient + Lambertian point lights).

        On rectangle f (camera-frame plane n.X = d) every point X satisfies n.X = d, so n.(L - X)
        = n.L - d is constant per rectangle, and |L - X|^2 = |L|^2 - 2 z (L.r) + z^2 |r|^2 for
        X = z r: a few whole-image operations per light.
        """
        n_c = self.normal @ R_cw.T                                        # F x 3
        hit = face >= 0
        fidx = np.maximum(face, 0)
        rx, ry = self._rx, self._ry
        z = depth
        zr2 = cv2.multiply(z, self._r2)
        shade = np.full(face.shape, self.scene.ambient, np.float32)
        for pos, power in self.scene.lights:
            L = R_cw @ np.asarray(pos, float) + t_cw
            ndl_f = (np.maximum(n_c @ L - plane_d, 0.0) * power).astype(np.float32)
            lr = cv2.addWeighted(rx, float(L[0]), ry, float(L[1]), float(L[2]))
            d2 = cv2.multiply(cv2.scaleAdd(lr, -2.0, zr2), z)             # z^2 |r|^2 - 2 z (L.r)
            d2 = cv2.max(cv2.add(d2, float(L @ L)), 1e-4)                  # + |L|^2
            fall = cv2.pow(d2, -1.5)
            shade = cv2.add(shade, cv2.multiply(ndl_f[fidx], fall))
        absd = np.abs(plane_d).astype(np.float32)
        cos_inc = cv2.multiply(cv2.multiply(absd[fidx], invz), self._rinv)
        shade[~hit] = 0.0
        cos_inc[~hit] = 0.0
        return cos_inc, shade
