"""The README picture: generated colour and depth frames beside their illumination-modified versions."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from rgbd_reloc.runtime.io.illumination import dark_modify, seed_modify

from .scene import build_scene


def depth_colormap(depth: np.ndarray, max_m: float = 5.0) -> np.ndarray:
    """Depth as a turbo colour map (near blue, far red), invalid pixels black."""
    img = cv2.applyColorMap(cv2.convertScaleAbs(depth, alpha=255.0 / max_m), cv2.COLORMAP_TURBO)
    img[depth <= 0] = 0
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.48, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def make_figure(out_png, seeds=(0, 1, 2), frame: int | None = None, width: int = 320, height: int = 240,
                illumination_seed: int = 0) -> Path:
    """Write a grid: one row per scene seed; columns colour, depth, seed-recipe and dark versions.

    The rows show frame ``frame`` of each scene's map walk (by default the one of every fifth
    frame whose depth varies most), with noisy depth as a sensor gives it.
    The seed-recipe column shows the first modified draw of ``np.random.default_rng(illumination_seed)``
    (the recipe leaves 40 % of images unmodified; those draws are skipped here), the dark column
    the dark preset with the same generator.
    """
    rows = []
    rng = np.random.default_rng(illumination_seed)
    for seed in seeds:
        sc = build_scene(seed, "default", width=width, height=height, fx=525.0 * width / 640,
                         fy=525.0 * width / 640, map_frames=60)
        poses = sc.poses("map")
        k = frame
        if k is None:   # the view with the most 3D structure among every fifth frame
            k = max(range(0, len(poses), 5), key=lambda i: float(np.std(sc.renderer.render(poses[i]).depth)))
        color, depth, _ = sc.frame("map", k, poses)
        note = "none"
        for _ in range(100):
            mod, note = seed_modify(color, rng)
            if note != "none":
                break
        dark, dnote = dark_modify(color, rng)
        b_g = note.replace("tint=none", "no tint").replace("tint=", "")
        rows.append(np.hstack([_label(color, f"scene seed {seed}, frame {k}"),
                               _label(depth_colormap(depth), "depth 0-5 m (noisy)"),
                               _label(mod, f"seed recipe {b_g}"),
                               _label(dark, f"dark {dnote[5:]}")]))
    grid = np.vstack(rows)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), grid, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{out}: cannot write the figure")
    return out
