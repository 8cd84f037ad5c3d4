"""Camera poses from a COLMAP reconstruction, in metres, for the frames it was made from.

``read_model(DIR)`` reads a COLMAP sparse model, text (``cameras.txt``, ``images.txt``,
``points3D.txt``) or binary (the same names with ``.bin``). ``colmap_frames(DIR, frames)`` gives
those frames with the model's poses (camera-to-world, in the model's world frame) so that a map
can be built from them (``reloc-map build FRAMES --from-colmap DIR``):

- an image is matched to a frame by its file name (``NAME`` in images.txt against the frame's
  colour file, with or without folders); frames the model did not register have no pose;
- a reconstruction from images alone has no scale. The frames' depth gives it: for every
  observation of a 3D point the sensor's depth at its pixel over the model's depth of the point;
  the median ratio is the scale (its spread is reported: a wide one means the depth is not
  registered to the images, or the model is wrong);
- the model's intrinsics are compared with the frames': the frames' are used (they are those the
  depth is registered to), and a difference of more than 2 % is refused.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..core.errors import FrameError, InputError
from ..core.geometry import R_from_quat, inv_se3, se3
from .frames import FrameSource

# COLMAP's camera models: id -> (name, number of parameters); fx, fy, cx, cy are the first
# parameters of each (f, cx, cy for the SIMPLE_ ones)
CAMERA_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                 8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
MIN_SCALE_SAMPLES = 50
INTRINSICS_TOLERANCE = 0.02


@dataclass
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    T_cw: np.ndarray                # world -> camera (COLMAP's qvec, tvec)
    xy: np.ndarray                  # (N, 2) observations, pixels
    point_ids: np.ndarray           # (N,) int64, -1 where the observation has no 3D point


@dataclass
class ColmapModel:
    cameras: dict                   # camera id -> (model name, width, height, params)
    images: dict                    # image id -> ColmapImage
    points: dict                    # point id -> (3,) xyz


def _pose(q, t) -> np.ndarray:
    qw, qx, qy, qz = (float(v) for v in q)
    return se3(R_from_quat(np.array([qx, qy, qz, qw])), np.asarray(t, np.float64))


def _read_text(d: Path) -> ColmapModel:
    def rows(name):
        for n, line in enumerate((d / name).read_text().splitlines(), 1):
            s = line.strip()
            if s and not s.startswith("#"):
                yield n, s.split()
    cameras, images, points = {}, {}, {}
    try:
        for _, f in rows("cameras.txt"):
            cameras[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(x) for x in f[4:]])
        # two lines per image, the second (its observations) possibly empty
        lines = [(n, ln) for n, ln in enumerate((d / "images.txt").read_text().splitlines(), 1)
                 if not ln.startswith("#")]
        i = 0
        while i < len(lines):
            n, line = lines[i]
            f = line.split()
            if not f:
                i += 1
                continue
            if len(f) != 10:
                raise FrameError(f"{d / 'images.txt'}:{n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
            obs = lines[i + 1][1].split() if i + 1 < len(lines) else []
            i += 2
            o = np.array(obs, np.float64).reshape(-1, 3) if obs else np.zeros((0, 3))
            images[int(f[0])] = ColmapImage(int(f[0]), f[9], int(f[8]), _pose(f[1:5], f[5:8]), o[:, :2],
                                            o[:, 2].astype(np.int64))
        if (d / "points3D.txt").is_file():
            for _, f in rows("points3D.txt"):
                points[int(f[0])] = np.array([float(x) for x in f[1:4]])
    except (ValueError, IndexError) as e:
        raise FrameError(f"{d}: not a COLMAP text model ({e})") from None
    return ColmapModel(cameras, images, points)


class _Bin:
    def __init__(self, path: Path):
        self.b = path.read_bytes()
        self.o = 0
        self.path = path

    def take(self, fmt: str):
        n = struct.calcsize("<" + fmt)
        if self.o + n > len(self.b):
            raise FrameError(f"{self.path}: truncated")
        v = struct.unpack_from("<" + fmt, self.b, self.o)
        self.o += n
        return v

    def string(self) -> str:
        end = self.b.index(b"\0", self.o)
        s = self.b[self.o:end].decode("utf-8", "replace")
        self.o = end + 1
        return s


def _read_binary(d: Path) -> ColmapModel:
    cameras, images, points = {}, {}, {}
    r = _Bin(d / "cameras.bin")
    for _ in range(r.take("Q")[0]):
        cid, mid, w, h = r.take("iiQQ")
        if mid not in CAMERA_MODELS:
            raise FrameError(f"{r.path}: unknown camera model id {mid}")
        name, k = CAMERA_MODELS[mid]
        cameras[cid] = (name, int(w), int(h), list(r.take("d" * k)))
    r = _Bin(d / "images.bin")
    for _ in range(r.take("Q")[0]):
        iid, *qt, cid = r.take("i" + "d" * 7 + "i")
        name = r.string()
        n = r.take("Q")[0]
        obs = np.frombuffer(r.b, dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")], count=n, offset=r.o)
        r.o += 24 * n
        images[iid] = ColmapImage(iid, name, cid, _pose(qt[:4], qt[4:]), np.stack([obs["x"], obs["y"]], 1),
                                  obs["id"].astype(np.int64))
    if (d / "points3D.bin").is_file():
        r = _Bin(d / "points3D.bin")
        for _ in range(r.take("Q")[0]):
            pid, x, y, z = r.take("Qddd")
            r.take("BBBd")
            track = r.take("Q")[0]        # (image id, point2D index) pairs, not needed here
            r.o += 8 * track
            points[pid] = np.array([x, y, z])
    return ColmapModel(cameras, images, points)


def read_model(path) -> ColmapModel:
    """A COLMAP sparse model folder (text or binary; module doc)."""
    d = Path(path)
    if (d / "images.txt").is_file() and (d / "cameras.txt").is_file():
        return _read_text(d)
    if (d / "images.bin").is_file() and (d / "cameras.bin").is_file():
        return _read_binary(d)
    raise FrameError(f"{d}: not a COLMAP model (no cameras.txt + images.txt, nor cameras.bin + images.bin)")


def _camera_intrinsics(cam) -> tuple[float, float, float, float]:
    name, _, _, p = cam
    if name.startswith("SIMPLE") or name in ("RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        return p[0], p[0], p[1], p[2]
    return p[0], p[1], p[2], p[3]


def colmap_frames(model_dir, frames, log=None):
    """(``frames`` with the model's poses in metres, report dict) (module doc). ``frames``: a
    ``FrameSource`` (its frames' ``pose`` is replaced; frames the model did not register get None)."""
    model = read_model(model_dir)
    by_name = {}
    for fr in frames:
        p = Path(fr.color_path)
        by_name.setdefault(p.name, fr)
        by_name.setdefault(f"{p.parent.name}/{p.name}", fr)
    matched = {}
    for im in model.images.values():
        fr = by_name.get(im.name) or by_name.get(Path(im.name).name)
        if fr is not None:
            matched[fr.name] = (fr, im)
    if not matched:
        some = ", ".join(sorted(im.name for im in model.images.values())[:3])
        raise InputError(f"{model_dir}: none of the model's {len(model.images)} images ({some}, ...) is a colour "
                         f"image of {frames.root}")
    intr = frames.intrinsics
    for cid in {im.camera_id for _, im in matched.values()}:
        name, w, h, _ = model.cameras[cid]
        fx, fy, cx, cy = _camera_intrinsics(model.cameras[cid])
        sx, sy = intr.width / w, intr.height / h
        mine = np.array([intr.fx, intr.fy, intr.cx, intr.cy])
        theirs = np.array([fx * sx, fy * sy, cx * sx, cy * sy])
        if np.any(np.abs(theirs - mine) > INTRINSICS_TOLERANCE * mine):
            raise InputError(f"{model_dir}: camera {cid} ({name}, {w}x{h}) has fx fy cx cy "
                             f"{np.round(theirs, 1).tolist()} at the frames' size, the frames' intrinsics say "
                             f"{np.round(mine, 1).tolist()}: the model is of another camera or was not made "
                             "with fixed intrinsics")
    ratios = []
    for fr, im in matched.values():
        keep = im.point_ids >= 0
        if not keep.any() or not model.points:
            continue
        X = np.array([model.points.get(int(i), (np.nan,) * 3) for i in im.point_ids[keep]])
        z_model = (X @ im.T_cw[:3, :3].T + im.T_cw[:3, 3])[:, 2]
        uv = np.rint(im.xy[keep] * [intr.width / model.cameras[im.camera_id][1],
                                    intr.height / model.cameras[im.camera_id][2]]).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
        d = np.zeros(len(uv))
        d[inside] = fr.depth()[uv[inside, 1], uv[inside, 0]]
        ok = inside & (d > 0) & np.isfinite(z_model) & (z_model > 0)
        ratios.extend(d[ok] / z_model[ok])
    if len(ratios) < MIN_SCALE_SAMPLES:
        raise InputError(f"{model_dir}: {len(ratios)} 3D points of the model fall on valid depth (< "
                         f"{MIN_SCALE_SAMPLES}): its scale cannot be measured (does the model have points3D, and "
                         "is the depth registered to these images?)")
    lr = np.log(np.asarray(ratios))
    scale = float(np.exp(np.median(lr)))
    spread = float(np.exp(1.4826 * np.median(np.abs(lr - np.median(lr)))) - 1.0)
    out = []
    for fr in frames:
        m = matched.get(fr.name)
        T = None
        if m is not None:
            T = inv_se3(m[1].T_cw)
            T[:3, 3] *= scale
        out.append(replace(fr, pose=T))
    report = {"model": str(Path(model_dir).resolve()), "images": len(model.images), "matched": len(matched),
              "frames": len(frames), "scale": scale, "scale_spread": spread, "scale_samples": len(ratios)}
    if log:
        log(f"COLMAP model: {len(matched)} of {len(frames)} frames registered, scale {scale:.4g} m per model unit "
            f"from {len(ratios)} points (spread {100 * spread:.1f} %)")
    return FrameSource(frames.root, frames.layout, out, frames.intrinsics, frames.depth_scale), report
