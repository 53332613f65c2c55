"""The depth net on real frames: 7 real KITTI raw frames with lidar depth (``../shared/data/kitti_raw_0023_tiny``).

The depth net was trained on the simulator only. For each depth model given (default: the
shipped one), scores it with ``dslam eval depth``'s implementation (:func:`dslam.eval.depth.evaluate_depth`:
the left colour images fed as the robots feed them, the net's depth resized back to the full
1242x375 image and compared with the projected Velodyne depth there, Garg crop, 1e-3-80 m,
Eigen et al.'s metrics per frame then averaged), at the net's own metric scale and median-scaled.
The KITTI raw intrinsics (fx 721.5 px at 1242 px) are those of the odometry cameras the nets were
trained for (718.9 px at 1241 px) within 0.5 %. Skips with a message when the shared data is absent.

Run: ``.venv/bin/python benchmarks/bench_depth_real.py [--depth-model FILE ...] [--json]``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dslam.data.reference import shared_data_dir

DRIVE = Path("kitti_raw_0023_tiny") / "2011_09_26" / "2011_09_26_drive_0023_sync"


def score(depth_model: str | None, drive: Path) -> dict:
    from dslam.data.kitti import NETWORK_INPUT_SIZE
    from dslam.data.sequence import open_sequence
    from dslam.data.view import network_view
    from dslam.eval.depth import evaluate_depth
    from dslam.vo.direct import DirectRefiner

    sequence = open_sequence(drive, layout="kitti-raw", load_right=False, load_depth=True)
    refiner = DirectRefiner.load(network_view(sequence.native_camera, NETWORK_INPUT_SIZE).camera, depth_model)
    result = evaluate_depth(sequence, refiner.depth, NETWORK_INPUT_SIZE).to_dict()
    return {"depth_model": depth_model or "shipped", **result}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--depth-model", nargs="+", default=[None], metavar="FILE",
                        help="depth nets to score (.pt, a training checkpoint or depthnet.pt; default: the shipped one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    root = shared_data_dir()
    if root is None or not (root / DRIVE).is_dir():
        print(f"skipped: the real KITTI raw frames {DRIVE} are not in the shared data (set DSLAM_SHARED_DATA)")
        return 0
    rows = [score(model, root / DRIVE) for model in args.depth_model]
    if args.json:
        print(json.dumps({"drive": str(root / DRIVE), "rows": rows}))
        return 0
    print(f"{root / DRIVE}: depth net against the lidar (Garg crop, 80 m cap, mean over frames)")
    print(f"{'model':40s} {'scale':14s} {'abs_rel':>8s} {'sq_rel':>7s} {'rmse m':>7s} {'rmse log':>8s} {'delta1':>7s} "
          f"{'d*/d median':>12s}")
    for row in rows:
        for name in ("native", "median_scaled"):
            metrics = row[name]
            print(f"{row['depth_model'][-40:]:40s} {name:14s} {metrics['abs_rel']:8.3f} {metrics['sq_rel']:7.3f} "
                  f"{metrics['rmse_m']:7.2f} {metrics['rmse_log']:8.3f} {metrics['delta1']:7.3f} "
                  f"{row['scale_ratio_median']:12.3f}")
    print("targets (issue 19): abs_rel <= 0.20 native, <= 0.15 median-scaled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
