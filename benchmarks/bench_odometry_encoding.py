"""What int16 odometry (:class:`dslam.comm.CompactOdometryBatch`) does to a robot's trajectory
as the server chains it, on the KITTI 00 split (two robots, as ``dslam demo --route 00.txt``).

Each robot's motions are those of its half of KITTI 00's ground truth (the VO's motions would
do the same: the rounding does not depend on how good they are). Per robot, the server's
chained poses against the robot's own, position and rotation, largest over the run and at the
last frame:

* **feedback** (what the agents send, :class:`dslam.comm.policy.OdometryEncoder`): each frame's
  rounding fed into the next frame's motion;
* **independent**: each motion rounded on its own (a random walk of the roundings, here one
  realisation), and the random walk's RMS at the last frame over ``--trials`` simulated
  roundings (uniform errors within half a step, independent per frame and component);
* bytes per frame of the compact batches against float32 batches at 10 frames per batch.

    .venv/bin/python benchmarks/bench_odometry_encoding.py [--poses ../shared/data/kitti_odometry_poses/00.txt]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dslam.comm.messages import (
    COMPACT_ROTATION_STEP_RAD,
    COMPACT_TRANSLATION_STEP_M,
    CompactOdometryBatch,
    OdometryBatch,
    compact_motions,
    decode,
    encode,
)
from dslam.comm.policy import OdometryEncoder, PendingBatch
from dslam.data.trajectory import read_kitti_poses
from dslam.geometry import chain_motions, se3_from_vec6, se3_inverse

DEFAULT_POSES = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_odometry_poses" / "00.txt"




def errors(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: position distance (m) and rotation angle (rad) between poses ``a`` and ``b``."""
    angles = np.linalg.norm(Rotation.from_matrix(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3]).as_rotvec(), axis=1)
    return np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1), angles


def batches(motions: np.ndarray, per_batch: int, period_s: float) -> list[PendingBatch]:
    n = len(motions)
    return [PendingBatch(list(range(i, min(n, i + per_batch))), [f * period_s for f in range(i, min(n, i + per_batch))],
                         list(motions[i : i + per_batch]), [False] * len(motions[i : i + per_batch]))
            for i in range(0, n, per_batch)]


def received(messages: list[OdometryBatch]) -> np.ndarray:
    """The server's chained poses of the batches' frames, each batch decoded from its bytes."""
    motions = np.concatenate([decode(encode(m)).cam_prev_from_cam for m in messages])
    return chain_motions(motions)


def random_walk_rms(motions: np.ndarray, trials: int, seed: int) -> tuple[float, float]:
    """RMS over ``trials`` of the last frame's position (m) and rotation (rad) error when every
    motion gets independent uniform rounding errors of half a step per component."""
    rng = np.random.default_rng(seed)
    truth = chain_motions(motions)[-1]
    steps = np.array([COMPACT_TRANSLATION_STEP_M] * 3 + [COMPACT_ROTATION_STEP_RAD] * 3)
    vec6s = np.concatenate([motions[:, :3, 3], Rotation.from_matrix(motions[:, :3, :3]).as_rotvec()], axis=1)
    position, rotation = [], []
    for _ in range(trials):
        noisy = vec6s + rng.uniform(-0.5, 0.5, vec6s.shape) * steps
        perturbed = np.array([se3_from_vec6(v) for v in noisy])
        last = chain_motions(perturbed)[-1]
        p, r = errors(last[None], truth[None])
        position.append(p[0])
        rotation.append(r[0])
    return float(np.sqrt(np.mean(np.square(position)))), float(np.sqrt(np.mean(np.square(rotation))))


def evaluate_robot(poses: np.ndarray, trials: int, seed: int) -> dict:
    poses = poses.copy()
    # the file's rotations are printed to 7 digits (orthonormal to ~1e-7): made rotations first,
    # else chaining them drifts by itself (0.1 m over a robot's half of 00, with any encoding)
    poses[:, :3, :3] = Rotation.from_matrix(poses[:, :3, :3]).as_matrix()
    motions = np.concatenate([np.eye(4)[None], se3_inverse(poses[:-1]) @ poses[1:]])
    own = chain_motions(motions)
    pending = batches(motions, per_batch=10, period_s=0.05)
    encoder = OdometryEncoder()
    feedback = [encoder.batch("r0", i + 1, b) for i, b in enumerate(pending)]
    independent = [CompactOdometryBatch.of("r0", i + 1, b.frames, b.times_s, np.stack(b.cam_prev_from_cam))
                   for i, b in enumerate(pending)]
    plain = [OdometryBatch.of("r0", i + 1, b.frames, b.times_s, np.stack(b.cam_prev_from_cam))
             for i, b in enumerate(pending)]
    out = {"frames": len(poses), "path_length_m": float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()),
           "exact_frames": int(sum(m.codes.exact.sum() for m in feedback)),
           "bytes_per_frame_compact": sum(len(encode(m)) for m in feedback) / len(poses),
           "bytes_per_frame_float32": sum(len(encode(m)) for m in plain) / len(poses)}
    for name, messages in (("feedback", feedback), ("independent", independent), ("float32", plain)):
        p, r = errors(received(messages), own)
        out[name] = {"max_position_m": float(p.max()), "last_position_m": float(p[-1]),
                     "max_rotation_rad": float(r.max()), "last_rotation_rad": float(r[-1])}
    rms_p, rms_r = random_walk_rms(motions, trials, seed)
    out["random_walk_rms_last"] = {"position_m": rms_p, "rotation_rad": rms_r, "trials": trials}
    # sanity: the feedback's motions are what the decoder reconstructs
    assert np.array_equal(compact_motions(feedback[0].cam_prev_from_cam[:1])[0], feedback[0].cam_prev_from_cam[0])
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=Path, default=DEFAULT_POSES, help="KITTI poses file (default: 00)")
    parser.add_argument("--robots", type=int, default=2, help="robots to split the route among (default 2)")
    parser.add_argument("--trials", type=int, default=20, help="simulated roundings for the random walk's RMS")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    poses = read_kitti_poses(args.poses).poses
    length = int(round(len(poses) / args.robots))
    report = {}
    for k in range(args.robots):
        part = poses[k * length : len(poses) if k == args.robots - 1 else (k + 1) * length]
        report[f"r{k}"] = evaluate_robot(se3_inverse(part[0]) @ part, args.trials, args.seed + k)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
