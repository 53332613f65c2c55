"""Stereo rendering of a world, and sequences written in the KITTI odometry layout.

Camera model: KITTI's rectified stereo rig. Camera 0 (left) sits at the route's pose; the right
camera is :data:`BASELINE_M` to its right (+x), same orientation. Intrinsics are those of
KITTI 00 (1241x376) scaled to the output size with :meth:`PinholeCamera.scaled`, so every size
has KITTI's field of view (608x160 gives fx = 352.2, fy = 305.9, non-square pixels like
Depth-VO-Feat's resized input).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dslam.geometry import PinholeCamera, se3
from dslam.sim import _kernel as K
from dslam.sim.routes import CAMERA_HEIGHT_M, FRAME_PERIOD_S, Route
from dslam.sim.world import World

__all__ = ["BASELINE_M", "KITTI_00_CAMERA", "Renderer", "kitti_camera", "render_robots", "render_sequence"]

#: KITTI's stereo baseline (P1 of sequence 00: 386.1448 / 718.856 = 0.537 m, rounded as KITTI states it).
BASELINE_M = 0.54
#: Rectified left camera of KITTI odometry sequence 00 (calib.txt P0), full resolution.
KITTI_00_CAMERA = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376)


def kitti_camera(width: int = 608, height: int = 160) -> PinholeCamera:
    """KITTI 00's intrinsics scaled to ``width`` x ``height``."""
    if width < 8 or height < 8:
        raise ValueError(f"image size {width}x{height} is too small (at least 8x8)")
    return KITTI_00_CAMERA.scaled(width, height)


class Renderer:
    """Renders views of a :class:`World` through one pinhole camera.

    Args:
        world: the city.
        camera: intrinsics and image size (e.g. :func:`kitti_camera`).
        baseline_m: distance of the right camera from the left, along the left camera's x.
        threads: numba threads for a render (``None``: numba's current setting). The result does
            not depend on it: every pixel is computed on its own.
    """

    def __init__(self, world: World, camera: PinholeCamera, baseline_m: float = BASELINE_M, threads: int | None = None):
        self.world = world
        self.camera = camera
        self.baseline_m = float(baseline_m)
        self.threads = threads
        self._args = world.kernel_args()
        self._lut = K.tone_lut()

    @property
    def right_from_left(self) -> np.ndarray:
        """Pose of the right camera in the left camera's frame: (4, 4), a pure +x translation."""
        return se3(translation=[self.baseline_m, 0.0, 0.0])

    def render(self, world_from_cams: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Views from poses (V, 4, 4): RGB (V, H, W, 3) uint8 and z-depth (V, H, W) float32 (m, 0 = sky)."""
        import numba

        poses = np.ascontiguousarray(np.asarray(world_from_cams, dtype=np.float64).reshape(-1, 4, 4))
        cam = self.camera
        rgb = np.empty((len(poses), cam.height, cam.width, 3), dtype=np.uint8)
        depth = np.empty((len(poses), cam.height, cam.width), dtype=np.float32)
        work = np.empty((len(poses) * cam.height, K.WORK_COLS))
        previous = numba.get_num_threads()
        threads = previous if self.threads is None else max(1, min(int(self.threads), numba.config.NUMBA_NUM_THREADS))
        jobs = len(poses) * cam.height
        # thread k of the static schedule gets rows k, k + T, k + 2T, ...: sky and road rows mixed
        order = np.concatenate([np.arange(k, jobs, threads) for k in range(threads)]).astype(np.int64)
        numba.set_num_threads(threads)
        try:
            K.render_views(poses, cam.fx, cam.fy, cam.cx, cam.cy, order, *self._args, self._lut, work, rgb, depth)
        finally:
            numba.set_num_threads(previous)
        return rgb, depth

    def render_stereo(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Left RGB (H, W, 3) uint8, right RGB, left z-depth (H, W) float32 for camera 0 at ``world_from_cam``."""
        world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
        poses = np.stack([world_from_cam, world_from_cam @ self.right_from_left])
        rgb, depth = self.render(poses)
        return rgb[0], rgb[1], depth[0]


def _projections(camera: PinholeCamera, baseline_m: float) -> dict[str, np.ndarray]:
    """KITTI calib P0..P3: P0 = P2 = K [I | 0], P1 = P3 = K [I | (-baseline, 0, 0)]."""
    k = camera.K
    left = np.hstack([k, np.zeros((3, 1))])
    right = left.copy()
    right[0, 3] = -camera.fx * baseline_m
    return {"P0": left, "P1": right, "P2": left.copy(), "P3": right.copy()}


def render_sequence(
    world: World,
    route: Route,
    out_dir: str | Path,
    camera: PinholeCamera | None = None,
    *,
    depth: bool = False,
    threads: int | None = None,
    progress: bool = False,
    meta: dict | None = None,
    right: bool = True,
) -> Path:
    """Render every pose of ``route`` into ``out_dir`` in the KITTI odometry layout; returns ``out_dir``.

    Writes ``image_2/NNNNNN.png`` (left) and ``image_3/`` (right; not with ``right=False``, a
    monocular sequence in half the time), 8-bit RGB; ``calib.txt``
    (P0..P3); ``times.txt`` (0.1 s steps from 0); ``poses.txt`` (``world_from_cam`` re-based so
    the first frame is the identity, as KITTI's); ``world_from_origin.txt`` (the first frame's
    pose in the world frame); with ``depth``, ``depth/NNNNNN.png`` (KITTI depth encoding,
    uint16 = metres * 256, 0 = sky); and ``sim.json`` (``meta`` plus the route's frame numbers).
    Same world, route and camera give the same bytes.
    """
    from dslam.data.kitti import write_calib, write_depth_png, write_image, write_times
    from dslam.data.trajectory import write_kitti_poses

    camera = camera or kitti_camera()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    renderer = Renderer(world, camera, threads=threads)
    poses = route.world_from_cam
    frames = range(len(poses))
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc=f"sim {route.name}", unit="frame")
    for i in frames:
        if right:
            left, right_image, depth_left = renderer.render_stereo(poses[i])
            write_image(out / "image_3" / f"{i:06d}.png", right_image)
        else:
            views, depths = renderer.render(poses[i][None])
            left, depth_left = views[0], depths[0]
        write_image(out / "image_2" / f"{i:06d}.png", left)
        if depth:
            write_depth_png(out / "depth" / f"{i:06d}.png", depth_left)
    write_calib(out / "calib.txt", _projections(camera, renderer.baseline_m))
    write_times(out / "times.txt", np.arange(len(poses)) * FRAME_PERIOD_S)
    origin = poses[0]
    # the exact inverse (not the transpose): KITTI's rotations are orthonormal to 1e-7 only
    write_kitti_poses(out / "poses.txt", np.linalg.inv(origin)[None] @ poses)
    write_kitti_poses(out / "world_from_origin.txt", origin[None])
    info = dict(meta or {})
    info.update(
        route=route.name,
        source=route.source,
        source_frames=[int(route.frame_indices[0]), int(route.frame_indices[-1]) + 1],
        n_frames=len(poses),
        size=[camera.width, camera.height],
        world_seed=world.seed,
        baseline_m=renderer.baseline_m,
        camera_height_m=CAMERA_HEIGHT_M,
        depth=bool(depth),
        right=bool(right),
    )
    if route.height_correction_m is not None:
        # y added to the source poses to level KITTI's height drift (see kitti_route)
        info["height_correction_m"] = dict(
            first=round(float(route.height_correction_m[0]), 4), max_abs=round(float(np.abs(route.height_correction_m).max()), 4)
        )
    (out / "sim.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    return out


def render_robots(
    world: World,
    routes: list[Route],
    out_dir: str | Path,
    camera: PinholeCamera | None = None,
    *,
    depth: bool = False,
    threads: int | None = None,
    progress: bool = False,
    meta: dict | None = None,
    right: bool = True,
) -> list[Path]:
    """One KITTI-layout sequence per route in ``out_dir/robot_K/``, plus ``out_dir/robots.json``.

    Every folder holds what :func:`render_sequence` writes; its ``world_from_origin.txt`` places
    the robot's first frame in the common world frame. ``robots.json`` lists, per robot, its id,
    folder, route name, source and frame range in the source route, with the seed and size.
    """
    camera = camera or kitti_camera()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    folders = []
    robots = []
    for k, route in enumerate(routes):
        folder = render_sequence(
            world, route, out / f"robot_{k}", camera, depth=depth, threads=threads, progress=progress,
            meta=dict(meta or {}, robot=k), right=right,
        )
        folders.append(folder)
        robots.append(
            dict(
                id=k,
                folder=folder.name,
                route=route.name,
                source=route.source,
                frames=[int(route.frame_indices[0]), int(route.frame_indices[-1]) + 1],
                n_frames=len(route),
            )
        )
    summary = dict(robots=robots, seed=world.seed, size=[camera.width, camera.height], meta=dict(meta or {}))
    (out / "robots.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return folders
