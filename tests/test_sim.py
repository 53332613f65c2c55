"""The simulator: determinism, stereo/depth consistency, ground following, free roads, layout, CLI."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dslam.cli import main
from dslam.data.kitti import KittiSequence, read_calib, read_depth_png, read_image, read_times
from dslam.data.trajectory import read_kitti_poses
from dslam.geometry import relative_se3, se3_inverse
from dslam.sim import (
    CAMERA_HEIGHT_M,
    Renderer,
    build_world,
    grid_routes,
    kitti_camera,
    kitti_route,
    loop_route,
    path_overlap_fractions,
    render_robots,
    render_sequence,
    split_route,
)


@pytest.fixture(scope="module")
def grid_city():
    routes = grid_routes(2, 120, overlap=0.5, seed=1)
    return routes, build_world(routes, seed=1)


@pytest.fixture(scope="module")
def kitti07(shared_data):
    route = kitti_route(shared_data / "kitti_odometry_poses" / "07.txt")
    return route, build_world(route, seed=3)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_images(grid_city, tmp_path):
    routes, world = grid_city
    again = build_world(grid_routes(2, 120, overlap=0.5, seed=1), seed=1)
    np.testing.assert_array_equal(world.prims, again.prims)
    camera = kitti_camera(96, 32)
    a = render_sequence(world, routes[0].frames(10, 13), tmp_path / "a", camera, depth=True, meta={"seed": 1})
    b = render_sequence(again, routes[0].frames(10, 13), tmp_path / "b", camera, depth=True, meta={"seed": 1})
    files_a, files_b = _files(a), _files(b)
    assert len(files_a) == 3 * 3 + 5 and files_a == files_b
    other = build_world(routes, seed=2)
    left_other, _, _ = Renderer(other, camera).render_stereo(routes[0].world_from_cam[10])
    assert not np.array_equal(left_other, read_image(a / "image_2" / "000000.png"))


def test_render_does_not_depend_on_threads(grid_city):
    routes, world = grid_city
    camera = kitti_camera(64, 24)
    one = Renderer(world, camera, threads=1).render_stereo(routes[1].world_from_cam[5])
    two = Renderer(world, camera, threads=2).render_stereo(routes[1].world_from_cam[5])
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)


def test_right_image_warped_with_true_depth_matches_left(grid_city):
    routes, world = grid_city
    camera = kitti_camera(320, 96)
    renderer = Renderer(world, camera)
    pose = routes[0].world_from_cam[30]
    rgb, depth = renderer.render(np.stack([pose, pose @ renderer.right_from_left]))
    left, right = rgb[0].astype(np.float32), rgb[1].astype(np.float32)
    # a left pixel at z-depth d appears in the right image fx * B / d pixels further left (sky: d = inf)
    disparity = np.where(depth[0] > 0, camera.fx * renderer.baseline_m / np.maximum(depth[0], 1e-6), 0.0)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32)
    map_u = (u - disparity).astype(np.float32)
    warped = cv2.remap(right, map_u, v, cv2.INTER_LINEAR)
    warped_depth = cv2.remap(depth[1], map_u, v, cv2.INTER_NEAREST)
    visible = (map_u >= 0) & (map_u <= camera.width - 1)
    # not occluded in the right view: the right camera sees the same depth there (same z axis)
    visible &= np.abs(warped_depth - depth[0]) <= 0.05 * np.maximum(depth[0], 1.0)
    assert visible.mean() > 0.8
    l1_warped = np.abs(warped - left)[visible].mean()
    l1_unwarped = np.abs(right - left)[visible].mean()
    assert l1_unwarped > 8.0  # the images do differ
    assert l1_warped < 4.0 and l1_warped < 0.25 * l1_unwarped, (l1_warped, l1_unwarped)


def _bottom_centre_checks(world, route, frames, camera, tolerance_m):
    """Camera height over the ground under it, and the bottom-centre ray's hit lies on that ground
    (rendered without the objects, which may stand ahead where the route turns)."""
    bare = dataclasses.replace(
        world, cell_prims=np.zeros(0, np.int64), cell_prim_start=np.zeros_like(world.cell_prim_start)
    )
    renderer = Renderer(bare, camera)
    for i in frames:
        pose = route.world_from_cam[i]
        x, y, z = pose[:3, 3]
        assert world.ground_y(x, z) - y == pytest.approx(CAMERA_HEIGHT_M, abs=tolerance_m), i
        _, _, depth = renderer.render_stereo(pose)
        row, col = camera.height - 1, camera.width // 2
        d = depth[row, col]
        assert d > 0
        ray = np.array([(col - camera.cx) / camera.fx, (row - camera.cy) / camera.fy, 1.0])
        hit = pose[:3, :3] @ (d * ray) + pose[:3, 3]
        assert hit[1] == pytest.approx(float(world.ground_y(hit[0], hit[2])), abs=0.02), i


def test_camera_rides_1_65_m_above_the_ground_on_grid_routes(grid_city):
    routes, world = grid_city
    for route in routes:
        heights = world.ground_y(route.positions_xyz[:, 0], route.positions_xyz[:, 2]) - route.positions_xyz[:, 1]
        np.testing.assert_allclose(heights, CAMERA_HEIGHT_M, atol=0.05)
    _bottom_centre_checks(world, routes[0], [0, 60, 119], kitti_camera(64, 24), 0.05)


@pytest.mark.parametrize("sequence", ["07", "08"])
def test_camera_rides_1_65_m_above_the_ground_on_kitti_routes(shared_data, sequence):
    route = kitti_route(shared_data / "kitti_odometry_poses" / f"{sequence}.txt")
    assert np.ptp(route.positions_xyz[:, 1]) > 3.5  # the route is hilly
    world = build_world(route, seed=0)
    pos = route.positions_xyz
    heights = world.ground_y(pos[:, 0], pos[:, 2]) - pos[:, 1]
    error = np.abs(heights - CAMERA_HEIGHT_M)
    # 08's ground truth climbs 12 m in its first 25 m (an artefact of KITTI's INS start-up), and
    # the route ends near its start: there the ground lags the camera by up to 0.9 m; elsewhere
    # it holds to centimetres
    assert np.percentile(error, 95) < 0.1 and np.percentile(error, 98) < 0.35 and error.max() < 1.0
    _bottom_centre_checks(world, route, np.linspace(100, len(route) - 100, 5).astype(int), kitti_camera(64, 24), 0.3)


def test_objects_keep_clear_of_the_route(kitti07):
    route, world = kitti07
    from scipy.spatial import cKDTree

    prims = world.prims
    tree = cKDTree(route.positions_xyz[:, [0, 2]])
    dist, _ = tree.query(prims[:, [1, 3]])  # centres (x, z)
    # every footprint keeps a clearance; centres are further still (half extents)
    assert world.counts["buildings"] > 20 and world.counts["trees"] > 20 and world.counts["cars"] > 20
    assert dist.min() > 1.8


def test_road_ahead_is_free_on_straight_stretches(kitti07):
    route, world = kitti07
    camera = kitti_camera(64, 24)
    renderer = Renderer(world, camera)
    checked = 0
    for i in range(0, len(route) - 30, 37):
        ahead = route.world_from_cam[i : i + 30]
        yaw = np.arctan2(ahead[:, 0, 2], ahead[:, 2, 2])
        travelled = np.linalg.norm(ahead[-1, :3, 3] - ahead[0, :3, 3])
        if np.ptp(np.unwrap(yaw)) > np.radians(5) or travelled < 10.0:
            continue
        _, _, depth = renderer.render_stereo(route.world_from_cam[i])
        centre = depth[int(round(camera.cy)), camera.width // 2]
        assert centre == 0.0 or centre > 10.0, (i, centre)
        checked += 1
    assert checked >= 5


def test_textures_have_gradients_everywhere(grid_city):
    routes, world = grid_city
    left, _, depth = Renderer(world, kitti_camera(320, 96)).render_stereo(routes[0].world_from_cam[50])
    gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    road = grad[-20:, 100:220]  # the road just ahead: noise, not a flat colour
    assert np.mean(road > 2.0) > 0.5
    assert (depth > 0).mean() > 0.6 and (depth == 0).any()  # mostly surfaces, some sky


def test_kitti_layout_is_complete_and_poses_rebased(kitti07, tmp_path):
    route, world = kitti07
    camera = kitti_camera(64, 24)
    part = route.frames(200, 203)
    out = render_sequence(world, part, tmp_path / "seq", camera, depth=True)
    for name in ("image_2", "image_3", "depth"):
        assert sorted(p.name for p in (out / name).iterdir()) == ["000000.png", "000001.png", "000002.png"]
    calib = read_calib(out / "calib.txt")
    assert set(calib) == {"P0", "P1", "P2", "P3"}
    np.testing.assert_allclose(calib["P2"][:, :3], camera.K)
    assert calib["P1"][0, 3] == pytest.approx(-camera.fx * 0.54)
    np.testing.assert_allclose(read_times(out / "times.txt"), [0.0, 0.1, 0.2])
    poses = read_kitti_poses(out / "poses.txt").poses
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(poses[2], relative_se3(part.world_from_cam[0], part.world_from_cam[2]), atol=1e-7)
    origin = read_kitti_poses(out / "world_from_origin.txt").poses[0]
    np.testing.assert_allclose(origin @ poses[1], route.world_from_cam[201], atol=1e-6)
    _, _, depth = Renderer(world, camera).render_stereo(route.world_from_cam[202])
    stored = read_depth_png(out / "depth" / "000002.png")
    np.testing.assert_allclose(stored, np.where(depth < 255.99, depth, 0), atol=1 / 256)
    info = json.loads((out / "sim.json").read_text())
    assert info["source_frames"] == [200, 203] and info["size"] == [64, 24]
    from dslam.data.sequence import camera_height_of
    from dslam.sim import CAMERA_HEIGHT_M

    assert info["camera_height_m"] == CAMERA_HEIGHT_M == camera_height_of(out)  # the road-plane scale reads it


def test_a_monocular_render_writes_the_left_images_only(grid_city, tmp_path):
    routes, world = grid_city
    camera = kitti_camera(64, 24)
    part = routes[0].frames(20, 22)
    out = render_sequence(world, part, tmp_path / "mono", camera, right=False)
    assert not (out / "image_3").exists() and json.loads((out / "sim.json").read_text())["right"] is False
    left, _, _ = Renderer(world, camera).render_stereo(routes[0].world_from_cam[21])
    np.testing.assert_array_equal(KittiSequence.open(out, load_right=False).frame(1).left, left)


def test_a_loop_route_comes_back_to_its_start_after_one_lap():
    route = loop_route(200, block_m=(40.0, 30.0), speed_mps=8.0)
    xyz = route.positions_xyz
    speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / 0.1
    np.testing.assert_allclose(speed, 8.0, rtol=1e-3)
    yaw = np.unwrap(np.arctan2(route.world_from_cam[:, 0, 2], route.world_from_cam[:, 2, 2]))
    assert np.degrees(np.abs(np.diff(yaw)).max()) < 8.0  # arcs (6.8 deg a frame on the 6.75 m lane), no jump
    assert np.degrees(yaw[-1] - yaw[0]) > 360.0  # more than one lap, turning right round the block
    lap = int(np.argmin(np.linalg.norm(xyz[100:] - xyz[0], axis=1))) + 100
    assert np.linalg.norm(xyz[lap] - xyz[0]) < 0.5 and 100 < lap < 160
    np.testing.assert_allclose(route.world_from_cam[lap:200], route.world_from_cam[: 200 - lap], atol=0.5)
    with pytest.raises(ValueError, match="too small"):
        loop_route(100, block_m=(10.0, 30.0))


def test_grid_robots_share_the_requested_fraction_of_their_paths():
    routes = grid_routes(3, 300, overlap=0.3, seed=2)
    np.testing.assert_allclose(path_overlap_fractions(routes, radius_m=4.0), 0.3, atol=0.05)
    for route in routes:
        speed = np.linalg.norm(np.diff(route.positions_xyz, axis=0), axis=1) / 0.1
        assert 7.5 <= speed.mean() <= 12.5 and speed.max() < 14.0
        yaw_rate = np.abs(np.diff(np.unwrap(np.arctan2(route.world_from_cam[:, 0, 2], route.world_from_cam[:, 2, 2]))))
        assert np.degrees(yaw_rate.max()) < 12.0  # smooth turns, never a jump of heading
    start = routes[0].world_from_cam[0]
    np.testing.assert_allclose(start[:3, 3], 0.0, atol=1e-9)  # the world's origin: robot 0 heading +z
    assert start[2, 2] > 0.99 and abs(start[0, 0]) > 0.99
    apart = grid_routes(3, 200, overlap=0.0, seed=2)
    assert path_overlap_fractions(apart).max() < 0.05


def test_split_route_shares_frames_between_neighbours():
    poses = np.tile(np.eye(4), (100, 1, 1))
    poses[:, 2, 3] = np.arange(100.0)
    from dslam.sim import Route

    route = Route("r", poses, np.arange(100), "test")
    parts = split_route(route, 2, overlap=0.2)
    n = round(100 / (2 - 0.2))
    assert [len(p) for p in parts] == [n, 100 - (n - round(0.2 * n))]
    assert parts[1].frame_indices[0] == parts[0].frame_indices[-1] + 1 - round(0.2 * n)
    assert [len(p) for p in split_route(route, 4)] == [25, 25, 25, 25]


def test_render_robots_writes_one_folder_per_robot(grid_city, tmp_path):
    routes, world = grid_city
    short = [r.frames(0, 2) for r in routes]
    folders = render_robots(world, short, tmp_path / "out", kitti_camera(48, 16), meta={"seed": 1})
    assert [f.name for f in folders] == ["robot_0", "robot_1"]
    summary = json.loads((tmp_path / "out" / "robots.json").read_text())
    assert [r["id"] for r in summary["robots"]] == [0, 1] and summary["size"] == [48, 16]
    for route, folder in zip(short, folders):
        origin = read_kitti_poses(folder / "world_from_origin.txt").poses[0]
        np.testing.assert_allclose(origin, route.world_from_cam[0], atol=1e-7)
        np.testing.assert_allclose(se3_inverse(origin) @ route.world_from_cam[1], read_kitti_poses(folder / "poses.txt").poses[1], atol=1e-7)


def test_cli_grid(tmp_path, capsys):
    out = tmp_path / "grid"
    args = ["sim", "--route", "grid", "--robots", "2", "--frames-per-robot", "100", "--overlap", "0.5",
            "--size", "48x16", "--seed", "0", "--out", str(out), "--no-progress", "--threads", "1"]
    assert main(args) == 0
    assert (out / "robots.json").is_file() and len(list((out / "robot_1" / "image_3").iterdir())) == 100
    assert main(["sim", "--route", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "x")]) == 2
    assert "missing.txt" in capsys.readouterr().err
    assert main(["sim", "--route", "grid", "--robots", "2", "--frames-per-robot", "20", "--out", str(out)]) == 2


def test_cli_kitti_route_and_split(tmp_path, shared_data):
    kitti = tmp_path / "kitti"
    route = str(shared_data / "kitti_odometry_poses" / "07.txt")
    assert main(["sim", "--route", route, "--frames", "5:8", "--size", "48x16", "--seed", "3", "--depth",
                 "--out", str(kitti), "--no-progress"]) == 0
    assert len(read_kitti_poses(kitti / "poses.txt")) == 3 and (kitti / "depth" / "000002.png").is_file()
    split = tmp_path / "split"
    assert main(["sim", "--route", route, "--frames", "0:6", "--split", "2", "--overlap", "0.34", "--size", "48x16",
                 "--out", str(split), "--no-progress"]) == 0
    frames = [r["frames"] for r in json.loads((split / "robots.json").read_text())["robots"]]
    assert frames == [[0, 4], [3, 6]]


def test_cli_mono_writes_no_right_images(tmp_path):
    out = tmp_path / "mono"
    args = ["sim", "--route", "grid", "--robots", "2", "--frames-per-robot", "100", "--size", "48x16", "--seed", "0",
            "--mono", "--out", str(out), "--no-progress", "--threads", "1"]
    assert main(args) == 0
    for robot in ("robot_0", "robot_1"):
        assert len(list((out / robot / "image_2").iterdir())) == 100 and not (out / robot / "image_3").exists()
        assert json.loads((out / robot / "sim.json").read_text())["right"] is False
