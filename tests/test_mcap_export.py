"""dslam.eval.mcap_export / ``dslam export mcap``: a run's map as MCAP, read back with mcap's reader.

The run folders are written here by hand in the server's formats (two robots, TUM and KITTI
merged trajectories, loops.json, traffic.json), so every number in the file is known.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dslam.comm.traffic import TrafficLog
from dslam.data.trajectory import write_kitti_poses, write_tum
from dslam.server.synthetic import polyline_route

mcap_reader = pytest.importorskip("mcap.reader", reason="mcap is not installed (pip install 'dslam[live]')")
pytest.importorskip("mcap_ros2", reason="mcap-ros2-support is not installed (pip install 'dslam[live]')")
pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install 'dslam[live]')")

from dslam.eval.mcap_export import ROS_FROM_CAM, export_mcap, ros_from_common  # noqa: E402

START_S = 1_700_000_000.0  # UNIX time of the run's first traffic second
FRAMES = {"r0": 40, "r1": 30}


def write_server_folder(folder: Path, kitti_for_r1: bool = False) -> dict:
    """robot_r0/r1 merged trajectories, loops.json (one accepted, one rejected, one pending) and traffic.json."""
    folder.mkdir(parents=True, exist_ok=True)
    route = polyline_route(np.array([[0, 0], [0, 60], [40, 60]], float))
    poses = {"r0": route[:40], "r1": route[30:60]}
    times = {robot: np.arange(len(p)) / 10.0 for robot, p in poses.items()}
    write_tum(folder / "robot_r0_merged.tum", poses["r0"], times["r0"])
    write_kitti_poses(folder / "robot_r0_merged.txt", poses["r0"])
    if kitti_for_r1:
        write_kitti_poses(folder / "robot_r1_merged.txt", poses["r1"])
    else:
        write_tum(folder / "robot_r1_merged.tum", poses["r1"], times["r1"])
    loops = [
        {"number": 0, "robot_a": "r0", "frame_a": 35, "robot_b": "r1", "frame_b": 5, "status": "verified"},
        {"number": 1, "robot_a": "r0", "frame_a": 10, "robot_b": "r1", "frame_b": 20, "status": "rejected"},
        {"number": 2, "robot_a": "r0", "frame_a": 12, "robot_b": "r1", "frame_b": 22, "status": "pending"},
    ]
    (folder / "loops.json").write_text(json.dumps(loops))
    traffic = TrafficLog()
    for second in range(4):  # r0 from the first second, r1 from the second on
        traffic.record("received", "odometry", "r0", 100, time_s=START_S + second)
        if second >= 1:
            traffic.record("received", "odometry", "r1", 50, time_s=START_S + second + 0.5)
    traffic.record("sent", "ack", "r0", 20, time_s=START_S + 2.2)
    traffic.save(folder / "traffic.json")
    return {"poses": poses, "times": times}


def read_file(path: Path) -> dict[str, list]:
    """Topic -> [(log time ns, schema name, decoded message)], decoding each encoding."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap_ros2.decoder import DecoderFactory

    ros = DecoderFactory()
    protobuf: dict[int, type] = {}
    out: dict[str, list] = {}
    with path.open("rb") as stream:
        reader = mcap_reader.make_reader(stream)
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "cdr":
                decoded = ros.decoder_for("cdr", schema)(message.data)
            elif channel.message_encoding == "protobuf":
                if schema.id not in protobuf:
                    pool = descriptor_pool.DescriptorPool()
                    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                        pool.Add(file)
                    protobuf[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                decoded = protobuf[schema.id].FromString(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                decoded = json.loads(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, schema.name, decoded))
    return out


def test_axes_are_ros_and_a_cameras_x_axis_looks_forward():
    route = polyline_route(np.array([[0, 0], [0, 10]], float))  # driving along the camera's z
    ros = ros_from_common(route)
    np.testing.assert_allclose(ros[-1, :3, 3], [10.0, 0.0, 0.0], atol=1e-9)  # forward is x
    np.testing.assert_allclose(ros[0, :3, 0], [1.0, 0.0, 0.0], atol=1e-9)  # the camera's x axis points ahead
    np.testing.assert_allclose(ROS_FROM_CAM @ [0.0, -1.0, 0.0], [0.0, 0.0, 1.0])  # camera up (-y) is z


def test_every_topic_reads_back_with_its_schema_and_counts(tmp_path):
    truth = write_server_folder(tmp_path / "server")
    result = export_mcap(tmp_path / "server", tmp_path / "map.mcap")
    topics = read_file(tmp_path / "map.mcap")
    assert result.robots == ("r0", "r1")
    expected = {f"/map/{robot}/{kind}" for robot in FRAMES for kind in ("path", "pose")}
    expected |= {f"/ros/{robot}/{kind}" for robot in FRAMES for kind in ("path", "pose")}
    expected |= {"/map/loops", "/traffic/odometry", "/traffic/ack"}
    assert set(topics) == expected and result.messages == {topic: len(rows) for topic, rows in topics.items()}
    for robot, frames in FRAMES.items():
        assert len(topics[f"/map/{robot}/pose"]) == len(topics[f"/ros/{robot}/pose"]) == frames
        assert {row[1] for row in topics[f"/map/{robot}/path"]} == {"foxglove.PosesInFrame"}
        assert {row[1] for row in topics[f"/map/{robot}/pose"]} == {"foxglove.PoseInFrame"}
        assert {row[1] for row in topics[f"/ros/{robot}/path"]} == {"nav_msgs/msg/Path"}
        assert {row[1] for row in topics[f"/ros/{robot}/pose"]} == {"geometry_msgs/msg/PoseStamped"}
        expected_xyz = ros_from_common(truth["poses"][robot])[:, :3, 3]
        (_, _, fox_path), = topics[f"/map/{robot}/path"]
        (_, _, ros_path), = topics[f"/ros/{robot}/path"]
        assert fox_path.frame_id == "map" and ros_path.header.frame_id == "map"
        fox_xyz = np.array([[p.position.x, p.position.y, p.position.z] for p in fox_path.poses])
        ros_xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in ros_path.poses])
        np.testing.assert_allclose(fox_xyz, expected_xyz, atol=1e-6)
        np.testing.assert_allclose(ros_xyz, expected_xyz, atol=1e-6)
        quaternion = ros_path.poses[-1].pose.orientation
        assert quaternion.x ** 2 + quaternion.y ** 2 + quaternion.z ** 2 + quaternion.w ** 2 == pytest.approx(1.0)
        # times: the robot's first traffic second plus its camera times, in ROS and Foxglove stamps alike
        start = START_S if robot == "r0" else START_S + 1
        stamps = np.array([row[0] for row in topics[f"/ros/{robot}/pose"]]) / 1e9
        np.testing.assert_allclose(stamps, start + truth["times"][robot], atol=1e-6)
        last = topics[f"/ros/{robot}/pose"][-1][2].header.stamp
        assert last.sec + last.nanosec / 1e9 == pytest.approx(stamps[-1], abs=1e-6)
        assert topics[f"/map/{robot}/pose"][-1][2].timestamp.seconds == int(stamps[-1])


def test_loops_are_line_lists_by_status_and_traffic_adds_up(tmp_path):
    truth = write_server_folder(tmp_path / "server")
    export_mcap(tmp_path / "server", tmp_path / "map.mcap")
    topics = read_file(tmp_path / "map.mcap")
    (_, schema, scene), = topics["/map/loops"]
    assert schema == "foxglove.SceneUpdate"
    lines = {entity.id: entity.lines[0] for entity in scene.entities}
    assert set(lines) == {"loops_accepted", "loops_rejected"}  # the pending candidate is not drawn
    accepted = np.array([[p.x, p.y, p.z] for p in lines["loops_accepted"].points])
    np.testing.assert_allclose(accepted, [ros_from_common(truth["poses"]["r0"])[35, :3, 3],
                                          ros_from_common(truth["poses"]["r1"])[5, :3, 3]], atol=1e-6)
    assert len(lines["loops_rejected"].points) == 2
    odometry = [row[2] for row in topics["/traffic/odometry"]]
    assert [entry["bytes_per_s"] for entry in odometry] == [100, 150, 150, 150]
    assert odometry[-1]["total_bytes"] == 550
    assert [row[0] for row in topics["/traffic/odometry"]] == [int((START_S + s) * 1e9) for s in range(4)]
    assert [entry["bytes_per_s"] for entry in (row[2] for row in topics["/traffic/ack"])] == [0, 0, 20, 0]


def test_a_demo_folder_counts_what_every_process_sent_and_kitti_files_get_frame_times(tmp_path):
    truth = write_server_folder(tmp_path / "run" / "server", kitti_for_r1=True)
    agent = TrafficLog()
    agent.record("sent", "place_code", "r1", 166, time_s=START_S + 1.5)
    agent.record("received", "ack", "r1", 20, time_s=START_S + 2.0)  # not counted: the sender counts it
    (tmp_path / "run" / "agents" / "r1").mkdir(parents=True)
    agent.save(tmp_path / "run" / "agents" / "r1" / "traffic.json")
    result = export_mcap(tmp_path / "run", tmp_path / "out" / "map.mcap", fps=5.0)
    topics = read_file(tmp_path / "out" / "map.mcap")
    # demo folder: only sent records, of every process: the server's ack and the agent's code
    assert set(topic for topic in topics if topic.startswith("/traffic/")) == {"/traffic/ack", "/traffic/place_code"}
    assert result.messages["/traffic/place_code"] == 4
    # r1's KITTI trajectory: frame / fps from the first second its code was counted in
    stamps = np.array([row[0] for row in topics["/ros/r1/pose"]]) / 1e9
    np.testing.assert_allclose(stamps, START_S + 1 + np.arange(FRAMES["r1"]) / 5.0, atol=1e-6)
    assert len(truth["poses"]["r1"]) == FRAMES["r1"]


def test_bad_runs_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="run folder not found"):
        export_mcap(tmp_path / "nothing", tmp_path / "map.mcap")
    write_server_folder(tmp_path / "server")
    (tmp_path / "server" / "loops.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"loops.json"):
        export_mcap(tmp_path / "server", tmp_path / "map.mcap")
    write_server_folder(tmp_path / "server2")
    for path in (tmp_path / "server2").glob("robot_*"):
        path.unlink()
    with pytest.raises(FileNotFoundError, match="no merged trajectory"):
        export_mcap(tmp_path / "server2", tmp_path / "map.mcap")
    write_server_folder(tmp_path / "server3")
    with pytest.raises(ValueError, match=r"ends in \.mcap"):
        export_mcap(tmp_path / "server3", tmp_path / "map.bag")


def test_the_cli_writes_the_file_and_reports_one_line_errors(tmp_path, capsys):
    from dslam.cli import main

    write_server_folder(tmp_path / "server")
    assert main(["export", "mcap", "--run", str(tmp_path / "server"), "--out", str(tmp_path / "map.mcap")]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["robots"] == ["r0", "r1"] and printed["messages"]["/ros/r0/pose"] == FRAMES["r0"]
    assert main(["export", "mcap", "--run", str(tmp_path / "missing"), "--out", str(tmp_path / "m.mcap")]) == 2
    assert "run folder not found" in capsys.readouterr().err
