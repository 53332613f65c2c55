"""`dslam slam`: one camera's SLAM on a rendered drive round a block, its inputs checked, its code frames."""
import json

import numpy as np
import pytest

from dslam.cli import main
from dslam.comm.policy import CodeGateConfig
from dslam.data.trajectory import read_kitti_poses
from dslam.geometry import se3_from_vec6
from dslam.slam import gated_code_frames, pipeline_code_frames
from dslam.vo.cnn import SHIPPED_WEIGHTS

SIZE = (608, 160)  # the networks' input: no resizing between the renderer and the nets


@pytest.fixture(scope="module")
def loop_drive(tmp_path_factory):
    """180 frames round a 40 m x 30 m block at 8 m/s: frames 131-179 drive frames 0-48 again."""
    from dslam.sim import build_world, kitti_camera, loop_route, render_sequence

    route = loop_route(180)
    world = build_world(route, seed=1717)
    return render_sequence(world, route, tmp_path_factory.mktemp("loop") / "seq", kitti_camera(*SIZE), threads=1,
                           right=False)


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="no shipped pose-net weights")
def test_slam_closes_the_loop_round_the_block_and_beats_the_raw_vo(loop_drive, tmp_path, capsys):
    out = tmp_path / "slam"
    assert main(["slam", "--sequence", str(loop_drive), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 180 and report["keyframes"] >= 10 and report["bridged"] == []
    assert 0 < report["codes"] <= report["codes_made"] == 30  # every 6th frame, then the gate
    assert report["loops_verified"] >= 1 and report["false_loops_accepted"] == 0
    assert report["pose_graph_optimised"] is True
    assert report["ate_slam_m"] < report["ate_raw_m"]
    assert report["loop_segments_total"] == 1 and report["loop_segments_closed"] == 1.0
    assert report["ate_pooled_single_m"] == pytest.approx(report["ate_raw_m"])
    raw, slam = (read_kitti_poses(out / name).poses for name in ("vo.txt", "slam.txt"))
    assert len(raw) == len(slam) == 180 and not np.allclose(raw[-1], slam[-1])
    loops = json.loads((out / "loops.json").read_text())["loops"]
    verified = [loop for loop in loops if loop["status"] == "verified"]
    assert len(verified) == report["loops_verified"]
    assert all(loop["truth"]["true_distance_m"] < 10.0 and loop["frame_a"] - loop["frame_b"] > 100 for loop in verified)
    written = json.loads((out / "slam.json").read_text())
    assert written["loop_segments"]["stretches"][0]["closed"] is True and (out / "slam.png").is_file()


def test_max_frames_runs_a_prefix_and_bad_inputs_name_their_path(loop_drive, tmp_path, capsys):
    import shutil

    out = tmp_path / "short"
    assert main(["slam", "--sequence", str(loop_drive), "--out", str(out), "--max-frames", "12"]) == 0
    text = capsys.readouterr().out
    assert "SLAM over 12 frames" in text and "false loops accepted: 0" in text
    report = json.loads((out / "slam.json").read_text())
    assert report["frames"] == 12 and report["candidates"] == 0 and report["kitti_raw"] is None  # under 100 m
    assert report["ate_slam_m"] == report["ate_raw_m"] and report["pose_graph_optimised"] is False

    missing = tmp_path / "nowhere"
    assert main(["slam", "--sequence", str(missing), "--out", str(tmp_path / "o1")]) == 2
    assert str(missing) in capsys.readouterr().err
    broken = tmp_path / "no_calib"
    shutil.copytree(loop_drive, broken)
    (broken / "calib.txt").unlink()
    assert main(["slam", "--sequence", str(broken), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "calib.txt" in err and str(broken) in err
    empty = tmp_path / "no_images"
    empty.mkdir()
    shutil.copy(loop_drive / "calib.txt", empty / "calib.txt")
    (empty / "image_2").mkdir()
    assert main(["slam", "--sequence", str(empty), "--out", str(tmp_path / "o3")]) == 2
    err = capsys.readouterr().err
    assert "no PNG images" in err and str(empty / "image_2") in err
    assert main(["slam", "--sequence", str(loop_drive), "--out", str(tmp_path / "o4"), "--max-frames", "1"]) == 2
    assert "--max-frames" in capsys.readouterr().err
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_the_pipeline_describes_every_nth_processed_frame():
    assert pipeline_code_frames(10, 3) == [0, 3, 6, 9]
    assert pipeline_code_frames(10, 3, skip={3}) == [0, 6, 9]  # phase-locked to the frame index
    assert pipeline_code_frames(10, 3, skip={3, 6}) == [0, 8, 9]  # never 2 N processed frames without one
    assert pipeline_code_frames(4, 1) == [0, 1, 2, 3]


def test_the_robots_gate_keeps_codes_two_metres_or_ten_degrees_apart():
    step = se3_from_vec6(np.array([0.0, 0.0, 0.9, 0.0, 0.0, 0.0]))  # 0.9 m straight ahead a frame
    straight = np.stack([np.linalg.matrix_power(step, k) for k in range(10)])
    gate = CodeGateConfig(2.0, 10.0)
    assert gated_code_frames(straight, list(range(10)), gate) == ([0, 3, 6, 9], 6)
    assert gated_code_frames(straight, [0, 2, 4, 6, 8], gate) == ([0, 4, 8], 2)
    turn = se3_from_vec6(np.array([0.0, 0.0, 0.0, 0.0, np.radians(4.0), 0.0]))  # turning on the spot
    spinning = np.stack([np.linalg.matrix_power(turn, k) for k in range(8)])
    assert gated_code_frames(spinning, list(range(8)), gate)[0] == [0, 3, 6]
    assert gated_code_frames(straight, list(range(10)), CodeGateConfig(0.0, 0.0))[0] == list(range(10))


def test_slam_and_agent_default_to_the_robots_gate():
    from dslam.cli import build_parser

    gate = CodeGateConfig()
    for command in (["slam", "--sequence", "s", "--out", "o"], ["agent", "--robot", "r0", "--sequence", "s"]):
        args = build_parser().parse_args(command)
        assert (args.code_distance, args.code_rotation) == (gate.min_distance_m, gate.min_rotation_deg), command


@pytest.mark.skipif(not SHIPPED_WEIGHTS.is_file(), reason="no shipped pose-net weights")
def test_code_distance_and_rotation_choose_the_gate(loop_drive, tmp_path, capsys):
    every = ["--max-frames", "12", "--code-period", "1", "--json"]
    assert main(["slam", "--sequence", str(loop_drive), "--out", str(tmp_path / "all"), *every,
                 "--code-distance", "0", "--code-rotation", "0"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["codes_made"] == report["codes"] == 12 and report["codes_skipped"] == 0
    assert report["code_gate"] == {"min_distance_m": 0.0, "min_rotation_deg": 0.0}

    out = tmp_path / "far"
    assert main(["slam", "--sequence", str(loop_drive), "--out", str(out), *every,
                 "--code-distance", "3.5", "--code-rotation", "90"]) == 0
    report = json.loads(capsys.readouterr().out)
    vo = read_kitti_poses(out / "vo.txt").poses
    sent, skipped = gated_code_frames(vo, list(range(12)), CodeGateConfig(3.5, 90.0))
    assert 1 < report["codes"] == len(sent) < 12 and report["codes_skipped"] == skipped
    # the codes the gate let through are written for an offline replay of the back end (dslam merge)
    np.testing.assert_array_equal(np.load(out / "codes.frames.npy"), sent)
    assert np.load(out / "codes.npy").shape[0] == len(sent)
    assert json.loads((out / "slam.json").read_text())["code_gate"] == {"min_distance_m": 3.5, "min_rotation_deg": 90.0}

    assert main(["slam", "--sequence", str(loop_drive), "--out", str(tmp_path / "bad"), *every,
                 "--code-distance", "-1"]) == 2
    assert "CodeGateConfig.min_distance_m" in capsys.readouterr().err
