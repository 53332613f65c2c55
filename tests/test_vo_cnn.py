"""CNN VO: loading pose-net files, composing the trajectory, and the `dslam vo run` command."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dslam.cli import main
from dslam.data.trajectory import read_kitti_poses
from dslam.geometry import se3_from_vec6
from dslam.models import PoseNet, PoseNetConfig
from dslam.vo.cnn import SHIPPED_WEIGHTS, NoShippedWeightsError, load_pose_net, open_sequence_for, run_cnn_vo
from test_train_dataset import write_tiny_sequence

CONFIG = PoseNetConfig(height=64, width=128)
# A constant motion the doctored net predicts for every pair: forward, a little right, some yaw.
MOTION_VEC = np.array([0.1, -0.02, 0.9, 0.001, 0.03, -0.002])


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory) -> Path:
    return write_tiny_sequence(tmp_path_factory.mktemp("vo") / "seq", frames=6)


def constant_motion_net() -> PoseNet:
    """A pose net whose output is MOTION_VEC whatever the images (last layer: zero weights, bias)."""
    net = PoseNet(CONFIG)
    with torch.no_grad():
        net.head[-1].weight.zero_()
        net.head[-1].bias.copy_(torch.tensor(MOTION_VEC, dtype=torch.float32))
    return net


def save_pose_file(net: PoseNet, path: Path) -> Path:
    from dataclasses import asdict

    torch.save({"pose_net": net.state_dict(), "pose_config": asdict(net.config)}, path)
    return path


def test_trajectory_composes_the_predicted_motions(sequence_dir):
    net = constant_motion_net()
    result = run_cnn_vo(open_sequence_for(net, sequence_dir), net)
    motion = se3_from_vec6(MOTION_VEC)
    assert result.world_from_cam.shape == (6, 4, 4) and result.pair_time_ms.shape == (5,)
    assert np.array_equal(result.world_from_cam[0], np.eye(4))
    for index in range(6):
        assert np.allclose(result.world_from_cam[index], np.linalg.matrix_power(motion, index), atol=1e-5)
    batched = run_cnn_vo(open_sequence_for(net, sequence_dir), net, max_frames=4, batch_size=3)
    assert np.allclose(batched.world_from_cam, result.world_from_cam[:4], atol=1e-6)
    assert np.all(result.pair_time_ms > 0)


def test_a_sequence_at_the_wrong_size_is_refused(sequence_dir):
    from dslam.data.kitti import KittiSequence

    with pytest.raises(ValueError, match="128x64"):
        run_cnn_vo(KittiSequence.open(sequence_dir, size=(64, 32), load_right=False), constant_motion_net())


def test_loading_names_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_pose_net(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_pose_net(tmp_path / "junk.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a pose-net file"):
        load_pose_net(tmp_path / "other.pt")
    if SHIPPED_WEIGHTS.is_file():
        pytest.skip("pose-net weights are shipped: the no-weights error cannot happen")
    with pytest.raises(NoShippedWeightsError, match="dslam train vo"):
        load_pose_net(None)


def test_cli_cnn_writes_a_kitti_trajectory(sequence_dir, tmp_path, capsys):
    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    out = tmp_path / "est.txt"
    assert main(["vo", "run", "--sequence", str(sequence_dir), "--out", str(out), "--model", str(model),
                 "--no-refine", "--vo", "posenet"]) == 0
    trajectory = read_kitti_poses(out)
    assert len(trajectory) == 6
    assert np.allclose(trajectory.poses[0], np.eye(4))
    assert np.allclose(trajectory.poses[2], np.linalg.matrix_power(se3_from_vec6(MOTION_VEC), 2), atol=1e-5)
    assert "wrote" in capsys.readouterr().out


def test_cli_reports_missing_files_in_one_line(sequence_dir, tmp_path, capsys):
    code = main(["vo", "run", "--sequence", str(sequence_dir), "--out", str(tmp_path / "e.txt"),
                 "--model", str(tmp_path / "none.pt")])
    assert code == 2
    assert "pose-net file not found" in capsys.readouterr().err


def test_cli_classical_on_the_real_snippet(shared_data, tmp_path, capsys):
    snippet = shared_data / "kitti_real_stereo" / "seq06_000-050"
    if not snippet.is_dir():
        pytest.skip(f"real KITTI snippet not found at {snippet}")
    out = tmp_path / "classical.txt"
    assert main(["vo", "run", "--sequence", str(snippet), "--out", str(out), "--method", "classical",
                 "--max-frames", "12"]) == 0
    estimate = read_kitti_poses(out).poses
    truth = read_kitti_poses(snippet / "poses.txt").poses[:12]
    assert len(estimate) == 12 and np.allclose(estimate[0], np.eye(4))
    # Stereo-scaled: the travelled distance is metric (within 10 %).
    travelled = np.linalg.norm(np.diff(estimate[:, :3, 3], axis=0), axis=1).sum()
    true_travelled = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum()
    assert travelled == pytest.approx(true_travelled, rel=0.1)


def test_both_orders_fuse_a_consistent_answer_unchanged_and_cancel_an_order_blind_bias(sequence_dir):
    from dslam.geometry import se3_inverse, vec6_from_se3
    from dslam.vo.cnn import fuse_both_orders, run_runner_vo

    motion = se3_from_vec6(MOTION_VEC)
    consistent = vec6_from_se3(se3_inverse(motion))
    assert np.allclose(fuse_both_orders(MOTION_VEC, consistent), motion, atol=1e-12)
    drift = np.array([0.0, 0.0, 0.0, 0.0, 0.004, 0.0])  # a yaw bias the net adds whichever frame comes first
    biased = fuse_both_orders(MOTION_VEC + drift, consistent + drift)
    # the rotation bias cancels to first order; the translation keeps |t| * |bias| (the backward
    # answer's translation is rotated by the biased rotation when inverted)
    assert np.allclose(biased[:3, :3], motion[:3, :3], atol=1e-5)
    assert np.linalg.norm(biased[:3, 3] - motion[:3, 3]) <= np.linalg.norm(MOTION_VEC[:3]) * 0.004
    blind = fuse_both_orders(np.array([0, 0, 1.0, 0, 0, 0]), np.array([0, 0, 1.0, 0, 0, 0]))
    assert np.allclose(blind, np.eye(4))  # an order-blind forward answer averages to no motion

    net = constant_motion_net()  # order-blind: MOTION_VEC for (a, b) and for (b, a)
    fused = fuse_both_orders(MOTION_VEC, MOTION_VEC)
    result = run_cnn_vo(open_sequence_for(net, sequence_dir), net, both_orders=True, batch_size=2)
    for index in range(6):
        assert np.allclose(result.world_from_cam[index], np.linalg.matrix_power(fused, index), atol=1e-5)

    class Runner:
        input_size = (CONFIG.width, CONFIG.height)
        source = "fake"
        calls = 0

        def __call__(self, a, b):
            Runner.calls += 1
            return MOTION_VEC

    from dslam.data.kitti import KittiSequence

    sequence = KittiSequence.open(sequence_dir, size=Runner.input_size, load_right=False)
    runner_result = run_runner_vo(sequence, Runner(), both_orders=True)
    assert Runner.calls == 10 and np.allclose(runner_result.world_from_cam, result.world_from_cam, atol=1e-5)


# --- de-rotation refinement ---------------------------------------------------------------------

def _yaw(degrees: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_euler("y", degrees, degrees=True).as_matrix()
    return motion


def test_derotated_image_is_the_view_of_a_camera_turned_in_place():
    from dslam.sim import build_world, grid_routes, kitti_camera
    from dslam.sim.render import Renderer
    from dslam.vo.cnn import derotated

    routes = grid_routes(1, 40, seed=2)
    world = build_world(routes, seed=1002)
    camera = kitti_camera(304, 80)
    world_from_a = routes[0].world_from_cam[10]
    a_from_b = _yaw(6.0)  # b: the same centre, turned 6 degrees
    views, _ = Renderer(world, camera).render(np.stack([world_from_a, world_from_a @ a_from_b]))
    image_a, image_b = views[0].astype(float), views[1]
    turned = derotated(image_b, a_from_b[:3, :3], camera).astype(float)
    inner = (slice(8, -8), slice(40, -40))  # away from the replicated border (6 deg is ~27 px here)
    before = np.abs(image_b.astype(float)[inner] - image_a[inner]).mean()
    after = np.abs(turned[inner] - image_a[inner]).mean()
    assert after < 0.25 * before, (before, after)
    assert np.array_equal(derotated(image_b, np.eye(3), camera), image_b)
    with pytest.raises(ValueError, match="304x80"):
        derotated(image_b[:, :100], np.eye(3), camera)


def test_refinement_composes_the_remainder_with_the_first_rotation():
    from dslam.sim import kitti_camera
    from dslam.vo.cnn import derotated, refine_by_derotation

    camera = kitti_camera(64, 32)
    rng = np.random.default_rng(0)
    image_a, image_b = (rng.integers(0, 255, (32, 64, 3), dtype=np.uint8) for _ in range(2))
    first = _yaw(4.0)
    first[:3, 3] = [0.1, 0.0, 1.0]
    remainder = se3_from_vec6(np.array([0.05, 0.0, 0.95, 0.0, 0.01, 0.0]))
    seen = []

    def estimate(a, b):
        seen.append(b)
        return remainder

    refined = refine_by_derotation(estimate, image_a, image_b, first, camera)
    turned = np.eye(4)
    turned[:3, :3] = first[:3, :3]
    assert np.allclose(refined, remainder @ turned)
    assert np.array_equal(seen[0], derotated(image_b, first[:3, :3], camera))
    twice = refine_by_derotation(estimate, image_a, image_b, first, camera, iterations=2)
    again = np.eye(4)
    again[:3, :3] = refined[:3, :3]
    assert np.allclose(twice, remainder @ again)
    with pytest.raises(ValueError, match="iterations"):
        refine_by_derotation(estimate, image_a, image_b, first, camera, iterations=0)


class _TurningRunner:
    """A pose runner that answers a 3-degree turn and 1 m forward for every pair, raw or de-rotated."""

    source = "test runner"
    precision = "fp32"

    def __init__(self, size):
        self.input_size = size
        self.calls = 0

    def __call__(self, image_a, image_b):
        from dslam.geometry import vec6_from_se3

        self.calls += 1
        turn = _yaw(3.0)
        turn[:3, 3] = [0.0, 0.0, 1.0]
        return vec6_from_se3(turn)


def test_runner_vo_refines_only_pairs_that_turn_more_than_the_threshold(sequence_dir):
    from dslam.data.kitti import KittiSequence
    from dslam.vo.cnn import run_runner_vo

    sequence = KittiSequence.open(sequence_dir, size=(128, 64), load_right=False)
    plain = run_runner_vo(sequence, _TurningRunner((128, 64)))
    assert not plain.refined.any()
    runner = _TurningRunner((128, 64))
    refined = run_runner_vo(sequence, runner, refine_above_deg=2.0)
    assert refined.refined.all() and runner.calls == 2 * 5
    # the remainder (the runner answers the same 3-degree turn) is composed with the first rotation: 6 deg a pair
    from dslam.vo.cnn import rotation_angle_deg

    assert all(abs(rotation_angle_deg(m) - 6.0) < 1e-6 for m in refined.cam_t_from_cam_t1)
    above = run_runner_vo(sequence, _TurningRunner((128, 64)), refine_above_deg=5.0)
    assert not above.refined.any()
    with pytest.raises(ValueError, match="refine_above_deg"):
        run_runner_vo(sequence, _TurningRunner((128, 64)), refine_above_deg=-1.0)


def test_cli_refinement_options(sequence_dir, tmp_path, capsys):
    import json

    model = save_pose_file(constant_motion_net(), tmp_path / "posenet.pt")
    out = tmp_path / "est.txt"
    args = ["vo", "run", "--sequence", str(sequence_dir), "--out", str(out), "--model", str(model), "--json",
            "--vo", "posenet"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    # MOTION_VEC turns about 1.7 degrees: above the pose net alone's default 0.5-degree threshold,
    # every pair is refined
    assert report["refine_above_deg"] == 0.5 and report["refined_pairs"] == 5
    assert main(args + ["--no-refine"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["refine_above_deg"] is None and report["refined_pairs"] == 0
    assert main(args + ["--refine-rotation", "3"]) == 0
    assert json.loads(capsys.readouterr().out)["refined_pairs"] == 0
    assert main(args + ["--refine-rotation", "3", "--no-refine"]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_refining_wraps_an_estimator_above_its_threshold_only():
    from dslam.sim import kitti_camera
    from dslam.vo.cnn import refining, rotation_angle_deg

    camera = kitti_camera(64, 32)
    image = np.zeros((32, 64, 3), dtype=np.uint8)
    calls = []

    def estimate(a, b):
        calls.append(1)
        return _yaw(2.0)

    assert rotation_angle_deg(refining(estimate, camera, 3.0)(image, image)) == pytest.approx(2.0) and len(calls) == 1
    assert rotation_angle_deg(refining(estimate, camera, 1.0)(image, image)) == pytest.approx(4.0) and len(calls) == 3
    with pytest.raises(ValueError, match="refine_above_deg"):
        refining(estimate, camera, float("nan"))


def test_batched_refinement_matches_one_pair_at_a_time(sequence_dir):
    torch.manual_seed(3)
    net = PoseNet(CONFIG)  # random weights: its answers depend on the images, so a wrong frame would show
    single = run_cnn_vo(open_sequence_for(net, sequence_dir), net, refine_above_deg=0.0)
    batched = run_cnn_vo(open_sequence_for(net, sequence_dir), net, refine_above_deg=0.0, batch_size=3)
    first = run_cnn_vo(open_sequence_for(net, sequence_dir), net)
    assert single.refined.all() and batched.refined.all()
    assert np.allclose(batched.world_from_cam, single.world_from_cam, atol=1e-5)
    assert not np.allclose(single.world_from_cam, first.world_from_cam, atol=1e-7)  # refinement did act
