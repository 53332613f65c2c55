"""Keyframe-based direct VO (dslam.vo.keyframe): tracking, keyframe choice, bad frames bridged."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from dslam.data.kitti import KittiSequence
from dslam.geometry import se3_from_vec6, se3_inverse, vec6_from_se3
from dslam.vo.direct import DirectConfig, align, align_to, reference
from dslam.vo.keyframe import (FrameStatus, KeyframeConfig, KeyframeTracker, image_problem,
                               run_keyframe_vo)

SIZE = (416, 128)


def _key(image: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 40-frame street-grid drive rendered at 416x128 with true depth, in KITTI layout."""
    from dslam.sim import build_world, grid_routes, kitti_camera
    from dslam.sim.render import render_sequence

    routes = grid_routes(1, 40, seed=5)
    world = build_world(routes, seed=1005)
    folder = render_sequence(world, routes[0], tmp_path_factory.mktemp("drive") / "seq", kitti_camera(*SIZE),
                             depth=True, threads=1)
    sequence = KittiSequence.open(folder, load_right=False)
    with_depth = KittiSequence.open(folder, load_right=False, load_depth=True)
    depths = {}
    for index in range(len(sequence)):
        frame = with_depth.frame(index)
        depths[_key(frame.left)] = np.where(frame.depth_m > 0, frame.depth_m, 1000.0).astype(np.float32)
    return folder, sequence, depths


def _true_depth(depths):
    calls = []

    def depth(image):
        calls.append(_key(image))
        return depths[_key(image)]

    return depth, calls


def _biased_net(sequence, scale=0.85, yaw_rad=0.004):
    """A poor pose net: the true motion between two frames, too short by 15 % and turned by 0.23 deg."""
    by_key = {_key(sequence.frame(i).left): sequence.poses[i] for i in range(len(sequence))}

    def estimate(image_a, image_b):
        truth = se3_inverse(by_key[_key(image_a)]) @ by_key[_key(image_b)]
        vec = vec6_from_se3(truth)
        vec[:3] *= scale
        vec[4] += yaw_rad
        return se3_from_vec6(vec)

    return estimate


def _drift(poses, truth):
    """Final position error (m) and the path length (m)."""
    relative = se3_inverse(truth[0]) @ truth[-1]
    estimated = se3_inverse(poses[0]) @ poses[-1]
    length = float(np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)))
    return float(np.linalg.norm(relative[:3, 3] - estimated[:3, 3])), length


def test_reference_then_align_to_is_align(drive):
    _, sequence, depths = drive
    a, b = sequence.frame(3).left, sequence.frame(4).left
    depth = depths[_key(a)]
    start = se3_inverse(sequence.poses[3]) @ sequence.poses[4]
    start[2, 3] += 0.2
    one = align(a, b, depth, sequence.camera, start)
    two = align_to(reference(a, depth, sequence.camera), b, start)
    assert one.accepted and two.accepted
    np.testing.assert_allclose(one.a_from_b, two.a_from_b)
    with pytest.raises(ValueError, match="reference"):
        align_to(reference(a, depth, sequence.camera), b[:, :200], start)


def test_keyframe_tracking_removes_a_poor_nets_drift(drive):
    _, sequence, depths = drive
    depth, calls = _true_depth(depths)
    estimate = _biased_net(sequence)
    tracker = KeyframeTracker(sequence.camera, depth)
    result = run_keyframe_vo(sequence, estimate, tracker)
    truth = sequence.poses
    error_m, length_m = _drift(result.world_from_cam, truth)
    # the net alone: 15 % short
    net_poses = [np.eye(4)]
    for index in range(1, len(sequence)):
        net_poses.append(net_poses[-1] @ estimate(sequence.frame(index - 1).left, sequence.frame(index).left))
    net_error_m, _ = _drift(np.stack(net_poses), truth)
    assert net_error_m > 0.1 * length_m
    assert error_m < 0.01 * length_m, (error_m, length_m)
    # the depth net ran on the keyframes only, and there were fewer keyframes than frames
    assert len(calls) == int(result.keyframe.sum()) == len(tracker.keyframes)
    assert result.keyframe[0] and 2 <= result.keyframe.sum() < 0.6 * len(sequence)  # the drive turns a corner
    assert result.status[0] == FrameStatus.FIRST and result.status.count(FrameStatus.TRACKED) == len(sequence) - 1
    assert not result.bridged
    assert result.time_ms.shape == (len(sequence),)
    # the depth net's time spread evenly over the frames: the same total, every frame its share
    amortised = result.amortised_time_ms
    assert amortised.sum() == pytest.approx(result.time_ms.sum())
    np.testing.assert_allclose(amortised - result.pose_time_ms - result.align_time_ms,
                               result.depth_time_ms.sum() / len(sequence))


def test_a_net_metres_off_is_overruled_when_images_and_velocity_agree(drive):
    """In sharp turns the pose net's translation can be metres off for a few frames in a row; an
    alignment that leaves the net's answer but lands near the constant-velocity motion of two
    tracked frames is kept (only the net's answer bounded it before: those frames fell back to it)."""
    _, sequence, depths = drive
    depth, _ = _true_depth(depths)
    good = _biased_net(sequence, scale=1.0, yaw_rad=0.0)
    frame_of = {_key(sequence.frame(i).left): i for i in range(len(sequence))}
    wrong = set(range(8, 12))  # a straight stretch of the drive

    def estimate(image_a, image_b):
        motion = good(image_a, image_b)
        if frame_of[_key(image_b)] in wrong:
            motion = motion.copy()
            motion[0, 3] += 2.6  # 2.6 m sideways: more than max_net_change_m
        return motion

    result = run_keyframe_vo(sequence, estimate, KeyframeTracker(sequence.camera, depth))
    truth = sequence.poses
    steps_true = se3_inverse(truth[:-1]) @ truth[1:]
    steps = se3_inverse(result.world_from_cam[:-1]) @ result.world_from_cam[1:]
    step_error = np.linalg.norm(steps[:, :3, 3] - steps_true[:, :3, 3], axis=1)
    assert all(result.status[i] == FrameStatus.TRACKED for i in wrong), [result.status[i] for i in sorted(wrong)]
    assert step_error[7:11].max() < 0.1, step_error[7:11]
    # without the constant velocity (the frame before was not tracked) the bound still holds:
    # a net whose answers are all off is not overruled on the first frames
    off = run_keyframe_vo(sequence, lambda a, b: good(a, b) @ se3_from_vec6(np.array([2.6, 0, 0, 0, 0, 0.0])),
                          KeyframeTracker(sequence.camera, depth))
    assert off.status[1] == FrameStatus.POSE_NET


def test_keyframes_follow_the_distance_rule(drive):
    _, sequence, depths = drive
    depth, _ = _true_depth(depths)
    estimate = _biased_net(sequence, scale=1.0, yaw_rad=0.0)
    sparse = run_keyframe_vo(sequence, estimate, KeyframeTracker(sequence.camera, depth, KeyframeConfig(
        max_distance_m=100.0, max_rotation_deg=90.0, min_overlap=0.0, max_frames=1000)))
    dense = run_keyframe_vo(sequence, estimate, KeyframeTracker(sequence.camera, depth, KeyframeConfig(
        max_distance_m=1.5, max_rotation_deg=90.0, min_overlap=0.0, max_frames=1000)))
    assert dense.keyframe.sum() > sparse.keyframe.sum()
    # consecutive keyframes of the dense run are about 1.5 m apart (a frame moves about 1 m)
    centres = sequence.poses[dense.keyframe][:, :3, 3]
    gaps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.all(gaps[:-1] < 1.5 + 1.2), gaps


def test_bad_frames_are_bridged_and_the_rest_is_kept(drive, tmp_path):
    import shutil

    folder, sequence, depths = drive
    copy = tmp_path / "seq"
    shutil.copytree(folder, copy)
    files = sorted((copy / "image_2").glob("*.png"))
    files[10].write_bytes(files[10].read_bytes()[:200])          # truncated
    files[11].write_bytes(b"not a png at all")                   # corrupt
    from dslam.data.images import write_image

    write_image(files[25], np.zeros((SIZE[1], SIZE[0], 3), np.uint8))      # black
    write_image(files[26], np.full((SIZE[1], SIZE[0], 3), 255, np.uint8))  # saturated
    broken = KittiSequence.open(copy, load_right=False)
    depth, _ = _true_depth(depths)
    estimate = _biased_net(sequence)
    result = run_keyframe_vo(broken, estimate, KeyframeTracker(sequence.camera, depth))
    bridged = dict(result.bridged)
    assert sorted(bridged) == [10, 11, 25, 26]
    assert "unreadable" in bridged[10] and "unreadable" in bridged[11] and str(files[11].name) in bridged[11]
    assert bridged[25].startswith("black") and bridged[26].startswith("saturated")
    assert [result.status[i] for i in (10, 11, 25, 26)] == [FrameStatus.BRIDGED] * 4
    good = [i for i in range(len(sequence)) if i not in bridged]
    # the frames around the gaps and the end are tracked as before: within 1 % of the path
    error_m, length_m = _drift(result.world_from_cam[good], sequence.poses[good])
    assert error_m < 0.01 * length_m, (error_m, length_m)
    # a bridged frame continues the last motion: between its neighbours
    gap = np.linalg.norm(result.world_from_cam[10, :3, 3] - sequence.poses[10, :3, 3])
    assert gap < 0.5


def test_tracker_checks_its_inputs(drive):
    _, sequence, depths = drive
    depth, _ = _true_depth(depths)
    tracker = KeyframeTracker(sequence.camera, depth)
    with pytest.raises(ValueError, match="416x128"):
        tracker.track(np.zeros((10, 10, 3), np.uint8), None)
    first = tracker.track(sequence.frame(0).left, None)
    assert first.keyframe and first.status == FrameStatus.FIRST
    nan = np.full((4, 4), np.nan)
    assert tracker.track(sequence.frame(1).left, nan).status == FrameStatus.BRIDGED
    for bad in (dict(max_distance_m=0), dict(min_overlap=1.0), dict(max_frames=0), dict(min_contrast=-1)):
        with pytest.raises(ValueError, match="KeyframeConfig"):
            KeyframeConfig(**bad)


def test_image_problem_names_black_saturated_and_textured_images():
    assert image_problem(np.zeros((64, 64, 3), np.uint8), 0.02).startswith("black")
    assert image_problem(np.full((64, 64), 250, np.uint8), 0.02).startswith("saturated")
    noise = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    assert image_problem(noise, 0.02) is None


def test_the_keyframe_vo_refines_fewer_turning_answers_than_the_pose_net_alone():
    from dslam.vo import DEFAULT_REFINE_ABOVE_DEG, POSENET_REFINE_ABOVE_DEG, default_refine_above_deg

    assert default_refine_above_deg() == default_refine_above_deg("keyframe") == DEFAULT_REFINE_ABOVE_DEG == 1.5
    assert default_refine_above_deg("posenet") == POSENET_REFINE_ABOVE_DEG == 0.5
    with pytest.raises(ValueError, match="vo"):
        default_refine_above_deg("orb")


def _path_scale(poses, truth):
    """Estimated over true path length."""
    estimated = np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))
    true = np.sum(np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1))
    return float(estimated / true)


def test_the_road_plane_gives_the_camera_height_in_the_units_of_the_motion(drive):
    from dslam.sim import CAMERA_HEIGHT_M
    from dslam.vo.direct import pyramid
    from dslam.vo.ground import GroundConfig, fit_road_plane

    _, sequence, _ = drive
    heights, shrunk = [], []
    for index in range(0, len(sequence) - 3, 3):
        a = pyramid(sequence.frame(index).left, DirectConfig())
        b = pyramid(sequence.frame(index + 3).left, DirectConfig())
        b_from_a = se3_inverse(sequence.poses[index + 3]) @ sequence.poses[index]
        if np.linalg.norm(b_from_a[:3, 3]) < 1.0:
            continue
        fit = fit_road_plane(a.planes, b.planes, sequence.camera, b_from_a, start_height=1.3)
        if fit is None or fit.tilt_deg > GroundConfig().max_tilt_deg or fit.error > GroundConfig().max_error:
            continue  # what GroundScale refuses: a road bending away, or not road (the drive turns a corner)
        heights.append(fit.height)
        short = b_from_a.copy()
        short[:3, 3] *= 0.8  # a VO 20 % short sees the camera 20 % lower
        shrunk.append(fit_road_plane(a.planes, b.planes, sequence.camera, short, start_height=1.3).height)
    assert len(heights) >= 5
    assert np.median(heights) == pytest.approx(CAMERA_HEIGHT_M, rel=0.03)
    np.testing.assert_allclose(np.array(shrunk) / np.array(heights), 0.8, rtol=0.02)


def test_a_depth_net_10_percent_short_is_made_metric_by_the_road(drive):
    from dslam.vo.ground import GroundConfig

    _, sequence, depths = drive
    depth, _ = _true_depth(depths)

    def short_depth(image):
        return depth(image) * np.float32(0.9)

    estimate = _biased_net(sequence, scale=1.0, yaw_rad=0.0)
    plain = run_keyframe_vo(sequence, estimate, KeyframeTracker(sequence.camera, short_depth))
    ground = GroundConfig(min_samples=3)
    tracker = KeyframeTracker(sequence.camera, short_depth, KeyframeConfig(max_distance_m=2.0, ground=ground))
    scaled = run_keyframe_vo(sequence, estimate, tracker)
    truth = sequence.poses
    assert _path_scale(plain.world_from_cam, truth) == pytest.approx(0.9, abs=0.02)
    assert scaled.ground["samples"] >= 3 and scaled.ground["factor"] == pytest.approx(1 / 0.9, rel=0.03)
    # once the factor is in use the VO is metric: the second half of the drive within 3 %
    half = len(truth) // 2
    assert _path_scale(scaled.world_from_cam[half:], truth[half:]) == pytest.approx(1.0, abs=0.03)
    assert scaled.scale_factor[0] == 1.0 and scaled.scale_factor[-1] == pytest.approx(scaled.ground["factor"])
    assert plain.ground is None and np.all(plain.scale_factor == 1.0)
