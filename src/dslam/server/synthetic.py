"""Synthetic multi-robot scenes for the server's tests and benchmarks (no images, no rendering).

A scene is a set of ground-truth trajectories in one common world frame, each robot's drifting
odometry, and a 128-D *place code* per frame that behaves like a NetVLAD code: nearby places
with the same heading give similar codes, distant places or opposite headings give unrelated
ones.

Conventions: poses are ``world_from_cam`` (KITTI camera axes: x right, y down, z forward), the
ground plane is x-z, a heading ``h`` (radians) points the camera along ``(sin h, 0, cos h)``.
Every function takes a seeded ``numpy.random.Generator``; the same seed gives the same scene.

Place codes (:func:`place_codes`): random Fourier features of ``(x, z, c cos h, c sin h)``::

    code = normalise(cos(W @ [x, z, c cos h, c sin h] + b) + noise)

with ``W`` drawn once per scene (``W ~ N(0, 1 / length_m^2)``), so the cosine similarity of two
noise-free codes decays like ``exp(-d^2 / (2 length^2))`` with the distance ``d`` in that 4-D
space; ``c = heading_weight_m`` makes a heading change of 1 rad cost like ``c`` metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dslam.geometry import relative_se3, se3, se3_from_vec6, so3_exp

__all__ = [
    "PlaceCodeModel",
    "drifting_odometry",
    "grid_route",
    "poses_from_positions",
    "polyline_route",
    "place_codes",
]


def poses_from_positions(positions_xz: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``world_from_cam`` on the ground plane, each camera facing the next position.

    ``positions_xz`` (N, 2) in metres; the last pose keeps the previous heading.
    """
    positions_xz = np.asarray(positions_xz, dtype=float)
    if positions_xz.ndim != 2 or positions_xz.shape[1] != 2 or len(positions_xz) < 2:
        raise ValueError(f"positions must be (N >= 2, 2) x-z metres, got {positions_xz.shape}")
    steps = np.diff(positions_xz, axis=0)
    headings = np.arctan2(steps[:, 0], steps[:, 1])
    headings = np.r_[headings, headings[-1]]
    poses = np.empty((len(positions_xz), 4, 4))
    for index, (heading, (x, z)) in enumerate(zip(headings, positions_xz)):
        poses[index] = se3(so3_exp([0.0, heading, 0.0]), [x, 0.0, z])
    return poses


def polyline_route(waypoints_xz: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """(N, 4, 4) poses every ``step_m`` metres along the straight segments between waypoints (x, z)."""
    waypoints_xz = np.asarray(waypoints_xz, dtype=float)
    if step_m <= 0:
        raise ValueError(f"step_m must be positive, got {step_m}")
    lengths = np.linalg.norm(np.diff(waypoints_xz, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(lengths)]
    samples = np.arange(0.0, arc[-1] + 1e-9, step_m)
    positions = np.stack([np.interp(samples, arc, waypoints_xz[:, axis]) for axis in (0, 1)], axis=1)
    return poses_from_positions(positions)


def grid_route(
    rng: np.random.Generator,
    frames: int,
    block_m: float = 50.0,
    blocks: int = 6,
    step_m: float = 1.0,
) -> np.ndarray:
    """(frames, 4, 4) poses of a random drive on a street grid of ``blocks`` x ``blocks`` blocks.

    The robot starts at a random intersection and at each intersection takes a random street that
    does not turn back and stays inside the grid; ``step_m`` metres between frames.
    """
    directions = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
    node = rng.integers(0, blocks + 1, size=2)
    heading = directions[rng.integers(0, 4)]
    corners = [node.astype(float) * block_m]
    length_m = 0.0
    while length_m < frames * step_m + block_m:
        options = [d for d in directions if not np.array_equal(d, -heading) and np.all((node + d >= 0) & (node + d <= blocks))]
        heading = options[rng.integers(0, len(options))]
        node = node + heading
        corners.append(node.astype(float) * block_m)
        length_m += block_m
    return polyline_route(np.array(corners), step_m)[:frames]


def drifting_odometry(
    world_from_cam: np.ndarray,
    rng: np.random.Generator,
    translation_noise_frac: float = 0.01,
    rotation_noise_deg: float = 0.05,
    yaw_bias_deg: float = 0.02,
) -> np.ndarray:
    """Odometry ``robot_origin_from_cam`` (N, 4, 4) that drifts away from ``world_from_cam``.

    Each true step ``cam_t_from_cam_t1`` is perturbed by a Gaussian translation error of
    ``translation_noise_frac`` times its length per axis, a Gaussian rotation error of
    ``rotation_noise_deg`` per axis and a constant yaw bias ``yaw_bias_deg`` per frame (the kind
    of error that bends a VO trajectory); the first pose is the identity (the robot's origin).
    """
    world_from_cam = np.asarray(world_from_cam, dtype=float)
    steps = relative_se3(world_from_cam[:-1], world_from_cam[1:])
    out = np.tile(np.eye(4), (len(world_from_cam), 1, 1))
    for index, step in enumerate(steps):
        length = np.linalg.norm(step[:3, 3])
        noise = np.r_[
            rng.normal(0.0, translation_noise_frac * length, 3),
            np.radians(rng.normal(0.0, rotation_noise_deg, 3) + np.array([0.0, yaw_bias_deg, 0.0])),
        ]
        out[index + 1] = out[index] @ step @ se3_from_vec6(noise)
    return out


@dataclass(frozen=True, eq=False)
class PlaceCodeModel:
    """The random Fourier features of one scene (see the module docstring).

    ``projection`` (dim, 4) and ``phase`` (dim,) define the codes; ``heading_weight_m`` converts
    a heading (rad) into metres of the feature space.
    """

    projection: np.ndarray
    phase: np.ndarray
    heading_weight_m: float

    @classmethod
    def random(
        cls, rng: np.random.Generator, dim: int = 128, length_m: float = 4.0, heading_weight_m: float = 10.0
    ) -> "PlaceCodeModel":
        return cls(rng.normal(0.0, 1.0 / length_m, (dim, 4)), rng.uniform(0.0, 2 * np.pi, dim), heading_weight_m)

    def codes(self, world_from_cam: np.ndarray, rng: np.random.Generator, noise: float = 0.3) -> np.ndarray:
        """(N, dim) float32 unit codes of the poses, with Gaussian noise of ``noise`` per feature before normalising."""
        world_from_cam = np.asarray(world_from_cam, dtype=float)
        forward = world_from_cam[:, :3, 2]
        heading = np.arctan2(forward[:, 0], forward[:, 2])
        weight = self.heading_weight_m
        inputs = np.stack(
            [world_from_cam[:, 0, 3], world_from_cam[:, 2, 3], weight * np.cos(heading), weight * np.sin(heading)], axis=1
        )
        features = np.cos(inputs @ self.projection.T + self.phase) * np.sqrt(2.0 / len(self.phase))
        features = features + rng.normal(0.0, noise * np.sqrt(2.0 / len(self.phase)), features.shape)
        return (features / np.linalg.norm(features, axis=1, keepdims=True)).astype(np.float32)


def place_codes(
    world_from_cam: np.ndarray, model: PlaceCodeModel, rng: np.random.Generator, noise: float = 0.3
) -> np.ndarray:
    """Shorthand for ``model.codes(world_from_cam, rng, noise)``."""
    return model.codes(world_from_cam, rng, noise)
