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
    assert main(["vo", "run", "--sequence", str(sequence_dir), "--out", str(out), "--model", str(model)]) == 0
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
