"""dslam.server.rerun_log: the server's live view recorded to an .rrd and read back with Rerun's API.

Two robots drive the square route of ``test_server_merge`` (true relative poses from image tokens),
their messages go into a :class:`MapServer` as the live server hands them over, and the live view
is updated every 50 frames; the recording is then read back chunk by chunk (``rerun.chunk``) and
its entities, row counts, colours and last poses are checked against the map server.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dslam.comm.traffic import TrafficLog
from dslam.geometry import se3_inverse
from dslam.server import LoopStatus, MapServer
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route
from test_server_merge import EVERY, SQUARE, TrueEstimator

rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'dslam[live]')")
from rerun.chunk import RrdReader  # noqa: E402

from dslam.server.rerun_log import RerunConfig, RerunMapLog, robot_colour  # noqa: E402

NAMES = ("R0", "R1")
FRAMES = 600
UPDATE_EVERY = 50


def token_image(robot: str, frame: int) -> np.ndarray:
    """A small RGB image whose first pixel names (robot, frame), as ``TrueEstimator`` reads it."""
    image = np.full((16, 32, 3), 90, dtype=np.uint8)
    image[0, 0] = (NAMES.index(robot), frame // 256, frame % 256)
    return image


def rgba(colour: tuple[int, int, int]) -> int:
    """Rerun's packed 0xRRGGBBAA of an opaque RGB colour."""
    r, g, b = colour
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def read_rows(path: Path) -> dict[str, list[dict]]:
    """Entity path -> its temporal rows (column name -> value), in ``frame`` order."""
    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch().to_pylist()
        rows.setdefault(chunk.entity_path, []).extend(batch)
    for entity in rows:
        rows[entity].sort(key=lambda row: (row["frame"], row["log_time"]))
    return rows


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    rng = np.random.default_rng(3)
    route = polyline_route(SQUARE)[:-1]
    truth = {"R0": route, "R1": np.roll(route, -302, axis=0)}
    model = PlaceCodeModel.random(rng)
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    codes = {name: model.codes(poses[::EVERY], rng) for name, poses in truth.items()}
    server = MapServer(TrueEstimator(truth))
    traffic = TrafficLog()
    path = tmp_path_factory.mktemp("live") / "live.rrd"
    live = RerunMapLog(RerunConfig(path=path, interval_s=0.0))
    images = {name: 0 for name in NAMES}
    joined_at: dict[str, int] = {}
    for frame in range(FRAMES):
        for name in NAMES:
            step = np.eye(4) if frame == 0 else se3_inverse(odometry[name][frame - 1]) @ odometry[name][frame]
            server.on_odometry(name, frame, step, frame / 10)
            traffic.record("received", "odometry", name, 33, time_s=1000.0 + frame / 10)
            if frame % EVERY == 0:
                traffic.record("received", "place_code", name, 166, time_s=1000.0 + frame / 10)
                for request in server.on_code(name, frame, codes[name][frame // EVERY]):
                    image = token_image(request.robot, request.frame)
                    live.image(request.robot, request.frame, image)
                    images[request.robot] += 1
                    server.on_image(request.robot, request.frame, image)
        if frame % UPDATE_EVERY == UPDATE_EVERY - 1:
            assert live.update(server, traffic)
            for name in NAMES:
                if server.common_trajectory(name) is not None:
                    joined_at.setdefault(name, frame)
    server.optimise(fresh=True)
    assert live.update(server, traffic, force=True)
    stats = live.to_dict()
    live.close()
    return {"server": server, "path": path, "rows": read_rows(path), "images": images, "stats": stats,
            "joined_at": joined_at}


def test_the_recording_holds_every_entity_with_one_row_per_update(recorded):
    rows, stats = recorded["rows"], recorded["stats"]
    updates = FRAMES // UPDATE_EVERY + 1
    assert stats["updates"] == updates and stats["errors"] == []
    expected = {"/world/trajectories", "/world/keyframes", "/world/odometry", "/stats", "/traffic/rate",
                "/traffic/total_kB", "/events"}
    expected |= {f"/world/loops/{group}" for group in ("accepted", "rejected", "candidates")}
    expected |= {f"/images/{name}" for name in NAMES}
    assert expected <= set(rows), sorted(expected - set(rows))
    for entity in ("/world/trajectories", "/world/keyframes"):
        assert len(rows[entity]) == updates, entity
    values = {entity: [row for row in rows[entity] if row.get("Scalars:scalars")] for entity in ("/traffic/total_kB", "/traffic/rate")}
    assert len(values["/traffic/total_kB"]) == updates
    assert len(values["/traffic/rate"]) == updates - 1  # a rate needs a previous update
    # every row is on all three timelines, the last at the last frame
    assert all(row["frame"] is not None and row["wall_time"] is not None and row["camera_time"] is not None
               for row in rows["/world/trajectories"])
    assert rows["/world/trajectories"][-1]["frame"] == FRAMES - 1
    # loops and counts are sent only when they change: never more often than the map
    assert 1 <= len(rows["/world/loops/accepted"]) <= updates and 1 <= len(rows["/stats"]) <= updates
    # every image the server received is logged, each robot's under its own entity
    assert all(count > 0 for count in recorded["images"].values())
    assert {name: len(rows[f"/images/{name}"]) for name in NAMES} == recorded["images"]
    assert stats["images"] == sum(recorded["images"].values())
    last = rows["/images/R0"][-1]  # the image as received: (16, 32) RGB pixels
    assert len(last["Image:buffer"][0]) == 16 * 32 * 3


def test_trajectories_are_the_servers_and_change_colour_when_the_robot_joins(recorded):
    rows, server = recorded["rows"], recorded["server"]
    joined_at = recorded["joined_at"]
    assert set(joined_at) == set(NAMES)
    strips = rows["/world/trajectories"]
    first, last = strips[0], strips[-1]
    assert first["LineStrips3D:labels"] == last["LineStrips3D:labels"] == list(NAMES)
    # before it joins a robot is drawn in a pale tint at its own origin, after it in its colour
    assert first["LineStrips3D:colors"] == [rgba(robot_colour(index, pale=True)) for index in range(2)]
    assert last["LineStrips3D:colors"] == [rgba(robot_colour(index)) for index in range(2)]
    for index, name in enumerate(NAMES):
        points = np.asarray(last["LineStrips3D:strips"][index])
        assert points.shape == (FRAMES, 3)  # under max_points: every frame
        np.testing.assert_allclose(points, server.common_trajectory(name)[:, :3, 3], atol=1e-3)
        np.testing.assert_allclose(np.asarray(first["LineStrips3D:strips"][index]),
                                   server.trajectory(name)[:UPDATE_EVERY, :3, 3], atol=1e-3)
    # the raw odometry in the common frame appears from the update at which the robots joined
    odometry = rows["/world/odometry"]
    assert len(odometry) == sum(row["frame"] >= min(joined_at.values()) for row in strips)
    assert odometry[-1]["LineStrips3D:labels"] == [f"{name} odometry" for name in NAMES]
    for index, name in enumerate(NAMES):
        raw = server.trajectory(name)[:, :3, 3]
        common_from_origin = server.map.common_from_robot_origin[name]
        np.testing.assert_allclose(np.asarray(odometry[-1]["LineStrips3D:strips"][index]),
                                   raw @ common_from_origin[:3, :3].T + common_from_origin[:3, 3], atol=1e-3)
    keyframes = rows["/world/keyframes"][-1]
    assert len(keyframes["Points3D:positions"]) == sum(len(server.code_frames(name)) for name in NAMES) == 2 * FRAMES // EVERY
    assert keyframes["Points3D:colors"].count(rgba(robot_colour(1))) == FRAMES // EVERY


def test_loops_are_drawn_by_status_and_announced(recorded):
    rows, server = recorded["rows"], recorded["server"]
    summary = server.summary()
    verified = summary["loops_by_status"]["verified"]
    assert verified >= 5 and summary["inter_robot_loops_verified"] >= 5
    final = {group: rows[f"/world/loops/{group}"][-1]["LineStrips3D:strips"] for group in ("accepted", "rejected", "candidates")}
    assert len(final["accepted"]) == verified and len(final["candidates"]) == summary["loops_by_status"]["pending"]
    assert len(final["rejected"]) == summary["loops_by_status"]["rejected"] + summary["loops_by_status"]["outlier"]
    # each accepted line joins its loop's two frames in the common frame
    ends = {tuple(np.round(np.asarray(strip).ravel(), 3)) for strip in final["accepted"]}
    for record in server.loops:
        if record.status is not LoopStatus.VERIFIED:
            continue
        c = record.candidate
        a = server.common_trajectory(c.robot_a)[c.frame_a, :3, 3]
        b = server.common_trajectory(c.robot_b)[c.frame_b, :3, 3]
        assert tuple(np.round(np.r_[a, b], 3)) in ends
    counts = dict(zip(("codes", "candidates", "loops_verified", "loops_rejected", "map_version", "robots_joined"),
                      rows["/stats"][-1]["Scalars:scalars"]))
    assert counts == {"codes": 2.0 * FRAMES // EVERY, "candidates": float(len(server.loops)),
                      "loops_verified": float(verified), "loops_rejected": 0.0, "map_version": float(server.version),
                      "robots_joined": 2.0}
    texts = [text for row in rows["/events"] for text in row["TextLog:text"]]
    assert any(text.startswith("R1 joined the map") for text in texts)
    assert sum(": verified" in text for text in texts) == verified
    # traffic per type: names in the order the types appeared, totals at what was recorded
    names = [name for row in rows["/traffic/total_kB"] for name in (row.get("SeriesLines:names") or [])]
    assert names[:2] == ["odometry", "place_code"]
    odometry_kb, code_kb = [row for row in rows["/traffic/total_kB"] if row.get("Scalars:scalars")][-1]["Scalars:scalars"]
    assert odometry_kb == pytest.approx(2 * FRAMES * 33 / 1e3) and code_kb == pytest.approx(2 * FRAMES // EVERY * 166 / 1e3)


def test_config_errors_name_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="a path .* a serve_port"):
        RerunConfig()
    with pytest.raises(ValueError, match=r"ends in \.rrd"):
        RerunConfig(path=tmp_path / "map.mcap")
    with pytest.raises(ValueError, match="TCP port"):
        RerunConfig(serve_port=70000)
    with pytest.raises(ValueError, match="interval_s"):
        RerunConfig(path=tmp_path / "a.rrd", interval_s=-1)


def _listening_addresses(port: int) -> set[str]:
    """The local IPv4 addresses (hex, as /proc/net/tcp writes them) listening on ``port``."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if int(hex_port, 16) == port and state == "0A":  # LISTEN
            found.add(address)
    return found


@pytest.mark.skipif(not Path("/proc/net/tcp").is_file(), reason="needs Linux's /proc/net/tcp")
def test_the_grpc_server_listens_on_loopback_only(tmp_path):
    from dslam.comm.transport import free_tcp_port

    port = free_tcp_port()
    live = RerunMapLog(RerunConfig(path=tmp_path / "served.rrd", serve_port=port))
    try:
        assert live.uri == f"rerun+http://127.0.0.1:{port}/proxy"
        assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1, nothing else
    finally:
        live.close()
    assert (tmp_path / "served.rrd").stat().st_size > 0


def test_the_live_server_records_what_it_receives(tmp_path):
    """``ServerNode`` with ``rerun`` set: one robot over loopback, the recording read back."""
    from dslam.comm.transport import free_tcp_port
    from dslam.data.trajectory import read_kitti_poses
    from test_node import WAIT_S, FakeRobot, start_server, wait_until

    port = free_tcp_port()
    path = tmp_path / "server.rrd"
    node, thread, result = start_server(tmp_path / "server", port, rerun=RerunConfig(path=path, interval_s=0.2))
    robot = FakeRobot("r0", port)
    rng = np.random.default_rng(0)
    try:
        for frame in range(30):
            robot.odometry(frame)
            if frame % 10 == 0:
                code = rng.normal(size=8).astype(np.float32)
                robot.code(frame, code / np.linalg.norm(code))
        finished = robot.finish(29)
        assert wait_until(lambda: robot.acks and robot.acks[-1] == finished), robot.acks
        thread.join(WAIT_S)
        assert not thread.is_alive()
    finally:
        robot.close()
    assert result["rerun"]["path"] == str(path) and result["rerun"]["updates"] >= 1 and result["rerun"]["errors"] == []
    rows = read_rows(path)
    strips = rows["/world/trajectories"]
    assert len(strips) == result["rerun"]["updates"]
    raw = read_kitti_poses(tmp_path / "server" / "robot_r0_odometry.txt").poses
    assert strips[-1]["LineStrips3D:labels"] == ["r0"]
    np.testing.assert_allclose(np.asarray(strips[-1]["LineStrips3D:strips"][0]), raw[:, :3, 3], atol=1e-4)
    assert strips[-1]["frame"] == 29
    assert len(rows["/world/keyframes"][-1]["Points3D:positions"]) == 3
    assert rows["/stats"][-1]["Scalars:scalars"][0] == 3.0  # codes
    assert max(rows["/traffic/total_kB"][-1]["Scalars:scalars"] or [0]) > 0
    assert "/world/odometry" not in rows  # never joined: no common frame to put its odometry in
