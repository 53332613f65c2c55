"""The server/agent protocol on loopback: everything arrives, acks, release, outputs, duplicates,
bad input, the store and resuming from it."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from dslam.comm import (KEYS, Ack, CompactOdometryBatch, Heartbeat, Join, MapDelta, MapRequest, Odometry, OdometryBatch,
                        PlaceCode, encode)
from dslam.comm.mapview import MapDeltaConfig, MapView
from dslam.comm.policy import AckPacerConfig, OdometryBatcherConfig
from dslam.comm.messages import HEADER_BYTES
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from dslam.geometry import se3_from_vec6
from dslam.server.mapfeed import MapFeedConfig
from dslam.server.merge import MapUpdate as ServerMapUpdate
from dslam.server.merge import ServerConfig
from dslam.server.node import ServerNode, ServerNodeConfig
from dslam.server.store import ServerStore
from test_node_support import CODE_PERIOD, SCENE_FRAMES, node_assets  # noqa: F401 - fixture
from polling import wait_until as poll_until

WAIT_S = 20.0


def wait_until(condition, timeout_s: float = WAIT_S) -> bool:
    return poll_until(condition, timeout_s)


def identity_estimate(image_a: np.ndarray, image_b: np.ndarray) -> np.ndarray:
    return np.eye(4)


def motion(frame: int) -> np.ndarray:
    return np.eye(4) if frame == 0 else se3_from_vec6(np.array([0.0, 0.0, 0.5, 0.0, 0.01, 0.0]))


class FakeRobot:
    """A robot speaking the protocol by hand (no pipeline): numbered messages, acks collected."""

    def __init__(self, robot: str, port: int) -> None:
        self.robot = robot
        self.transport = Transport(TransportConfig.connecting(port))
        self.acks: list[int] = []
        self.transport.subscribe(KEYS.ack(robot), lambda m, k: self.acks.append(m.acked_seq) if isinstance(m, Ack) else None)
        assert self.transport.wait_for_subscribers(KEYS.odom(robot), WAIT_S)
        self.seq = 0

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def odometry(self, frame: int, seq: int | None = None) -> Odometry:
        message = Odometry(robot=self.robot, seq=self.next_seq() if seq is None else seq, time_s=frame / 10,
                           frame=frame, cam_prev_from_cam=motion(frame))
        self.transport.publish(message)
        return message

    def code(self, frame: int, code: np.ndarray) -> PlaceCode:
        message = PlaceCode(robot=self.robot, seq=self.next_seq(), time_s=frame / 10, frame=frame, code=code)
        self.transport.publish(message)
        return message

    def finish(self, frame: int) -> int:
        seq = self.next_seq()
        self.transport.publish(Heartbeat(robot=self.robot, seq=seq, time_s=1.0, frame=frame, last_seq=seq, finished=True))
        return seq

    def resume(self) -> Heartbeat | None:
        return self.transport.request(KEYS.heartbeat(self.robot), Heartbeat(robot=self.robot, frame=0, last_seq=0),
                                      timeout_s=WAIT_S, expect=Heartbeat)

    def join(self, camera, baseline_m: float = 0.0, errors: list[str] | None = None) -> Join | None:
        return self.transport.request(KEYS.heartbeat(self.robot), Join.of(self.robot, camera, baseline_m),
                                      timeout_s=WAIT_S, expect=Join, error_replies=errors)

    def close(self) -> None:
        self.transport.close()


def start_server(out: Path, port: int, expect: int | None = 1, **kwargs) -> tuple[ServerNode, threading.Thread, dict]:
    config = ServerNodeConfig(transport=TransportConfig.listening(port), out_dir=out, expect_robots=expect,
                              server=ServerConfig(code_dim=8, anchor="r0"), **kwargs)
    node = ServerNode(config, identity_estimate)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(node.run(timeout_s=120)), daemon=True)
    thread.start()
    return node, thread, result


def test_duplicates_dropped_acks_and_release(tmp_path):
    port = free_tcp_port()
    node, thread, result = start_server(tmp_path / "server", port)
    robot = FakeRobot("r0", port)
    try:
        sent = [robot.odometry(frame) for frame in range(6)]
        robot.transport.publish(sent[2])  # a resend: same seq
        robot.odometry(3, seq=robot.next_seq())  # a replayed frame under a new seq (a restarted agent)
        assert wait_until(lambda: robot.acks and robot.acks[-1] >= 7)
        finished = robot.finish(5)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished), robot.acks
        thread.join(WAIT_S)
        assert not thread.is_alive()
    finally:
        robot.close()
    assert result["duplicates"] == {"r0": 1}
    assert result["frame_duplicates"] == {"r0": 1}
    assert result["frames"] == {"r0": 6}
    # every message through the inbox (6 odometry, the resend, the replay, the finished heartbeat) is timed
    ingest = result["ingest"]
    assert ingest["latency_ms"]["count"] == 9 and 0 < ingest["latency_ms"]["p50"] <= ingest["latency_ms"]["max"]
    assert ingest["inbox_depth"]["max"] >= 1 and result["loop_worker"]["mode"] == "process"
    heap = result["heap"]  # the allocator tuning is on by default (glibc: this machine)
    assert heap["tuning"] == ["mmap_threshold=262144", "arena_max=2"] and heap["malloc"]["in_use_mib"] > 0
    assert max(robot.acks) == finished and robot.acks == sorted(robot.acks)
    out = tmp_path / "server"
    for name in ("robot_r0_odometry.txt", "summary.json", "loops.json", "traffic.json", "common_from_origin.json"):
        assert (out / name).is_file(), name
    # the TUM twin of the KITTI file: the same poses, with the frame times the robot sent
    from dslam.data.trajectory import read_kitti_poses, read_tum

    tum = read_tum(out / "robot_r0_odometry.tum")
    np.testing.assert_allclose(tum.timestamps, np.arange(6) / 10)
    np.testing.assert_allclose(tum.poses, read_kitti_poses(out / "robot_r0_odometry.txt").poses, atol=1e-8)
    assert np.linalg.norm(tum.poses[-1, :3, 3]) > 2.4  # five steps of 0.5 m, slightly turning
    with ServerStore(out / "server.sqlite") as store:
        assert store.odometry_frames("r0").tolist() == list(range(6))
        assert store.progress()["r0"].finished_seq == finished


@pytest.mark.parametrize("batch_type", [OdometryBatch, CompactOdometryBatch])
def test_odometry_batches_are_ingested_frame_by_frame_and_acks_are_cumulative_and_paced(tmp_path, batch_type):
    port = free_tcp_port()
    node, thread, result = start_server(tmp_path / "server", port, acks=AckPacerConfig(min_interval_s=0.5, max_messages=20))
    robot = FakeRobot("r0", port)

    def batch(frames: list[int]) -> OdometryBatch:
        message = batch_type.of("r0", robot.next_seq(), frames, [f / 10 for f in frames],
                                   np.stack([motion(f) for f in frames]))
        robot.transport.publish(message)
        return message

    try:
        first = batch(list(range(0, 10)))
        batch(list(range(10, 15)))
        robot.transport.publish(first)  # a resend: the same seq, dropped whole
        batch(list(range(13, 20)))  # overlapping frames under a new seq (a replay): 13, 14 dropped, 15..19 kept
        for frame in range(20, 40):  # 20 single messages within well under a second
            robot.odometry(frame)
        last = robot.seq
        assert wait_until(lambda: robot.acks and robot.acks[-1] == last)
        finished = robot.finish(39)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished), robot.acks
        thread.join(WAIT_S)
        assert not thread.is_alive()
    finally:
        robot.close()
    assert result["frames"] == {"r0": 40}
    assert result["duplicates"] == {"r0": 1} and result["frame_duplicates"] == {"r0": 2}
    # 23 data messages + the finished heartbeat, acknowledged cumulatively: far fewer acks than messages
    assert robot.acks == sorted(robot.acks) and robot.acks[-1] == finished == 24
    assert len(robot.acks) <= 8, robot.acks
    assert result["acks_sent"] == len(robot.acks)
    with ServerStore(tmp_path / "server" / "server.sqlite") as store:
        assert store.odometry_frames("r0").tolist() == list(range(40))
    trajectory = np.loadtxt(tmp_path / "server" / "robot_r0_odometry.txt").reshape(-1, 3, 4)
    assert np.allclose(trajectory[-1, 2, 3], sum(motion(f)[2, 3] for f in range(40)), atol=1.0)  # the motions went in


@pytest.mark.parametrize("batch_type", [OdometryBatch, CompactOdometryBatch])
def test_resume_prefers_a_code_frame_that_was_a_keyframe(tmp_path, batch_type):
    port = free_tcp_port()
    node, thread, _ = start_server(tmp_path / "server", port, expect=None)
    robot = FakeRobot("r0", port)
    codes = np.random.default_rng(1).normal(size=(20, 8)).astype(np.float32)
    try:
        frames = list(range(20))
        robot.transport.publish(batch_type.of("r0", robot.next_seq(), frames, [f / 10 for f in frames],
                                              np.stack([motion(f) for f in frames]),
                                              keyframes=[f % 3 == 0 for f in frames]))
        for frame in range(0, 20, 5):
            robot.code(frame, codes[frame])
        last = robot.seq
        assert wait_until(lambda: robot.acks and robot.acks[-1] == last)
        answer = robot.resume()
        # code frames 0, 5, 10, 15; keyframes 0, 3, ..., 18: the last frame that is both is 15
        assert answer is not None and answer.frame == 15 and answer.last_seq == last
        node.keyframes["r0"] = {0, 6, 12, 18}  # the codes 5, 10, 15 were not keyframes: 0
        assert robot.resume().frame == 0
        node.keyframes.pop("r0")  # nothing known (single Odometry messages, a schema-1 store): the last code frame
        assert robot.resume().frame == 15
        node.stop()
        thread.join(WAIT_S)
    finally:
        robot.close()
    # the keyframe bits are in the store: a restarted server resumes the robot at the same frame
    port = free_tcp_port()
    node, thread, _ = start_server(tmp_path / "server", port, expect=None)
    robot = FakeRobot("r0", port)
    try:
        assert node.restored is not None and node.keyframes == {"r0": set(range(0, 20, 3))}
        answer = robot.resume()
        assert answer is not None and answer.frame == 15 and answer.last_seq == last
        node.stop()
        thread.join(WAIT_S)
    finally:
        robot.close()


def synthetic_map(version: int, frames: int = 60, bend_deg: float = 0.0) -> ServerMapUpdate:
    """A map of robot r0 as the map server returns it: a straight drive bent by ``bend_deg`` after
    frame 30 (a loop closure), nodes every 5 frames and the last frame."""
    poses = np.stack([se3_from_vec6(np.array([0.0, 0.0, 0.8 * f, 0.0, 0.0, 0.0])) for f in range(frames)])
    bend = se3_from_vec6(np.array([0.0, 0.0, 0.0, 0.0, np.radians(bend_deg), 0.0]))
    poses[30:] = poses[29] @ bend @ np.linalg.inv(poses[29]) @ poses[30:]
    nodes = np.unique(np.r_[np.arange(0, frames, 5), frames - 1])
    origin = se3_from_vec6(np.array([3.0, 0.0, 1.0, 0.0, 0.2, 0.0]))
    trajectory = origin @ poses
    return ServerMapUpdate("r0", version, origin, nodes, trajectory[nodes], trajectory)


def test_map_deltas_reach_the_robot_and_a_gap_or_a_resume_brings_a_full_update(tmp_path):
    port = free_tcp_port()
    node, thread, _ = start_server(tmp_path / "server", port, expect=None,
                                   map_updates=MapFeedConfig(min_interval_s=0.2))
    robot = FakeRobot("r0", port)
    received: list = []
    robot.transport.subscribe(KEYS.map("r0"), lambda message, key: received.append(message))
    view = MapView()
    tolerance = MapDeltaConfig()

    def offer_and_receive(update: ServerMapUpdate, lose: bool = False):
        count = len(received)
        node._publish_updates([update])  # as the loop worker does after an optimisation
        assert wait_until(lambda: len(received) > count), "no map message"
        message = received[-1]
        return message, (None if lose else view.apply(message))

    try:
        robot.odometry(0)
        first, applied = offer_and_receive(synthetic_map(1, frames=40))
        assert applied and isinstance(first, MapDelta) and first.full and first.frames.size == 9
        second, applied = offer_and_receive(synthetic_map(2, frames=60, bend_deg=2.0))  # 20 new frames, a bend
        assert applied and not second.full and second.base_version == 1
        assert view.deviation(np.arange(60), synthetic_map(2, frames=60, bend_deg=2.0).trajectory_common_from_cam)[0] \
            <= tolerance.tolerance_m
        # updates offered faster than the interval are coalesced: the robot gets the newest map only
        node._publish_updates([synthetic_map(3, frames=60, bend_deg=2.5)])
        node._publish_updates([synthetic_map(4, frames=60, bend_deg=3.0)])
        assert wait_until(lambda: len(received) == 3) and received[-1].version == 4
        assert view.apply(received[-1])
        assert not wait_until(lambda: len(received) > 3, timeout_s=0.6)
        # a lost delta (version 5 never reaches the view): the next one does not apply
        offer_and_receive(synthetic_map(5, frames=60, bend_deg=3.2), lose=True)
        lost, applied = offer_and_receive(synthetic_map(6, frames=60, bend_deg=3.5))
        assert not applied and lost.base_version == 5 and view.version == 4
        robot.transport.publish(MapRequest(robot="r0", time_s=1.0, held_version=view.version))
        assert wait_until(lambda: node.map_requests.get("r0") == 1)
        repaired, applied = offer_and_receive(synthetic_map(7, frames=60, bend_deg=3.5))
        assert applied and repaired.full and view.version == 7
        final = synthetic_map(8, frames=60, bend_deg=4.0)
        # a restarted robot asks where it stands: its next map update is a full one
        robot.resume()
        after_resume, applied = offer_and_receive(final)
        assert after_resume.full and applied
        distance, angle = view.deviation(np.arange(60), final.trajectory_common_from_cam)
        assert distance <= tolerance.tolerance_m and angle <= tolerance.tolerance_deg
        assert set(final.keyframes.tolist()) <= set(view.frames.tolist())
        node.stop()
        thread.join(WAIT_S)
    finally:
        robot.close()
    summary = json.loads((tmp_path / "server" / "summary.json").read_text())["map_updates"]
    assert summary["protocol"] == "delta" and summary["full_messages"] == 3 and summary["requests"] == {"r0": 1}


BAD_INPUTS = {
    "truncated": lambda good: good[: HEADER_BYTES - 3],
    "bad_checksum": lambda good: good[:-1] + bytes([good[-1] ^ 0xFF]),
    "unsupported_version": lambda good: good[:2] + bytes([9]) + good[3:],
    "bad_magic": lambda good: b"XX" + good[2:],
    "oversized": lambda good: b"\0" * (2 * 1024 * 1024 + 1),
}


def nan_odometry() -> bytes:
    """A well-framed odometry message whose rotation vector holds a NaN (CRC recomputed)."""
    import struct
    import zlib

    data = bytearray(encode(Odometry(robot="r0", seq=99, frame=9, cam_prev_from_cam=np.eye(4))))
    offset = HEADER_BYTES + 2 + 1 + 4 * 3  # robot id "r0", flags, tx ty tz
    struct.pack_into("<f", data, offset, float("nan"))
    crc = zlib.crc32(bytes(data[HEADER_BYTES:]), zlib.crc32(bytes(data[:25])))
    struct.pack_into("<I", data, 25, crc)
    return bytes(data)


def test_bad_input_is_counted_and_the_server_keeps_running(tmp_path):
    port = free_tcp_port()
    node, thread, result = start_server(tmp_path / "server", port)
    robot = FakeRobot("r0", port)
    try:
        robot.odometry(0)
        good = encode(Odometry(robot="r0", seq=50, frame=1, cam_prev_from_cam=motion(1)))
        for make in BAD_INPUTS.values():
            robot.transport.publish_bytes(KEYS.odom("r0"), make(good))
        robot.transport.publish_bytes(KEYS.odom("r0"), nan_odometry())
        robot.transport.publish_bytes(KEYS.code("r0"), good)  # odometry on the code key
        robot.transport.publish_bytes(KEYS.odom("r1"), good)  # r0's message under r1's key
        for frame in range(1, 4):
            robot.odometry(frame)
        finished = robot.finish(3)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished)
        thread.join(WAIT_S)
    finally:
        robot.close()
    counts = result["transport_errors"]["counts"]
    for reason in (*BAD_INPUTS, "non_finite"):
        assert counts.get(reason) == 1, (reason, counts)
    assert counts.get("key_mismatch") == 2
    assert result["frames"] == {"r0": 4}  # the good messages after the bad ones all went in
    assert result["internal_errors"] == [] and result["handler_errors"] == []


def test_server_restart_resumes_from_its_store(tmp_path):
    out = tmp_path / "server"
    port = free_tcp_port()
    rng = np.random.default_rng(0)
    codes = rng.normal(size=(20, 8)).astype(np.float32)
    node, thread, _ = start_server(out, port, expect=None)
    robot = FakeRobot("r0", port)
    try:
        for frame in range(10):
            robot.odometry(frame)
            if frame % 2 == 0:
                robot.code(frame, codes[frame])
        last = robot.seq
        assert wait_until(lambda: robot.acks and robot.acks[-1] == last)
        # acknowledged means committed: a reader of the file sees all of it while the server runs
        with ServerStore(out / "server.sqlite") as store:
            assert store.counts() == {"odometry": {"r0": 10}, "codes": {"r0": 5}}
        node.stop()
        thread.join(WAIT_S)
    finally:
        robot.close()
    before = json.loads((out / "summary.json").read_text())

    port = free_tcp_port()
    node, thread, result = start_server(out, port)
    robot = FakeRobot("r0", port)
    try:
        assert node.restored is not None and node.restored["inputs"]["odometry"] == {"r0": 10}
        answer = robot.resume()
        assert answer is not None and answer.last_seq == last and answer.frame == 8 and not answer.finished
        robot.seq = answer.last_seq
        robot.odometry(9)  # replayed after the resume: a frame duplicate
        for frame in range(10, 12):
            robot.odometry(frame)
        finished = robot.finish(11)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished)
        thread.join(WAIT_S)
    finally:
        robot.close()
    assert result["frames"] == {"r0": 12}
    assert result["codes"] == before["codes"] == 5
    assert result["frame_duplicates"] == {"r0": 1}
    assert result["resumes"] == {"r0": 1}


def test_two_agents_every_frame_and_code_arrives(tmp_path, node_assets):
    from dslam.agent import Agent, AgentConfig

    port = free_tcp_port()
    out = tmp_path / "server"
    config = ServerNodeConfig(transport=TransportConfig.listening(port), out_dir=out, expect_robots=2,
                              server=ServerConfig(anchor="r0"))
    from dslam.server.node import pose_cnn_estimator

    node = ServerNode(config, pose_cnn_estimator(node_assets["server_pose"]))
    server_result: dict = {}
    server_thread = threading.Thread(target=lambda: server_result.update(node.run(timeout_s=180)), daemon=True)
    server_thread.start()
    agents = {
        robot: Agent(AgentConfig(robot=robot, sequence=node_assets["scene"] / f"robot_{robot[1:]}",
                                 transport=TransportConfig.connecting(port), realtime=False, backend="torch",
                                 precision="fp32", pose_model=node_assets["drive_pose"], allow_random_weights=True,
                                 fixed_n=CODE_PERIOD, out_dir=tmp_path / robot, resend_after_s=1.0,
                                 # batches closed by frames only (this slow pipeline would close them on the clock)
                                 odometry_batch=OdometryBatcherConfig(max_wait_s=600.0)))
        for robot in ("r0", "r1")
    }
    reports: dict = {}
    threads = [threading.Thread(target=lambda r=r, a=a: reports.update({r: a.run()}), daemon=True) for r, a in agents.items()]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(180)
    server_thread.join(60)
    assert set(reports) == {"r0", "r1"} and server_result
    scheduled = set(range(0, SCENE_FRAMES, CODE_PERIOD))
    with ServerStore(out / "server.sqlite") as store:
        for robot, report in reports.items():
            assert report["released"] and report["unacknowledged"] == 0 and report["acked_seq"] == report["last_seq"]
            assert store.odometry_frames(robot).tolist() == list(range(SCENE_FRAMES))
            # the code gate (its default, CodeGateConfig: 4 m / 10 degrees since the last code sent) picks
            # among the scheduled codes; every code it sent is on the server
            sent = agents[robot].code_frames_sent
            assert sent[0] == 0 and set(sent) <= scheduled and len(sent) >= 2
            assert store.code_frames(robot).tolist() == sorted(sent)
            assert report["sent"]["codes"] + report["sent"]["codes_skipped"] == len(scheduled)
            # odometry in batches of 10 frames (20 fps: 0.45 s, under the 0.5 s span)
            assert report["sent"]["odometry_frames"] == SCENE_FRAMES
            assert report["sent"]["odometry_messages"] == SCENE_FRAMES // 10
            assert (tmp_path / robot / "odometry.txt").is_file() and (tmp_path / robot / "agent.json").is_file()
            # the scene is the simulator's: its folders state the camera height, the VO takes its scale from the road
            assert report["ground"]["camera_height_m"] == 1.65 and report["ground"]["samples"] >= 0
    assert server_result["frames"] == {"r0": SCENE_FRAMES, "r1": SCENE_FRAMES}
    assert server_result["internal_errors"] == [] and server_result["transport_errors"]["counts"] == {}
    assert (out / "robot_r0_merged.txt").is_file()
    # every robot in the map ends with a map view within the deltas' tolerance of the server's final map
    from dslam.data.trajectory import read_kitti_poses
    from dslam.eval.report import check_map_view

    tolerance = MapDeltaConfig()
    for robot in server_result["joined"]:
        check = check_map_view(robot, tmp_path / robot / "map_update.json",
                               read_kitti_poses(out / f"robot_{robot}_merged.txt").poses)
        assert check.keyframes >= 2 and check.max_distance_m <= tolerance.tolerance_m, check
        assert check.max_angle_deg <= tolerance.tolerance_deg, check
        assert reports[robot]["map_view"]["gaps"] == 0
    # each robot joined once with the 608x160 camera of the images it serves, kept in the store
    assert server_result["joins"] == {"r0": 1, "r1": 1} and server_result["cameras"] == ["r0", "r1"]
    with ServerStore(out / "server.sqlite") as store:
        stored = store.cameras()
    for robot, report in reports.items():
        assert report["join"]["joined"] and report["join"]["answered"] == 1
        camera, baseline_m = stored[robot]
        assert camera == agents[robot].camera and (camera.width, camera.height) == (608, 160)
        assert baseline_m == agents[robot].sequence.baseline_m


def test_a_join_is_stored_answered_after_its_commit_and_kept_across_a_restart(tmp_path):
    from dslam.geometry import PinholeCamera
    from dslam.server.node import LazyDepth

    camera = PinholeCamera(718.856, 718.856, 607.1928, 185.2157, 1241, 376).scaled(608, 160)
    out = tmp_path / "server"
    port = free_tcp_port()
    loads = []

    def loader(first_camera):  # what dslam server does with the shipped depth net, made lazily
        loads.append(first_camera)
        return lambda image: np.full(image.shape[:2], 10.0, np.float32)

    config = ServerNodeConfig(transport=TransportConfig.listening(port), out_dir=out, expect_robots=None,
                              server=ServerConfig(code_dim=8, anchor="r0"))
    node = ServerNode(config, identity_estimate, depth_loader=loader)
    thread = threading.Thread(target=lambda: node.run(timeout_s=120), daemon=True)
    thread.start()
    robot = FakeRobot("r0", port)
    try:
        assert isinstance(node.lazy_depth, LazyDepth) and not loads  # nothing loaded before a camera is known
        answer = robot.join(camera, 0.54)
        assert answer is not None and answer.camera() == camera and answer.baseline_m == 0.54
        # answered means committed: a reader of the file sees the camera while the server runs
        with ServerStore(out / "server.sqlite") as store:
            assert store.cameras() == {"r0": (camera, 0.54)}
        assert node.map.camera_of("r0") == camera and node.map.camera_of("r1") is None
        assert wait_until(lambda: node.lazy_depth.loaded) and loads == [camera]
        assert robot.join(camera, 0.54) is not None  # a repeated join (a restarted agent) is answered again
        node.stop()
        thread.join(WAIT_S)
    finally:
        robot.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["joins"] == {"r0": 2} and summary["cameras"] == ["r0"] and summary["depth_net"]["loaded"]
    assert len(loads) == 1

    node = ServerNode(replace_port(config, free_tcp_port()), identity_estimate, depth_loader=loader)
    try:
        assert node.map.camera_of("r0") == camera  # from the store
        assert wait_until(lambda: node.lazy_depth.loaded) and len(loads) == 2  # the restarted server's own load
    finally:
        node.stop()
        node.run(timeout_s=5)


def replace_port(config: ServerNodeConfig, port: int) -> ServerNodeConfig:
    from dataclasses import replace

    return replace(config, transport=TransportConfig.listening(port))


def test_an_older_server_refuses_the_join_with_a_reason_the_agent_reads(tmp_path, monkeypatch):
    """A server that reads wire versions 1-3 only answers a join with an error reply naming
    ``unsupported_version``: the agent stops joining, and nothing else changes."""
    import dslam.comm.messages as messages
    from dslam.geometry import PinholeCamera

    port = free_tcp_port()
    node, thread, result = start_server(tmp_path / "server", port)
    robot = FakeRobot("r0", port)
    try:
        monkeypatch.setattr(messages, "SUPPORTED_VERSIONS", frozenset({1, 2, 3}))  # both ends, one process
        errors: list[str] = []
        assert robot.join(PinholeCamera(300.0, 300.0, 303.5, 79.5, 608, 160), errors=errors) is None
        assert errors and errors[0].startswith("unsupported_version: message: wire version 4")
        monkeypatch.undo()
        robot.odometry(0)
        finished = robot.finish(0)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished)
        thread.join(WAIT_S)
    finally:
        robot.close()
    assert result["joins"] == {} and result["cameras"] == []
