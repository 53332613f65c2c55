"""The depth net on real frames: 7 real KITTI raw frames with lidar depth (``../shared/data/kitti_raw_0023_tiny``).

The depth net was trained on the simulator only. For each depth model given (default: the
shipped one), runs it on the left colour images (``image_02``, resized to the net's input as the
robots do) and compares its metric depth with the projected Velodyne depth (the real ground
truth: about 4 % of the pixels, 5-80 m) at the net's resolution (nearest lidar sample per
pixel): ``abs_rel`` (mean |d - d*| / d*), ``rmse_m``, ``delta1`` (share with max(d/d*, d*/d) <
1.25) and the median ratio d / d* (1 for a metric net; above 1: too far), with no scale fitted.
The KITTI raw intrinsics (fx 721.5 px at 1242 px) are those of the odometry cameras the nets were
trained for (718.9 px at 1241 px) within 0.5 %. Skips with a message when the shared data is absent.

Run: ``.venv/bin/python benchmarks/bench_depth_real.py [--depth-model FILE ...] [--json]``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from dslam.data.images import read_image
from dslam.data.reference import shared_data_dir

DRIVE = Path("kitti_raw_0023_tiny") / "2011_09_26" / "2011_09_26_drive_0023_sync"
MAX_DEPTH_M = 80.0


def lidar_at(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The sparse lidar depth ``(H, W)`` at ``size`` ``(w, h)``: per target pixel, the nearest lidar
    return among the source pixels it covers (0 where none)."""
    height, width = depth.shape
    out = np.zeros((size[1], size[0]), dtype=np.float32)
    rows, cols = np.nonzero(depth > 0)
    values = depth[rows, cols]
    target_rows = np.minimum((rows * size[1]) // height, size[1] - 1)
    target_cols = np.minimum((cols * size[0]) // width, size[0] - 1)
    order = np.argsort(-values)  # write far first, so the nearest return of a pixel is written last
    out[target_rows[order], target_cols[order]] = values[order]
    return out


def score(depth_model: str | None, drive: Path) -> dict:
    from dslam.geometry import PinholeCamera
    from dslam.vo.direct import DirectRefiner

    K = np.loadtxt(drive / "image_02" / "cam.txt")  # noqa: N806
    camera = PinholeCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=1242, height=375)
    refiner = DirectRefiner.load(camera, depth_model)
    ratios, rel, sq = [], [], []
    frames = sorted((drive / "proj_depth" / "velodyne" / "image_02").glob("*.npz"))
    for lidar_file in frames:
        image = read_image(drive / "image_02" / "data" / f"{lidar_file.stem}.png")
        predicted = refiner.depth(image)
        truth = lidar_at(np.load(lidar_file)["velodyne_depth"], (predicted.shape[1], predicted.shape[0]))
        valid = (truth > 0) & (truth <= MAX_DEPTH_M)
        ratio = predicted[valid] / truth[valid]
        ratios.append(ratio)
        rel.append(np.abs(ratio - 1.0))
        sq.append((predicted[valid] - truth[valid]) ** 2)
    ratio, rel, sq = (np.concatenate(x) for x in (ratios, rel, sq))
    return {"depth_model": depth_model or "shipped", "frames": len(frames), "pixels": int(ratio.size),
            "abs_rel": float(rel.mean()), "rmse_m": float(np.sqrt(sq.mean())),
            "delta1": float(np.mean(np.maximum(ratio, 1.0 / ratio) < 1.25)), "median_ratio": float(np.median(ratio))}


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
    print(f"{root / DRIVE}: depth net against the lidar, no scale fitted")
    print(f"{'model':50s} {'abs_rel':>8s} {'rmse m':>7s} {'delta1':>7s} {'d/d* median':>12s}")
    for row in rows:
        print(f"{row['depth_model'][-50:]:50s} {row['abs_rel']:8.3f} {row['rmse_m']:7.2f} {row['delta1']:7.3f} "
              f"{row['median_ratio']:12.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
