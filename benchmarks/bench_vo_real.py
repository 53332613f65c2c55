"""The robots' VO on real frames: the real KITTI 06 snippet of ``../shared/data/`` (51 stereo frames).

For each VO (the keyframe VO the robots run, the pose net alone, the classical stereo-scaled
baseline), runs ``dslam vo run`` on the snippet and prints the scale ratio (estimated path length
over the true one: metric VO should give 1), the ATE after an SE(3) fit (no scale) in metres and
in % of the path, and the one-frame RPE. Skips with a message when the shared data is absent.

Run: ``.venv/bin/python benchmarks/bench_vo_real.py [--out DIR] [--json]``.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from dslam.cli import main as dslam
from dslam.data.kitti import KittiSequence
from dslam.data.reference import shared_data_dir
from dslam.data.trajectory import read_kitti_poses
from dslam.eval.trajectory import ate, rpe

SNIPPET = Path("kitti_real_stereo") / "seq06_000-050"
RUNS = (("keyframe VO (the robots' default; the folder states no camera height)", []),
        ("keyframe VO, road-plane scale at KITTI's 1.65 m camera height", ["--camera-height", "1.65"]),
        ("pose net alone (de-rotation)", ["--vo", "posenet"]),
        ("classical (ORB, stereo scale)", ["--method", "classical"]))


def path_length_m(poses: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="folder for the trajectories (default: a temporary one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    root = shared_data_dir()
    if root is None or not (root / SNIPPET).is_dir():
        print(f"skipped: the real KITTI snippet {SNIPPET} is not in the shared data (set DSLAM_SHARED_DATA)")
        return 0
    snippet = root / SNIPPET
    truth = KittiSequence.open(snippet, load_right=False).poses
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_vo_real_"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for index, (name, options) in enumerate(RUNS):
        estimate_file = out / f"vo_{index}.txt"
        if dslam(["vo", "run", "--sequence", str(snippet), "--out", str(estimate_file), "--json"] + options) != 0:
            raise SystemExit(f"dslam vo run failed for {name}")
        estimate = read_kitti_poses(estimate_file).poses
        fitted = ate(truth, estimate, "se3")
        relative = rpe(truth, estimate)
        rows.append({"vo": name, "scale_ratio": path_length_m(estimate) / path_length_m(truth),
                     "ate_se3_m": fitted.rmse_m, "ate_pct_of_path": 100 * fitted.rmse_m / path_length_m(truth),
                     "rpe_trans_rmse_m": relative.to_dict()["trans_rmse_m"],
                     "rpe_rot_rmse_deg": relative.to_dict()["rot_rmse_deg"]})
    result = {"sequence": str(snippet), "path_m": path_length_m(truth), "frames": len(truth), "rows": rows,
              "targets": "scale ratio 1 +- 0.1, SE(3)-ATE <= 2 % of the path (the robots' VO)"}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{snippet} ({len(truth)} frames, {result['path_m']:.1f} m)")
    print(f"{'VO':38s} {'scale':>6s} {'ATE m':>7s} {'ATE %':>6s} {'RPE m':>7s} {'RPE deg':>8s}")
    for row in rows:
        print(f"{row['vo']:38s} {row['scale_ratio']:6.3f} {row['ate_se3_m']:7.2f} {row['ate_pct_of_path']:6.2f} "
              f"{row['rpe_trans_rmse_m']:7.3f} {row['rpe_rot_rmse_deg']:8.3f}")
    print(f"targets: {result['targets']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
