"""reloc-map: build a relocalization map from posed RGB-D frames, and describe one.

  reloc-map build FRAMES --out MAP [--features xfeat|superpoint|sift|asift|orb] [--global shared|hybrid|netvlad|thumbnail]
                                   [--keyframe-motion METRES,DEGREES] [--max-features N]
                                   [--precision fp32|fp16|int8] [--local-side auto|full|PIXELS]
                                   [--from-colmap MODEL_DIR] [--engine auto|onnxruntime|openvino|openvino-bf16]
  reloc-map calibrate MAP [--frames FRAMES]     the pose reference and gate of a map built before them
  reloc-map verify MAP                          every array against the sha256 in its header
  reloc-map info MAP                            extent, keyframes, points, size, calibrations
  reloc-map export MAP [--ply CLOUD.ply] [--tum POSES.txt] [--voxel METRES]
                                                a coloured point cloud (binary PLY) and the keyframe poses

FRAMES is any readable frame directory (native, TUM RGB-D, 7-Scenes) or ROS 2 bag (poses from
/tf: --pose-frames) whose frames carry camera-to-world poses, or take them from a COLMAP
reconstruction of the frames (--from-colmap; scaled to metres by the depth). The map folder holds the global descriptors (RGB and depth), the local
features and their world-frame 3D points of every keyframe, the auto-alpha calibration and the pose
reference (which camera the poses are: `reloc-map calibrate MAP` for a map built before it).
--precision picks the shipped ONNX variants (models/<stem>.<precision>.onnx) the map is built with;
the header records it, and reloc-run opens the map with the same ones. --engine runs them (the
header records the engine it resolved to: on a CPU with native bf16, auto computes in bf16).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..core.choices import ENGINES
from ..core.errors import FrameError
from ..core.progress import progress
from ..features.factory import default_features, default_global
from ..io.frames import open_frames
from ..map.format import load_map, read_header, verify_checksums, write_header
from ..mapping.build import build_map
from .options import (
    models_options,
    positive_int,
    run_cli,
    source_kwargs,
    source_options,
)


def parse_motion(text: str | None):
    if not text:
        return None
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--keyframe-motion: expected METRES,DEGREES, got {text!r}") from None
    if len(parts) == 1:
        parts.append(0.0)
    if len(parts) != 2 or min(parts) < 0:
        raise argparse.ArgumentTypeError(f"--keyframe-motion: expected two non-negative numbers, got {text!r}")
    return parts[0] or None, parts[1] or None


def _side(text: str):
    t = text.strip().lower()
    if t in ("auto", "full"):
        return None if t == "full" else "auto"
    try:
        return positive_int(t)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"--local-side: auto, full or a number of pixels, got {text!r}") from None


def cmd_build(a) -> int:
    features = a.features or default_features()
    gkind = a.global_desc or default_global()
    frames = open_frames(a.frames, **source_kwargs(a))
    skip_unposed = a.skip_unposed
    if a.from_colmap is not None:
        from ..io.colmap import colmap_frames
        frames, _ = colmap_frames(a.from_colmap, frames, log=lambda m: print(m, file=sys.stderr))
        skip_unposed = True         # the frames the reconstruction did not register
    out = build_map(frames, a.out, features=features, global_desc=gkind, max_features=a.max_features,
                    keyframe_motion=a.keyframe_motion, calibrate=not a.no_calibrate, calib_frames=a.calib_frames,
                    seed=a.seed, threads=a.threads, skip_unposed=skip_unposed, progress=progress,
                    precision=a.precision, engine=a.engine,
                    max_side=a.local_side)
    m = load_map(out)
    print(f"wrote {out}: {len(m)} keyframes, features {features}, global {gkind}, models {a.precision}, "
          f"{m.header['features']['keypoints']} keypoints ({m.header['features']['valid_points']} with depth), "
          f"{m.header['build_seconds']:.1f} s")
    return 0


def describe(m) -> str:
    h = m.header
    intr = h["intrinsics"]
    f = h["features"]
    lines = [f"{m.path}", f"  format          {h['format']}", f"  keyframes       {len(m)} "
             f"(of {h['source']['frames']} frames in {h['source']['path']})",
             f"  resolution      {intr['width']}x{intr['height']}  fx={intr['fx']:g} fy={intr['fy']:g} "
             f"cx={intr['cx']:g} cy={intr['cy']:g}",
             f"  depth scale     {h['depth_scale']:g} units per metre",
             f"  precision       {m.precision}" + ("" if h.get("precision") else " (not recorded: built before it was)"),
             f"  built by engine {h.get('engine') or '(not recorded: built before it was)'}",
             f"  features        {f['backend']} ({f['name']}), dim {f['dim']}{' binary' if f['binary'] else ''}, "
             f"{f['keypoints']} keypoints, {f['valid_points']} with depth, max {f['max_features']}, seen at "
             + (f"{f['max_side']} px" if f.get("max_side") else "the frames' size")
             + (f", sha256 {f['sha256'][:16]}" if f.get("sha256") else "")]
    for role in ("rgb", "depth"):
        g = h["global"][role]
        lines.append(f"  global {role:<8} {g['name']} dim {g['dim']}, sha256 {g['sha256'][:16]}")
    sel = h["keyframe_selection"]
    lines.append(f"  selection       motion >= {sel['motion_m'] or 0} m or {sel['motion_deg'] or 0} deg")
    cal = h["fusion"].get("auto")
    if cal:
        pairs = ", ".join(f"c={np.exp(x):.2g}->{y:g}" for x, y in zip(cal["log_contrast"], cal["alpha"]))
        lines.append(f"  auto alpha      {pairs}; valid-depth reference {cal['valid_ref']:.2f} "
                     f"({cal['samples']} calibration copies)")
    else:
        lines.append("  auto alpha      not calibrated")
    ref = h.get("pose_reference")
    if ref and ref.get("instant"):
        lines.append(f"  pose reference  {ref['instant']} camera: held-out keyframes {ref['keyframes']}, median rotation "
                     f"error {ref['rotation_deg_colour_checked']:.2f} deg colour-checked, "
                     f"{ref['rotation_deg_refined']:.2f} deg refined")
    else:
        lines.append(f"  pose reference  not calibrated{' (' + ref['reason'] + ')' if ref else ''}: colour (default)")
    gate = h.get("pose_gate") or {}
    if gate.get("calibrated"):
        for meth, g in gate["methods"].items():
            mult = ", ".join(f"{k} x{v:g}" for k, v in g["multipliers"].items()) or "as shipped"
            lines.append(f"  gate {meth:<10} {mult}: {g['attempts']} held-out attempts, {g['correct']} correct; "
                         f"shipped gate passes {g['shipped']['correct']} correct / {g['shipped']['wrong']} wrong, "
                         f"chosen {g['chosen']['correct']} / {g['chosen']['wrong']}")
    else:
        lines.append(f"  gate            shipped{' (' + gate['reason'] + ')' if gate.get('reason') else ' (not calibrated)'}")
    cov = h.get("pose_covariance") or {}
    for kind, c in (cov.get("kinds") or {}).items():
        if c.get("calibrated"):
            lines.append(f"  covariance {kind:<8} scale {c['scale']:.3g}, floor {np.sqrt(c['floor_m2']) * 100:.2f} cm / "
                         f"{np.degrees(np.sqrt(c['floor_rad2'])):.2f} deg: {c['held_out_poses']} held-out poses, "
                         f"{100 * c['inside_95_position']:.0f} % of positions inside the 95 % ellipsoid")
        else:
            lines.append(f"  covariance {kind:<8} shipped ({c.get('reason', 'not calibrated')})")
    if not cov.get("kinds"):
        lines.append(f"  covariance      shipped{' (' + cov['reason'] + ')' if cov.get('reason') else ' (not calibrated)'}")
    med = (h.get("scene") or {}).get("median_depth")
    lines.append(f"  median depth    {med:.2f} m" if med else "  median depth    not recorded")
    t = np.asarray(m.T_wc)[:, :3, 3]
    lines.append(f"  extent          {np.ptp(t, axis=0).round(2).tolist()} m (keyframe centres; x, y, z from "
                 f"{t.min(0).round(2).tolist()} to {t.max(0).round(2).tolist()})")
    lines.append(f"  points          {int(np.count_nonzero(np.asarray(m.valid)))} keypoints with a 3D point")
    size = sum(p.stat().st_size for p in Path(m.path).iterdir())
    lines.append(f"  size on disk    {size / 1e6:.1f} MB")
    return "\n".join(lines)


def cmd_calibrate(a) -> int:
    """Calibrate an existing map on its own keyframes (their depth read from the source frames)."""
    from ..features.factory import map_local_extractor
    from ..mapping.calibrate import calibrate
    m = load_map(a.map)
    src_path = a.frames or m.header["source"]["path"]
    src = open_frames(src_path, **source_kwargs(a))
    byname = {f.name: f for f in src}
    missing = [str(n) for n in m.names if str(n) not in byname]
    if missing:
        raise FrameError(f"{src_path}: {len(missing)} of the map's {len(m)} keyframes are not there (first: "
                         f"{missing[0]}); give the frames the map was built from with --frames")
    names = [str(n) for n in m.names]
    h = dict(m.header)
    h["scene"] = {"median_depth": m.median_depth()}
    m.header = h
    extractor = map_local_extractor(h, precision=m.precision)
    h.update(calibrate(m, lambda k: byname[names[k]], extractor, seed=a.seed, progress=progress))
    write_header(a.map, h)
    print(describe(load_map(a.map)))
    return 0


def cmd_verify(a) -> int:
    """Every array's checksum against the header's, then the loader's checks."""
    h = read_header(a.map)
    n = verify_checksums(a.map, h)
    m = load_map(a.map)
    if n == 0:
        print(f"{a.map}: no checksums in its header (built before they were recorded): shapes, dtypes and "
              f"finite values checked, {len(m)} keyframes; rebuild it to record them")
        return 1
    print(f"{a.map}: {n} arrays match their sha256; shapes, dtypes and finite values checked, {len(m)} keyframes")
    return 0


def cmd_info(a) -> int:
    print(describe(load_map(a.map)))
    return 0


def cmd_export(a) -> int:
    from ..map.export import map_cloud, write_keyframe_poses, write_ply
    if not a.ply and not a.tum:
        raise FrameError("reloc-map export: give --ply and/or --tum")
    m = load_map(a.map)
    if a.ply:
        P, C = map_cloud(m, voxel=a.voxel, progress=progress)
        write_ply(a.ply, P, C)
        print(f"wrote {a.ply}: {len(P)} points (map frame, metres)")
    if a.tum:
        write_keyframe_poses(m, a.tum)
        print(f"wrote {a.tum}: {len(m)} keyframe poses (TUM, camera-to-world)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="reloc-map", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("build", help="build a map folder from posed frames",
                       parents=[models_options(precision_default="fp32"), source_options()])
    p.add_argument("frames", help="frame directory with poses (native, TUM RGB-D or 7-Scenes)")
    p.add_argument("--out", required=True, type=Path, help="map folder to write (replaced if it is a map)")
    p.add_argument("--max-features", type=int, default=2000, help="keypoints per keyframe (default 2000)")
    p.add_argument("--local-side", type=_side, default="auto", metavar="auto|full|PIXELS",
                   help="learned local features: the longer side in pixels the network sees, for the keyframes "
                        "and every query of this map; auto (default): a smaller size where the map's own "
                        "keyframes show it costs no correct pose, else the frames' size; full: the frames' size")
    p.add_argument("--keyframe-motion", type=parse_motion, default=None, metavar="METRES,DEGREES",
                   help="keep a frame only when it moved this far or turned this much from the last kept one "
                        "(default: keep every frame)")
    p.add_argument("--skip-unposed", action="store_true", help="leave out frames without a pose instead of refusing")
    p.add_argument("--from-colmap", type=Path, default=None, metavar="MODEL_DIR",
                   help="take the poses from a COLMAP sparse model of these frames (cameras/images/points3D, text "
                        "or binary), scaled to metres by the frames' depth; unregistered frames are left out")
    p.add_argument("--no-calibrate", action="store_true", help="skip the auto-alpha calibration")
    p.add_argument("--calib-frames", type=int, default=40, help="keyframes degraded for the calibration (default 40)")
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration's random choices (default 0)")
    p.add_argument("--engine", choices=list(ENGINES), default="auto",
                   help="what runs the ONNX models while the map is built (default auto, as reloc-run --engine; "
                        "the one it resolves to is recorded in the header)")
    p.set_defaults(fn=cmd_build)
    p = sub.add_parser("calibrate", help="calibrate an existing map's pose reference and gate on its own keyframes",
                       parents=[source_options()])
    p.add_argument("map", type=Path)
    p.add_argument("--frames", default=None, help="the frames it was built from (default: the header's source path)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=cmd_calibrate)
    p = sub.add_parser("verify", help="check every array of a map against the checksums in its header")
    p.add_argument("map", type=Path)
    p.set_defaults(fn=cmd_verify)
    p = sub.add_parser("info", help="describe a map folder")
    p.add_argument("map", type=Path)
    p.set_defaults(fn=cmd_info)
    p = sub.add_parser("export", help="a map's point cloud (PLY) and keyframe poses (TUM)")
    p.add_argument("map", type=Path)
    p.add_argument("--ply", type=Path, default=None, help="write the coloured point cloud here (binary PLY)")
    p.add_argument("--tum", type=Path, default=None, help="write the keyframes' poses here (TUM trajectory)")
    p.add_argument("--voxel", type=float, default=None, metavar="METRES",
                   help="the cloud's voxel grid edge (default: 0.5 %% of the map's median depth)")
    p.set_defaults(fn=cmd_export)
    return ap


def main(argv=None) -> int:
    return run_cli("reloc-map", lambda: _run(build_parser().parse_args(argv)))


def _run(a) -> int:
    return a.fn(a)


if __name__ == "__main__":
    sys.exit(main())
