"""How far the map's depth geometry pulls a query away from its ground truth.

    python scripts/pose_dev/gt_consistency.py PROTOCOL NAME [NAME ...]

For each named query: depth-only point-to-plane ICP against its five ground-truth-nearest keyframes,
started AT the ground-truth pose. A large drift means the ground truth and the keyframes' depth
(placed with their ground-truth poses) disagree there, so no depth-based pose can be within that
distance of the ground truth.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_eval import build_views, oracle  # noqa: E402
from rgbd_reloc.runtime.core.geometry import rotation_error_deg, translation_error  # noqa: E402
from rgbd_reloc.runtime.io.frames import open_frames  # noqa: E402
from rgbd_reloc.runtime.pose.icp import IcpConfig, refine_pose  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("protocol", help="a split under /tmp/splits written by ../shared/tools/make_split.py")
    ap.add_argument("names", nargs="+", help="query frame names, e.g. 000150")
    a = ap.parse_args(argv)
    root = Path("/tmp/splits") / a.protocol
    views = build_views(root / "map", "xfeat", 2048)
    for fr in open_frames(root / "query"):
        if fr.name not in a.names:
            continue
        gt = fr.pose
        cands = [views[i] for i in oracle(gt, views, 5)]
        T = refine_pose(fr.depth(), fr.intrinsics, cands, gt, IcpConfig(), all_levels=True)
        print(f"{fr.name}: ICP from the ground truth ends {translation_error(T, gt) * 100:.1f} cm, "
              f"{rotation_error_deg(T, gt):.1f} deg away (keyframes {', '.join(c.name for c in cands)})")


if __name__ == "__main__":
    main()
