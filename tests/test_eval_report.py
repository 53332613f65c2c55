"""dslam.eval.report on synthetic run files: known ATEs, a known false loop, exact traffic counts."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dslam.comm import TrafficLog
from dslam.data.images import write_image
from dslam.data.kitti import write_calib, write_times
from dslam.data.trajectory import read_kitti_poses, write_kitti_poses
from dslam.eval.report import (
    MESSAGE_KINDS,
    RobotFiles,
    RunFiles,
    check_loops,
    cieslewski_query_bytes,
    evaluate_run,
    image_message_bytes,
    merged_ate,
    run_metrics,
    save_merged_map_figure,
    save_traffic_figure,
    single_robot_ate,
    summarise_traffic,
    write_report_html,
)
from dslam.geometry import se3, se3_inverse, so3_exp

T0_S = 1_700_000_000.0  # UNIX time of the synthetic run's first message


def _poses(positions: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """(N, 4, 4) poses at ``positions`` (N, 3), all with one heading."""
    return np.stack([se3(so3_exp(np.array([0.0, yaw, 0.0])), p) for p in positions])


def _paired(points: np.ndarray) -> np.ndarray:
    """Each point twice in a row (a robot that stops at each point for two frames)."""
    return np.repeat(points, 2, axis=0)


def _with_pair_noise(poses: np.ndarray, offset_m: float) -> np.ndarray:
    """Poses moved by +offset, -offset, +offset, ... along world y: every pose is ``offset_m`` off,
    and, since each position appears twice with opposite signs, the offsets neither shift nor
    turn the best SE(3) alignment, so the ATE after alignment is exactly ``offset_m``."""
    out = poses.copy()
    out[:, 1, 3] += offset_m * np.where(np.arange(len(poses)) % 2 == 0, 1.0, -1.0)
    return out


def _l_path(n: int, start: np.ndarray, turn_at: int) -> np.ndarray:
    """``n`` points 2 m apart: ``turn_at`` along +z, then along +x, with gentle hills in y."""
    points = [np.array(start, dtype=float)]
    for k in range(1, n):
        step = np.array([0.0, 0.0, 2.0]) if k <= turn_at else np.array([2.0, 0.0, 0.0])
        points.append(points[-1] + step)
    points = np.stack(points)
    points[:, 1] = 0.3 * np.sin(0.7 * np.arange(n))
    return points


# world trajectories of three robots (20 distinct points each, two frames at each)
WORLD_A = _poses(_paired(_l_path(20, [0.0, 0.0, 0.0], 10)))
WORLD_B = _poses(_paired(_l_path(20, [1.0, 0.0, 0.0], 6)), yaw=0.2)  # 1 m beside A for its first 7 points
WORLD_C = _poses(_paired(_l_path(20, [100.0, 0.0, 0.0], 5)))
WORLD = {"r0": WORLD_A, "r1": WORLD_B, "r2": WORLD_C}
WORLD_FROM_ORIGIN = {robot: poses[0] for robot, poses in WORLD.items()}  # each robot's first frame is its origin
COMMON_FROM_WORLD = se3(so3_exp(np.array([0.1, -0.4, 0.05])), np.array([3.0, -1.0, 7.0]))


def test_single_robot_ate_is_the_known_offset():
    gt = se3_inverse(WORLD_FROM_ORIGIN["r1"]) @ WORLD_B
    est = COMMON_FROM_WORLD @ _with_pair_noise(gt, 0.4)  # any rigid frame: the alignment removes it
    assert single_robot_ate(gt, est) == pytest.approx(0.4, abs=1e-6)
    assert single_robot_ate(gt, COMMON_FROM_WORLD @ gt) == pytest.approx(0.0, abs=1e-6)
    assert single_robot_ate(gt, gt[:10]) == pytest.approx(0.0, abs=1e-9)  # a run that stopped early
    with pytest.raises(ValueError, match="only 40"):
        single_robot_ate(gt, np.concatenate([gt, gt[:2]]))


def test_merged_ate_uses_one_alignment_and_excludes_robots_that_never_joined():
    est = {"r0": COMMON_FROM_WORLD @ WORLD_A, "r1": COMMON_FROM_WORLD @ _with_pair_noise(WORLD_B, 0.6), "r2": None}
    result = merged_ate(WORLD, est)
    n_a, n_b = len(WORLD_A), len(WORLD_B)
    assert result.rmse_m == pytest.approx(np.sqrt(n_b * 0.6**2 / (n_a + n_b)), abs=1e-6)
    assert result.per_robot_rmse_m["r0"] == pytest.approx(0.0, abs=1e-6)
    assert result.per_robot_rmse_m["r1"] == pytest.approx(0.6, abs=1e-6)
    assert result.joined == ("r0", "r1") and result.excluded == ("r2",) and "r2" in result.note
    np.testing.assert_allclose(result.world_from_common, se3_inverse(COMMON_FROM_WORLD), atol=1e-6)

    # A robot placed 5 m wrong in the common frame: fine on its own, wrong in the merged map.
    shifted = se3(np.eye(3), np.array([5.0, 0.0, 0.0])) @ COMMON_FROM_WORLD @ WORLD_B
    wrong = merged_ate(WORLD, {"r0": COMMON_FROM_WORLD @ WORLD_A, "r1": shifted})
    assert wrong.rmse_m > 1.5
    assert single_robot_ate(WORLD_B, shifted) == pytest.approx(0.0, abs=1e-6)

    nobody = merged_ate(WORLD, {"r0": None, "r1": None})
    assert nobody.rmse_m is None and nobody.excluded == ("r0", "r1") and "no robot joined" in nobody.note
    with pytest.raises(ValueError, match="no ground truth"):
        merged_ate(WORLD, {"r9": WORLD_A})


def _loop(number, robot_a, frame_a, robot_b, frame_b, status, a_from_b=None):
    record = {"number": number, "robot_a": robot_a, "frame_a": frame_a, "robot_b": robot_b, "frame_b": frame_b,
              "inter_robot": robot_a != robot_b, "status": status, "reason": f"{status} (synthetic)"}
    if a_from_b is not None:
        record["verification"] = {"a_from_b": np.asarray(a_from_b).tolist()}
    return record


TRUE_A_FROM_B = se3_inverse(WORLD_A[0]) @ WORLD_B[1]  # A's frame 0 and B's frame 1: 1 m apart
ERROR = se3(np.eye(3), np.array([0.5, 0.0, 0.0]))
LOOPS = [
    _loop(0, "r0", 0, "r1", 1, "verified", TRUE_A_FROM_B @ ERROR),  # a true place, estimate 0.5 m off
    _loop(1, "r0", 38, "r1", 0, "verified", np.eye(4)),  # frames 26 m apart: a false loop, accepted
    _loop(2, "r0", 30, "r1", 30, "rejected"),
    _loop(3, "r1", 2, "r0", 3, "outlier", np.eye(4)),  # a true place (1 m) that GNC switched off
    _loop(4, "r0", 2, "r0", 3, "verified", np.eye(4)),  # intra-robot: not counted as inter-robot
]


def test_check_loops_finds_the_false_loop_and_the_pose_errors():
    summary = check_loops(LOOPS, WORLD)
    assert (summary.detected, summary.verified, summary.rejected) == (4, 2, 2)
    assert summary.false_accepted == 1 and summary.true_rejected == 1
    by_number = {c.number: c for c in summary.checks}
    assert by_number[0].true_distance_m == pytest.approx(1.0, abs=1e-9) and not by_number[0].false
    assert by_number[0].translation_error_m == pytest.approx(0.5, abs=1e-9)
    assert by_number[0].rotation_error_deg == pytest.approx(0.0, abs=1e-6)
    assert by_number[1].false and by_number[1].true_distance_m == pytest.approx(np.hypot(17.0, 20.0), abs=0.5)
    assert by_number[2].translation_error_m is None  # never verified: no estimate to score
    assert not by_number[4].inter_robot
    counts = summary.to_dict()
    assert counts["false_loops_accepted"] == 1 and counts["intra_robot_candidates"] == 1
    assert counts["intra_robot_false_loops_accepted"] == 0
    # a stricter threshold turns the 1 m loop false as well
    assert check_loops(LOOPS, WORLD, false_distance_m=0.5).false_accepted == 2
    with pytest.raises(ValueError, match="frame 99"):
        check_loops([_loop(0, "r0", 99, "r1", 0, "verified")], WORLD)


def _server_and_agent_logs() -> tuple[TrafficLog, TrafficLog, TrafficLog]:
    server, agent_a, agent_b = TrafficLog(), TrafficLog(), TrafficLog()
    server.record("sent", "ack", "r0", 35, T0_S + 0.1)
    server.record("sent", "ack", "r1", 35, T0_S + 0.2)
    server.record("sent", "map_update", "r1", 500, T0_S + 1.3)
    server.record("sent", "image_request", "r0", 33, T0_S + 1.4)
    server.record("received", "odometry", "r0", 56, T0_S + 0.1)  # the agent counts it as sent already
    for t in (0.0, 0.5, 1.2, 2.1):
        agent_a.record("sent", "odometry", "r0", 56, T0_S + t)
    agent_a.record("sent", "image_reply", "r0", 10_000, T0_S + 1.5)
    agent_a.record("received", "ack", "r0", 35, T0_S + 0.1)
    agent_b.record("sent", "place_code", "r1", 290, T0_S + 2.0)
    return server, agent_a, agent_b


def test_summarise_traffic_counts_what_was_sent_once():
    traffic = summarise_traffic(_server_and_agent_logs())
    assert list(traffic.bytes_by_kind)[: len(MESSAGE_KINDS)] == list(MESSAGE_KINDS)
    assert traffic.bytes_by_kind == {"odometry": 224, "place_code": 290, "image_request": 33, "image_reply": 10_000,
                                     "map_update": 500, "ack": 70, "heartbeat": 0, "odometry_batch": 0,
                                     "compact_odometry_batch": 0, "map_delta": 0, "map_request": 0}
    assert traffic.messages_by_kind["odometry"] == 4 and traffic.total_bytes == 11_117
    assert traffic.bytes_by_robot["r0"]["odometry"] == 224 and traffic.bytes_by_robot["r0"]["ack"] == 35
    assert traffic.bytes_by_robot["r1"] == {**dict.fromkeys(MESSAGE_KINDS, 0), "ack": 35, "map_update": 500,
                                            "place_code": 290}
    np.testing.assert_allclose(traffic.bin_start_s, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(traffic.bytes_per_bin["odometry"], [112, 56, 56])
    np.testing.assert_array_equal(traffic.bytes_per_bin["image_reply"], [0, 10_000, 0])
    assert sum(int(v.sum()) for v in traffic.bytes_per_bin.values()) == traffic.total_bytes
    assert traffic.to_dict()["mean_bytes_per_s"] == pytest.approx(11_117 / 3.0)


def test_cieslewski_query_bytes():
    assert cieslewski_query_bytes() == 9 + 2000 * 44 == 88_009
    assert cieslewski_query_bytes(word_ids=True) == 28_009
    assert cieslewski_query_bytes(500) == 22_009


def _write_scene_robot(folder: Path, robot: str, rng: np.random.Generator) -> None:
    origin_from_cam = se3_inverse(WORLD_FROM_ORIGIN[robot]) @ WORLD[robot]
    n = len(origin_from_cam)
    fx = 80.0
    left = np.array([[fx, 0.0, 76.0, 0.0], [0.0, fx, 20.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    right = left.copy()
    right[0, 3] = -fx * 0.54
    write_calib(folder / "calib.txt", {"P0": left, "P1": right, "P2": left, "P3": right})
    write_times(folder / "times.txt", np.arange(n) * 0.1)
    write_kitti_poses(folder / "poses.txt", origin_from_cam)
    write_kitti_poses(folder / "world_from_origin.txt", WORLD_FROM_ORIGIN[robot][None])
    ramp = np.linspace(0, 255, 152, dtype=np.float64)[None, :, None]
    for i in range(n):
        image = np.clip(ramp + rng.normal(0, 20, size=(40, 152, 3)), 0, 255).astype(np.uint8)
        write_image(folder / "image_2" / f"{i:06d}.png", image)


def _agent_report(robot: str, frames: int, n: int) -> dict:
    pipeline = {f"T{i}_ms": 10.0 * (i + 1) for i in range(4)} | {f"T{i}_p95_ms": 20.0 * (i + 1) for i in range(4)}
    pipeline |= {"Tf_ms": 50.0, "N": n, "N_changes": 1, "late_frames": 2, "codes": frames // n,
                 "vo_latency_median_ms": 12.0, "vo_latency_p95_ms": 30.0}
    return {"robot": robot, "frames": frames, "released": True, "images_served": 1, "pipeline": pipeline,
            "stages": {"backend": "torch", "precision": "fp32"}}


@pytest.fixture(scope="module")
def run_files(tmp_path_factory) -> RunFiles:
    root = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(5)
    server = root / "server"
    server.mkdir()
    server_log, *agent_logs = _server_and_agent_logs()
    agent_logs.append(TrafficLog())  # r2 sent nothing
    robots = []
    for k, robot in enumerate(("r0", "r1", "r2")):
        scene, agent = root / "scene" / f"robot_{k}", root / "agents" / robot
        _write_scene_robot(scene, robot, rng)
        agent.mkdir(parents=True)
        gt = se3_inverse(WORLD_FROM_ORIGIN[robot]) @ WORLD[robot]
        write_kitti_poses(agent / "odometry.txt", _with_pair_noise(gt, 0.25 * (k + 1)))
        (agent / "agent.json").write_text(json.dumps(_agent_report(robot, len(gt), n=4 + k)))
        agent_logs[k].save(agent / "traffic.json")
        robots.append(RobotFiles(robot, scene, agent))
    write_kitti_poses(server / "robot_r0_merged.txt", COMMON_FROM_WORLD @ WORLD_A)
    write_kitti_poses(server / "robot_r1_merged.txt", COMMON_FROM_WORLD @ _with_pair_noise(WORLD_B, 0.6))
    server_log.save(server / "traffic.json")  # the server's log (its 'sent' part counts; 'received' does not)
    (server / "loops.json").write_text(json.dumps(LOOPS))
    (server / "summary.json").write_text(json.dumps({"anchor": "r0", "joined": ["r0", "r1"], "codes": 30}))
    return RunFiles(tuple(robots), server)


def test_image_message_bytes_are_what_the_agent_sends(run_files):
    from dslam.agent import Agent, AgentConfig
    from dslam.comm import ImageFormat, ImageRequest, encode

    robot = run_files.robots[1]
    agent = Agent(AgentConfig(robot=robot.robot, sequence=robot.sequence))
    for image_format, quality in (("jpeg", 75), ("webp", 50)):
        fmt = ImageFormat.JPEG if image_format == "jpeg" else ImageFormat.WEBP
        request = ImageRequest(robot=robot.robot, frame=3, image_format=fmt, quality=quality)
        reply = agent._serve_image(request, "dslam/robot/r1/image")
        assert reply.image.shape == (160, 608, 3)  # served at the network size
        assert image_message_bytes(robot.sequence, robot.robot, 3, image_format, quality) == (
            len(encode(request)), len(encode(reply)))


def test_evaluate_run_on_files(run_files, tmp_path):
    # r1's final map view: three of its merged poses, one off by 3 cm (what the map deltas may leave)
    merged_r1 = read_kitti_poses(run_files.server_dir / "robot_r1_merged.txt").poses
    view = merged_r1[[0, 2, 5]].copy()
    view[1, 0, 3] += 0.03
    view_file = run_files.robots[1].agent_dir / "map_update.json"
    view_file.write_text(json.dumps({"version": 4, "frames": [0, 2, 5],
                                     "world_from_cam": view[:, :3, :].reshape(-1, 12).tolist()}))
    try:
        evaluation = evaluate_run(run_files)
    finally:
        view_file.unlink()
    metrics = run_metrics(evaluation)
    assert list(metrics["map_views"]["robots"]) == ["r1"]
    check = metrics["map_views"]["robots"]["r1"]
    assert (check["keyframes"], check["version"]) == (3, 4) and check["max_distance_m"] == pytest.approx(0.03, abs=1e-6)
    per_km = metrics["bytes_per_robot_km"]
    assert per_km["robot_km"] == pytest.approx(sum(r["path_length_m"] for r in metrics["robots"].values()) / 1e3)
    assert per_km["total"] == pytest.approx(11_117 / per_km["robot_km"])
    assert per_km["image_reply"] == pytest.approx(10_000 / per_km["robot_km"])
    for key in ("ate_merged_m", "ate_single_m", "inter_robot_loops_verified", "inter_robot_loops_rejected", "bytes",
                "N", "false_loops_accepted", "bytes_per_loop", "table1"):
        assert key in metrics, key
    assert metrics["ate_single_m"] == pytest.approx({"r0": 0.25, "r1": 0.5, "r2": 0.75}, abs=1e-6)
    n_a, n_b = len(WORLD_A), len(WORLD_B)
    assert metrics["ate_merged_m"] == pytest.approx(np.sqrt(n_b * 0.6**2 / (n_a + n_b)), abs=1e-6)
    assert metrics["merged"]["excluded"] == ["r2"] and metrics["robots"]["r2"]["joined"] is False
    assert (metrics["inter_robot_loops_verified"], metrics["inter_robot_loops_rejected"]) == (2, 2)
    assert metrics["false_loops_accepted"] == 1
    assert metrics["N"] == {"r0": 4, "r1": 5, "r2": 6}
    assert metrics["bytes"]["total"] == 11_117 and metrics["bytes"]["image_reply"] == 10_000
    steps = np.diff(_l_path(20, [0.0, 0.0, 0.0], 10), axis=0)  # pairs of frames at one point do not move
    assert metrics["robots"]["r0"]["path_length_m"] == pytest.approx(np.linalg.norm(steps, axis=1).sum())

    payload = metrics["bytes_per_loop"]
    assert [p["number"] for p in payload["per_loop"]] == [0, 1]  # the verified inter-robot loops
    first = payload["per_loop"][0]
    expected = (image_message_bytes(run_files.robots[0].sequence, "r0", 0)[1],
                image_message_bytes(run_files.robots[1].sequence, "r1", 1)[1])
    assert tuple(first["image_reply_bytes"]) == expected and first["image_request_bytes"] == [33, 33]
    assert payload["cieslewski"]["n_kp"] == 2000 and payload["cieslewski"]["orb_descriptors_bytes"] == 88_009
    assert payload["image_traffic_per_verified_loop_bytes"] == pytest.approx((10_000 + 33) / 3)  # loops 0, 1 and 4

    table = metrics["table1"]
    assert table["paper"] == {"T0_ms": 66.0, "T1_ms": 3.0, "T2_ms": 10.0, "T3_ms": 354.0, "N": 8, "fps": 20.0}
    assert table["robots"]["r1"]["T3_ms"] == 40.0 and table["robots"]["r1"]["fps"] == pytest.approx(20.0)

    fig9 = save_merged_map_figure(tmp_path / "fig9.png", evaluation)
    fig10 = save_traffic_figure(tmp_path / "fig10.png", evaluation.traffic)
    assert fig9.stat().st_size > 10_000 and fig10.stat().st_size > 10_000
    fig9_data = json.loads(fig9.with_suffix(".json").read_text())
    assert fig9_data["excluded"] == ["r2"] and len(fig9_data["loops"]) == 4
    page = write_report_html(tmp_path / "report.html", metrics, {"fig. 9": fig9.name, "fig. 10": fig10.name}).read_text()
    assert "FALSE" in page and "fig9.png" in page and "88,009" in page and "never joined" in page


def test_evaluate_run_names_a_missing_file(run_files, tmp_path):
    broken = RunFiles(run_files.robots, tmp_path / "no_server")
    with pytest.raises(FileNotFoundError, match="server traffic"):
        evaluate_run(broken)
