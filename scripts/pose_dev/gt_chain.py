"""Is the ground truth consistent with the images along a stretch? Frame-to-frame odometry check.

    python scripts/pose_dev/gt_chain.py START END [--step 1]

Chains frame-to-frame poses of the raw 7-Scenes kitchen (../shared/data/7scenes-redkitchen, every
frame) from frame START to frame END with the runtime's own pose stage (XFeat matches, RANSAC-Kabsch,
point-to-plane ICP refinement; the earlier frame is the only "keyframe", in its own camera frame), and
prints, every 5 frames, how far the chained pose is from the ground truth's relative motion
T_START^-1 T_k. A small per-step error (mm) that still ends centimetres from the ground truth's
relative motion means the ground truth itself moves differently from what the images show there.
END < START chains backwards.
"""
import argparse
import sys
from pathlib import Path

import numpy as np
from rgbd_reloc.runtime.core.geometry import inv_se3, lift_keypoints, rotation_error_deg, translation_error
from rgbd_reloc.runtime.features.local_onnx import OnnxLocalExtractor
from rgbd_reloc.runtime.inference.onnx_model import default_model_path
from rgbd_reloc.runtime.io.frames import open_frames
from rgbd_reloc.runtime.pose.config import PoseConfig
from rgbd_reloc.runtime.pose.estimate import estimate_pose
from rgbd_reloc.runtime.pose.icp import downsample_depth
from rgbd_reloc.runtime.pose.view import KeyframeView

KITCHEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("start", type=int)
    ap.add_argument("end", type=int)
    ap.add_argument("--step", type=int, default=1)
    ap.add_argument("--data", default=str(KITCHEN))
    a = ap.parse_args(argv)
    src = open_frames(a.data)
    ext = OnnxLocalExtractor(default_model_path("xfeat"), top_k=2000, threads=1)
    conf = PoseConfig(topk=1, refine="icp")
    sgn = 1 if a.end >= a.start else -1
    order = list(range(a.start, a.end + sgn, sgn * a.step))
    T_chain = np.eye(4)               # pose of frame k in frame START's camera
    T0 = src[order[0]].pose
    prev = None
    for k in order:
        fr = src[k]
        color, depth = fr.color(), fr.depth()
        feats = ext(color)
        if prev is not None:
            est = estimate_pose(feats, depth, fr.intrinsics, [prev], conf)
            if est.T_attempt is None:
                print(f"frame {k}: no pose ({est.reason}); stopping")
                return 1
            T_chain = T_chain @ est.T_attempt      # prev view's frame is prev camera
        gt_rel = inv_se3(T0) @ fr.pose
        if (k - order[0]) % 5 == 0 or k == order[-1]:
            print(f"frame {k:4d}: chained vs ground-truth relative motion {translation_error(T_chain, gt_rel) * 100:5.1f} cm "
                  f"{rotation_error_deg(T_chain, gt_rel):4.2f} deg   (ground truth moved "
                  f"{np.linalg.norm(gt_rel[:3, 3]) * 100:.0f} cm, {rotation_error_deg(gt_rel, np.eye(4)):.0f} deg)")
        P, valid = lift_keypoints(feats.keypoints, depth, fr.intrinsics)
        small, sintr = downsample_depth(depth, fr.intrinsics, 4)
        prev = KeyframeView(fr.name, np.eye(4), feats, P, valid, small, sintr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
