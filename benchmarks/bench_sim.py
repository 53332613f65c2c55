"""Stereo pairs per second of the simulator's ray caster, by image size and thread count.

Usage: ``python benchmarks/bench_sim.py [--frames 12] [--json]``. Worlds: the city around KITTI 00
(when ``../shared/data`` is present) and a 3-robot street grid. Each figure renders ``--frames``
stereo pairs spread along the route after one warm-up render (numba compiles or loads its cache
then). Wall-clock time on a shared machine: other work depresses the figures.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dslam.data.reference import shared_data_dir
from dslam.sim import Renderer, build_world, grid_routes, kitti_camera, kitti_route

SIZES = ((256, 80), (416, 128), (608, 160))
THREADS = (1, 2)


def pairs_per_second(renderer: Renderer, poses: np.ndarray) -> float:
    renderer.render_stereo(poses[0])
    start = time.perf_counter()
    for pose in poses:
        renderer.render_stereo(pose)
    return len(poses) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=12, help="stereo pairs timed per figure (default 12)")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON instead of a table")
    args = parser.parse_args()

    worlds = []
    data = shared_data_dir()
    if data is not None:
        route = kitti_route(data / "kitti_odometry_poses" / "00.txt")
        worlds.append(("kitti00", build_world(route, seed=0), route.world_from_cam))
    routes = grid_routes(3, 300, overlap=0.3, seed=0)
    worlds.append(("grid3", build_world(routes, seed=0), routes[0].world_from_cam))

    results = []
    for name, world, poses in worlds:
        picks = poses[np.linspace(0, len(poses) - 1, args.frames).astype(int)]
        for width, height in SIZES:
            for threads in THREADS:
                renderer = Renderer(world, kitti_camera(width, height), threads=threads)
                rate = pairs_per_second(renderer, picks)
                results.append(dict(world=name, size=f"{width}x{height}", threads=threads, pairs_per_s=round(rate, 2)))
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print("stereo pairs/s (wall clock; the machine is shared, figures may be depressed)")
    print(f"{'world':10s} {'size':>9s} " + " ".join(f"{t} thread{'s' if t > 1 else ' '}" for t in THREADS))
    for name, _, _ in worlds:
        for width, height in SIZES:
            size = f"{width}x{height}"
            row = [r["pairs_per_s"] for r in results if r["world"] == name and r["size"] == size]
            print(f"{name:10s} {size:>9s} " + " ".join(f"{v:9.1f}" for v in row))


if __name__ == "__main__":
    main()
