"""Rigid-body geometry and the pinhole camera, in numpy.

Conventions used across dslam
-----------------------------
* A pose is a 4x4 homogeneous matrix ``world_from_cam`` (KITTI's convention: it maps points
  in camera-0 coordinates to the world frame, which is camera 0 at the first frame).
* A relative motion is named ``a_from_b``: it maps points in frame ``b`` to frame ``a``.
  Composition reads right to left: ``a_from_c = a_from_b @ b_from_c``.
* Camera axes follow KITTI / OpenCV: x right, y down, z forward.
* Rotations as vectors are axis-angle (``rotvec``, radians); a 6-vector pose is
  ``[tx, ty, tz, rx, ry, rz]`` (translation first, then axis-angle).

No torch here: this is the host-side numpy path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "PinholeCamera",
    "chain_motions",
    "is_se3",
    "relative_se3",
    "rotation_angle",
    "se3",
    "se3_from_vec6",
    "se3_inverse",
    "so3_exp",
    "so3_log",
    "vec6_from_se3",
]


def se3(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """4x4 transform from a (3, 3) rotation and a (3,) translation (identity where omitted)."""
    out = np.eye(4)
    if rotation is not None:
        out[:3, :3] = rotation
    if translation is not None:
        out[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
    return out


def se3_inverse(a_from_b: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or a stack (N, 4, 4) of rigid transforms: ``b_from_a``."""
    a_from_b = np.asarray(a_from_b, dtype=float)
    rot_t = np.swapaxes(a_from_b[..., :3, :3], -1, -2)
    out = np.zeros_like(a_from_b)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ a_from_b[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative_se3(world_from_a: np.ndarray, world_from_b: np.ndarray) -> np.ndarray:
    """``a_from_b = inv(world_from_a) @ world_from_b``, so ``world_from_a @ a_from_b == world_from_b``."""
    return se3_inverse(world_from_a) @ np.asarray(world_from_b, dtype=float)


def chain_motions(prev_from_cam: np.ndarray) -> np.ndarray:
    """``(N, 4, 4)`` poses ``origin_from_cam`` of frames whose motions from the frame before are
    ``prev_from_cam`` (N, 4, 4): frame 0 is the origin (its motion is ignored), frame i is
    ``pose[i - 1] @ prev_from_cam[i]``."""
    motions = np.asarray(prev_from_cam, dtype=float)
    if motions.ndim != 3 or motions.shape[1:] != (4, 4):
        raise ValueError(f"chain_motions: expected (N, 4, 4) motions, got {motions.shape}")
    poses = np.empty_like(motions)
    if len(motions):
        poses[0] = np.eye(4)
    for i in range(1, len(motions)):
        poses[i] = poses[i - 1] @ motions[i]
    return poses


def is_se3(matrix: np.ndarray, atol: float = 1e-6) -> bool:
    """True if ``matrix`` is a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        return False
    rot = matrix[:3, :3]
    return bool(
        np.allclose(rot @ rot.T, np.eye(3), atol=atol)
        and abs(np.linalg.det(rot) - 1.0) < atol
        and np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=atol)
    )


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues' formula)."""
    rotvec = np.asarray(rotvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(rotvec))
    k = _skew(rotvec)
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * k @ k
    return np.eye(3) + np.sin(theta) / theta * k + (1.0 - np.cos(theta)) / theta**2 * k @ k


def so3_log(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix, angle in [0, pi]."""
    rotation = np.asarray(rotation, dtype=float)
    cos_theta = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    vee = np.array(
        [rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]]
    )
    if theta < 1e-6:
        return 0.5 * vee
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        sym = (rotation + np.eye(3)) / 2.0
        axis = sym[np.argmax(np.diag(sym))]
        axis = axis / np.linalg.norm(axis)
        if np.dot(axis, vee) < 0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * vee


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle (radians) of a rotation matrix, as the KITTI devkit computes it."""
    return float(np.arccos(np.clip((np.trace(np.asarray(rotation)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def se3_from_vec6(vec6: np.ndarray) -> np.ndarray:
    """4x4 transform from ``[tx, ty, tz, rx, ry, rz]`` (translation, axis-angle)."""
    vec6 = np.asarray(vec6, dtype=float).reshape(6)
    return se3(so3_exp(vec6[3:]), vec6[:3])


def vec6_from_se3(transform: np.ndarray) -> np.ndarray:
    """``[tx, ty, tz, rx, ry, rz]`` of a 4x4 transform; inverse of :func:`se3_from_vec6`."""
    transform = np.asarray(transform, dtype=float)
    return np.concatenate([transform[:3, 3], so3_log(transform[:3, :3])])


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels.

    Projection: ``u = fx * x / z + cx``, ``v = fy * y / z + cy`` for a point (x, y, z) in the
    camera frame (x right, y down, z forward); pixel centres sit at integer coordinates.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the matrix
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "PinholeCamera":  # noqa: N803
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """Intrinsics of the same camera after resizing the whole image to ``width`` x ``height``.

        With pixel centres at integers, a resize by ``s`` maps ``u -> (u + 0.5) * s - 0.5``, which
        is what OpenCV's and PIL's area/bilinear resizes do.
        """
        sx = width / self.width
        sy = height / self.height
        return PinholeCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, int(width), int(height)
        )

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points to (N, 2) pixel coordinates (no visibility test)."""
        points_cam = np.asarray(points_cam, dtype=float)
        z = points_cam[:, 2]
        return np.stack([self.fx * points_cam[:, 0] / z + self.cx, self.fy * points_cam[:, 1] / z + self.cy], axis=1)

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(N, 2) pixels with (N,) z-depths to (N, 3) camera-frame points."""
        pixels = np.asarray(pixels, dtype=float)
        depth = np.asarray(depth, dtype=float)
        x = (pixels[:, 0] - self.cx) / self.fx * depth
        y = (pixels[:, 1] - self.cy) / self.fy * depth
        return np.stack([x, y, depth], axis=1)

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view in degrees."""
        return float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx)))
