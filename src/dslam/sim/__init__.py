"""The simulator: a procedural KITTI-like city, a numba ray caster, routes, the KITTI layout writer.

Typical use::

    from dslam.sim import build_world, kitti_camera, kitti_route, render_sequence

    route = kitti_route("00.txt")                 # or grid_routes(3, 300, overlap=0.3, seed=1)
    world = build_world(route, seed=3)            # built around the *whole* route
    render_sequence(world, route.frames(0, 200), "out/00", kitti_camera(608, 160), depth=True)

See ``docs/sim.md`` for what the world contains, the camera and the files on disk.
"""
from dslam.sim.render import BASELINE_M, KITTI_00_CAMERA, Renderer, kitti_camera, render_robots, render_sequence
from dslam.sim.routes import (
    CAMERA_HEIGHT_M,
    FRAME_PERIOD_S,
    Route,
    grid_routes,
    kitti_route,
    loop_route,
    path_overlap_fractions,
    split_route,
)
from dslam.sim.world import MAX_DEPTH_M, World, build_world

__all__ = [
    "BASELINE_M",
    "CAMERA_HEIGHT_M",
    "FRAME_PERIOD_S",
    "KITTI_00_CAMERA",
    "MAX_DEPTH_M",
    "Renderer",
    "Route",
    "World",
    "build_world",
    "grid_routes",
    "kitti_camera",
    "kitti_route",
    "loop_route",
    "path_overlap_fractions",
    "render_robots",
    "render_sequence",
    "split_route",
]
