"""Evaluation: the KITTI odometry metric, ATE/RPE through evo, place-recognition PR figures, plots.

* :mod:`dslam.eval.odometry`: :func:`kitti_odometry_error` (the official devkit's t_err / r_err).
* :mod:`dslam.eval.trajectory`: :func:`ate`, :func:`rpe`, :func:`align_poses` (evo), and
  :func:`match_trajectories` to pair two trajectory files.
* :mod:`dslam.eval.place`: :func:`evaluate_place_recognition` with loop ground truth from poses
  or from a pair list.
* :mod:`dslam.eval.plots`: ``plot_*`` functions that draw on an axes, ``save_*`` wrappers that
  write a PNG and a JSON of its numbers.

Importing this package loads numpy and scipy (through the trajectory readers); evo and matplotlib
load on first use.
"""
from dslam.eval.odometry import KittiOdometryResult, NoSegmentsError, kitti_odometry_error
from dslam.eval.place import (
    LoopGroundTruth,
    PlaceResult,
    evaluate_place_recognition,
    loop_ground_truth_from_positions,
    read_loop_pairs,
)
from dslam.eval.trajectory import Alignment, AteResult, RpeResult, align_poses, ate, match_trajectories, rpe

__all__ = [
    "Alignment",
    "AteResult",
    "KittiOdometryResult",
    "LoopGroundTruth",
    "NoSegmentsError",
    "PlaceResult",
    "RpeResult",
    "align_poses",
    "ate",
    "evaluate_place_recognition",
    "kitti_odometry_error",
    "loop_ground_truth_from_positions",
    "match_trajectories",
    "read_loop_pairs",
    "rpe",
]
