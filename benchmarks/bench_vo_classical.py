"""Classical VO on the real KITTI 06 snippet: accuracy and time per frame for a few variants.

Prints, per variant, the estimated path length against the ground truth's, the final position
error (as % of the distance driven), the median rotation error per step, the fallback steps and
the median time of one step (one OpenCV thread; image reading excluded).

Run: ``.venv/bin/python benchmarks/bench_vo_classical.py`` (skips when the shared data is absent).
"""
from __future__ import annotations

import sys

import cv2
import numpy as np

from dslam.data.kitti import NETWORK_INPUT_SIZE, KittiSequence
from dslam.data.reference import shared_data_dir
from dslam.geometry import relative_se3, rotation_angle
from dslam.vo.classical import ClassicalVOConfig, run_classical_vo

SNIPPET = "kitti_real_stereo/seq06_000-050"

VARIANTS: dict[str, tuple[ClassicalVOConfig, tuple[int, int] | None]] = {
    "default (USAC accurate, reprojection scale), 1226x370": (ClassicalVOConfig(), None),
    "depth-ratio scale": (ClassicalVOConfig(scale_method="depth_ratio"), None),
    "no sub-pixel stereo": (ClassicalVOConfig(stereo_refine_half_window=0), None),
    "plain RANSAC essential matrix": (ClassicalVOConfig(essential_method="ransac"), None),
    "default at 608x160": (ClassicalVOConfig(), NETWORK_INPUT_SIZE),
}


def path_length(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def main() -> int:
    root = shared_data_dir()
    if root is None or not (root / SNIPPET).is_dir():
        print(f"skipped: {SNIPPET} not found (shared data folder absent)")
        return 0
    cv2.setNumThreads(1)
    print(f"{'variant':55s} {'length':>8s} {'final err':>10s} {'rot err/step':>13s} {'fails':>6s} {'ms/step':>8s}")
    for name, (config, size) in VARIANTS.items():
        sequence = KittiSequence.open(root / SNIPPET, size=size)
        result = run_classical_vo(sequence, config)
        truth = sequence.poses
        distance = path_length(truth)
        final_error = np.linalg.norm(result.world_from_cam[-1, :3, 3] - truth[-1, :3, 3])
        step_rot_err = [
            np.degrees(rotation_angle(relative_se3(relative_se3(t0, t1), relative_se3(e0, e1))))
            for t0, t1, e0, e1 in zip(truth[:-1], truth[1:], result.world_from_cam[:-1], result.world_from_cam[1:])
        ]
        print(
            f"{name:55s} {path_length(result.world_from_cam) / distance - 1:+8.1%} {final_error / distance:10.1%}"
            f" {np.median(step_rot_err):10.3f} deg {result.n_failures:6d} {np.median(result.step_time_ms[1:]):8.0f}"
        )
    print(f"ground truth: {len(truth)} frames, {distance:.1f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
