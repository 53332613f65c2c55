"""dslam.server.rerun_log: the server's live view recorded to an .rrd and read back with Rerun's API.

Two robots drive the square route of ``test_server_merge`` (true relative poses from image tokens,
but one answer wrong in one order, so the forward-backward check rejects that loop), their
messages go into a :class:`MapServer` as the live server hands them over, the live view is
updated every 50 frames, and the images asked for are handed over only after the next update
(so candidates wait, as they do while a robot's answer is on its way). The recording is then read
back chunk by chunk (``rerun.chunk``) and its entities, row counts, colours, last poses and
loops are checked against the map server, update by update. The logger sends an entity only when
it changed, and a line's colours and labels only when the robots did: what the viewer shows at a
frame is, per component, the latest value at or before it (:func:`latest`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dslam.comm.traffic import TrafficLog
from dslam.geometry import se3_from_vec6, se3_inverse
from dslam.server import LoopStatus, MapServer
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route
from test_server_merge import EVERY, SQUARE, TrueEstimator, untoken

rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'dslam[live]')")
cv2 = pytest.importorskip("cv2")
from rerun.chunk import RrdReader  # noqa: E402

from dslam.server.rerun_log import RerunConfig, RerunMapLog, robot_colour  # noqa: E402

NAMES = ("R0", "R1")
FRAMES = 600
UPDATE_EVERY = 50
GROUPS = ("accepted", "rejected", "candidates")


def brightness(frame: int) -> int:
    """The grey level of ``frame``'s image (frames 5 apart differ by 5 levels at least)."""
    return 40 + frame % 150


def token_image(robot: str, frame: int) -> np.ndarray:
    """A small RGB image whose first pixel names (robot, frame), as ``TrueEstimator`` reads it, the
    rest at :func:`brightness` (which a JPEG of it keeps)."""
    image = np.full((16, 32, 3), brightness(frame), dtype=np.uint8)
    image[0, 0] = (NAMES.index(robot), frame // 256, frame % 256)
    return image


class OneLie(TrueEstimator):
    """The true poses, except for the third pair asked about: 1 m off in the order it was first
    asked in, so the forward-backward check rejects that candidate."""

    def __init__(self, truth):
        super().__init__(truth)
        self.first_order: dict[frozenset, tuple] = {}

    def __call__(self, img_a, img_b):
        key = (untoken(img_a), untoken(img_b))
        self.first_order.setdefault(frozenset(key), key)
        if list(self.first_order).index(frozenset(key)) == 2 and self.first_order[frozenset(key)] == key:
            return super().__call__(img_a, img_b) @ se3_from_vec6([1.0, 0, 0, 0, 0, 0])
        return super().__call__(img_a, img_b)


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


def static_rows(path: Path) -> dict[str, list[dict]]:
    """Entity path -> its static rows (what holds at every time; the last one wins)."""
    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.is_static:
            rows.setdefault(chunk.entity_path, []).extend(chunk.to_record_batch().to_pylist())
    return rows


def latest(rows: list[dict], column: str, upto: int | None = None):
    """What the viewer shows of ``column`` after row ``upto`` (default: the last row): its value
    in the latest row at or before it that holds one (None: never sent)."""
    for row in reversed(rows if upto is None else rows[: upto + 1]):
        if row.get(column) is not None:
            return row[column]
    return None


def drawable(server: MapServer, statuses) -> int:
    """Loops of the given statuses whose two frames are in one frame of reference now."""
    joined = {name for name in NAMES if server.common_trajectory(name) is not None}
    return sum(record.status in statuses and (record.candidate.robot_a == record.candidate.robot_b
                                              or {record.candidate.robot_a, record.candidate.robot_b} <= joined)
               for record in server.loops)


STATUSES = {"accepted": (LoopStatus.VERIFIED,), "rejected": (LoopStatus.REJECTED, LoopStatus.OUTLIER),
            "candidates": (LoopStatus.PENDING,)}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    rng = np.random.default_rng(3)
    route = polyline_route(SQUARE)[:-1]
    truth = {"R0": route, "R1": np.roll(route, -302, axis=0)}
    model = PlaceCodeModel.random(rng)
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    codes = {name: model.codes(poses[::EVERY], rng) for name, poses in truth.items()}
    server = MapServer(OneLie(truth))
    traffic = TrafficLog()
    path = tmp_path_factory.mktemp("live") / "live.rrd"
    live = RerunMapLog(RerunConfig(path=path, interval_s=0.0))
    images = {name: 0 for name in NAMES}
    joined_at: dict[str, int] = {}
    asked: list[tuple[str, int]] = []
    drawn: list[dict[str, int]] = []  # per update: the loops of each group the viewer should show
    latest_image: dict[str, int] = {}  # robot -> frame of the last image handed over
    new_images: set[str] = set()  # robots with an image handed over since the last update
    shown_images: list[tuple[dict[str, int], set[str]]] = []  # per update: the latest images, the new ones

    def hand_over_images() -> None:
        for robot, frame in asked:
            image = token_image(robot, frame)
            live.image(robot, frame, image)
            images[robot] += 1
            latest_image[robot] = frame
            new_images.add(robot)
            server.on_image(robot, frame, image)
        asked.clear()

    def update(force: bool = False) -> None:
        assert live.update(server, traffic, force=force)
        drawn.append({group: drawable(server, STATUSES[group]) for group in GROUPS})
        shown_images.append((dict(latest_image), set(new_images)))
        new_images.clear()

    for frame in range(FRAMES):
        for name in NAMES:
            step = np.eye(4) if frame == 0 else se3_inverse(odometry[name][frame - 1]) @ odometry[name][frame]
            server.on_odometry(name, frame, step, frame / 10)
            traffic.record("received", "odometry", name, 33, time_s=1000.0 + frame / 10)
            if frame == 300 and name == "R1":
                traffic.record("received", "malformed", "?", 7, time_s=1000.0 + frame / 10)
            if frame % EVERY == 0:
                traffic.record("received", "place_code", name, 166, time_s=1000.0 + frame / 10)
                asked.extend((request.robot, request.frame)
                             for request in server.on_code(name, frame, codes[name][frame // EVERY]))
        if frame % UPDATE_EVERY == UPDATE_EVERY - 1:
            update()
            for name in NAMES:
                if server.common_trajectory(name) is not None:
                    joined_at.setdefault(name, frame)
            hand_over_images()
    hand_over_images()
    server.optimise(fresh=True)
    update(force=True)
    stats = live.to_dict()
    live.close()
    return {"server": server, "path": path, "rows": read_rows(path), "images": images, "stats": stats,
            "joined_at": joined_at, "drawn": drawn, "shown_images": shown_images}


def update_rows(rows: list[dict], entity_rows: list[dict]) -> list[int | None]:
    """For each map update (a row of ``/world/trajectories``, sent at every update here), the
    index of the last row of ``entity_rows`` logged by it or before it (None: none yet); an
    update's rows share its ``frame`` and ``wall_time``."""
    out = []
    for strip in rows:
        before = [i for i, row in enumerate(entity_rows)
                  if (row["frame"], row["wall_time"]) <= (strip["frame"], strip["wall_time"])]
        out.append(before[-1] if before else None)
    return out


def test_the_recording_holds_every_entity_and_sends_only_what_changed(recorded):
    rows, stats, server = recorded["rows"], recorded["stats"], recorded["server"]
    updates = FRAMES // UPDATE_EVERY + 1
    assert stats["updates"] == updates and stats["errors"] == []
    expected = {"/world/trajectories", "/world/keyframes", "/world/odometry", "/stats", "/traffic/rate",
                "/traffic/total_kB", "/events"}
    expected |= {f"/world/loops/{group}" for group in GROUPS}
    expected |= {f"/images/{name}" for name in NAMES}
    assert expected <= set(rows), sorted(expected - set(rows))
    # the robots move between any two updates here (and the last one follows a fresh optimisation)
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
    for entity in [f"/world/loops/{group}" for group in GROUPS] + ["/stats"]:
        assert 1 <= len(rows[entity]) <= updates, entity
    assert len(rows["/world/loops/rejected"]) < updates  # one rejection: sent when it came and when the map moved
    assert server.summary()["loops_by_status"]["rejected"] == 1


def test_each_update_shows_the_latest_image_of_each_robot(recorded):
    rows, stats, shown = recorded["rows"], recorded["stats"], recorded["shown_images"]
    strips = rows["/world/trajectories"]
    assert len(shown) == len(strips)
    assert all(count > 0 for count in recorded["images"].values())
    assert stats["images_received"] == sum(recorded["images"].values())
    # an image is sent with the first update after it came, the latest of its robot only
    for name in NAMES:
        sent = sum(name in new for _, new in shown)
        assert len(rows[f"/images/{name}"]) == sent < recorded["images"][name]
    assert stats["images"] == sum(len(new) for _, new in shown)
    for name in NAMES:
        entity_rows = rows[f"/images/{name}"]
        for (latest_frames, _), at in zip(shown, update_rows(strips, entity_rows)):
            if name not in latest_frames:
                assert at is None
                continue
            row = entity_rows[at]
            assert row["EncodedImage:media_type"] == ["image/jpeg"]
            pixels = cv2.imdecode(np.asarray(row["EncodedImage:blob"][0], dtype=np.uint8), cv2.IMREAD_COLOR)
            assert pixels.shape == (16, 32, 3)
            assert abs(float(pixels[4:, 4:].mean()) - brightness(latest_frames[name])) < 2, (name, latest_frames[name])


def test_trajectories_are_the_servers_and_change_colour_when_the_robot_joins(recorded):
    rows, server = recorded["rows"], recorded["server"]
    joined_at = recorded["joined_at"]
    assert set(joined_at) == set(NAMES)
    strips = rows["/world/trajectories"]
    first = strips[0]
    assert first["LineStrips3D:labels"] == latest(strips, "LineStrips3D:labels") == list(NAMES)
    # before it joins a robot is drawn in a pale tint at its own origin, after it in its colour
    assert first["LineStrips3D:colors"] == [rgba(robot_colour(index, pale=True)) for index in range(2)]
    assert latest(strips, "LineStrips3D:colors") == [rgba(robot_colour(index)) for index in range(2)]
    # colours, widths and labels go with the strips only when the robots or their joined flags changed
    styled = [row for row in strips if row.get("LineStrips3D:colors") is not None]
    assert 2 <= len(styled) <= 1 + len(NAMES) < len(strips)
    assert all(row.get("LineStrips3D:radii") is not None and row.get("LineStrips3D:labels") for row in styled)
    for index, name in enumerate(NAMES):
        points = np.asarray(strips[-1]["LineStrips3D:strips"][index])
        assert points.shape == (FRAMES, 3)  # under max_points: every frame
        np.testing.assert_allclose(points, server.common_trajectory(name)[:, :3, 3], atol=1e-3)
        np.testing.assert_allclose(np.asarray(first["LineStrips3D:strips"][index]),
                                   server.trajectory(name)[:UPDATE_EVERY, :3, 3], atol=1e-3)
    # the raw odometry in the common frame appears from the update at which the robots joined
    odometry = rows["/world/odometry"]
    assert len(odometry) == sum(row["frame"] >= min(joined_at.values()) for row in strips)
    assert latest(odometry, "LineStrips3D:labels") == [f"{name} odometry" for name in NAMES]
    for index, name in enumerate(NAMES):
        raw = server.trajectory(name)[:, :3, 3]
        common_from_origin = server.map.common_from_robot_origin[name]
        np.testing.assert_allclose(np.asarray(odometry[-1]["LineStrips3D:strips"][index]),
                                   raw @ common_from_origin[:3, :3].T + common_from_origin[:3, 3], atol=1e-3)
    keyframes = rows["/world/keyframes"][-1]
    assert len(keyframes["Points3D:positions"]) == sum(len(server.code_frames(name)) for name in NAMES) == 2 * FRAMES // EVERY
    assert keyframes["Points3D:colors"].count(rgba(robot_colour(1))) == FRAMES // EVERY


def test_loops_are_drawn_by_status_at_every_update_and_announced(recorded):
    rows, server, drawn = recorded["rows"], recorded["server"], recorded["drawn"]
    summary = server.summary()
    verified = summary["loops_by_status"]["verified"]
    assert verified >= 5 and summary["inter_robot_loops_verified"] >= 5 and summary["loops_by_status"]["pending"] == 0
    # at every update the viewer shows what the server held then (a group is sent when it changed)
    strips = rows["/world/trajectories"]
    assert len(drawn) == len(strips)
    for group in GROUPS:
        entity_rows = rows[f"/world/loops/{group}"]
        shown = [0 if i is None else len(entity_rows[i]["LineStrips3D:strips"]) for i in update_rows(strips, entity_rows)]
        assert shown == [counts[group] for counts in drawn], group
    assert max(counts["candidates"] for counts in drawn) > 0  # candidates did wait for their images
    assert drawn[-1] == {"accepted": verified, "rejected": 1, "candidates": 0}
    final = {group: rows[f"/world/loops/{group}"][-1]["LineStrips3D:strips"] for group in GROUPS}
    for group in ("accepted", "rejected"):  # each line's two ends are drawn as dots as well
        last = rows[f"/world/loops/{group}"][-1]
        np.testing.assert_allclose(np.asarray(last["Points3D:positions"]).reshape(-1, 3),
                                   np.asarray(last["LineStrips3D:strips"]).reshape(-1, 3))
    # each line joins its loop's two frames in the common frame
    for group in ("accepted", "rejected"):
        ends = {tuple(np.round(np.asarray(strip).ravel(), 3)) for strip in final[group]}
        for record in server.loops:
            if record.status not in STATUSES[group]:
                continue
            c = record.candidate
            a = server.common_trajectory(c.robot_a)[c.frame_a, :3, 3]
            b = server.common_trajectory(c.robot_b)[c.frame_b, :3, 3]
            assert tuple(np.round(np.r_[a, b], 3)) in ends, group
    counts = dict(zip(("codes", "candidates", "loops_verified", "loops_rejected", "map_version", "robots_joined"),
                      rows["/stats"][-1]["Scalars:scalars"]))
    assert counts == {"codes": 2.0 * FRAMES // EVERY, "candidates": float(len(server.loops)),
                      "loops_verified": float(verified), "loops_rejected": 1.0, "map_version": float(server.version),
                      "robots_joined": 2.0}
    texts = [text for row in rows["/events"] for text in row["TextLog:text"]]
    assert any(text.startswith("R1 joined the map") for text in texts)
    assert sum(": verified" in text for text in texts) == verified
    assert sum(": rejected" in text for text in texts) == 1
    # traffic per type: names in the order the types appeared, totals at what was recorded
    # traffic per type: every message type from the start (one count of values), then any other
    # kind when it first came; the names are static, so the legend is whole at any time
    from dslam.comm.messages import MessageType

    kinds = [kind.label for kind in MessageType]
    names = static_rows(recorded["path"])["/traffic/total_kB"][-1]["SeriesLines:names"]
    assert names == kinds + ["malformed"] and kinds[:2] == ["odometry", "place_code"]
    totals = [row["Scalars:scalars"] for row in rows["/traffic/total_kB"] if row.get("Scalars:scalars")]
    assert {len(values) for values in totals} == {len(kinds), len(kinds) + 1}
    assert [len(values) for values in totals] == sorted(len(values) for values in totals)
    last = dict(zip(names, totals[-1]))
    assert last["odometry"] == pytest.approx(2 * FRAMES * 33 / 1e3)
    assert last["place_code"] == pytest.approx(2 * FRAMES // EVERY * 166 / 1e3)
    assert last["malformed"] == pytest.approx(7 / 1e3) and sum(last.values()) == pytest.approx(
        last["odometry"] + last["place_code"] + last["malformed"])


def test_the_recording_carries_a_layout_with_the_map_large_and_the_images_stacked(recorded):
    reader = RrdReader(recorded["path"])
    (layout,) = reader.blueprints()
    rows = [row for chunk in reader.stream(store=layout).collect().stream() for row in chunk.to_record_batch().to_pylist()]
    views = {row["ViewBlueprint:space_origin"][0]: (row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:display_name"][0])
             for row in rows if row.get("ViewBlueprint:space_origin")}
    assert views["world"] == ("3D", "map (common frame)") and views["images"][0] == "2D"
    assert {"stats", "traffic/rate", "traffic/total_kB", "events"} <= set(views)
    shares = [row["ContainerBlueprint:col_shares"] for row in rows if row.get("ContainerBlueprint:col_shares")]
    assert shares == [[3.0, 2.0]]  # the map takes three fifths of the width
    assert [row["TimePanelBlueprint:timeline"] for row in rows if row.get("TimePanelBlueprint:timeline")] == [["frame"]]
    # each robot's images sit one image height (and a gap) under the previous robot's
    offsets = {}
    for chunk in reader.stream().collect().stream():
        if chunk.is_static and chunk.entity_path.startswith("/images/"):
            for row in chunk.to_record_batch().to_pylist():
                offsets[chunk.entity_path] = row["Transform3D:translation"][0]
    assert sorted(offsets.values()) == [[0.0, 0.0, 0.0], [0.0, pytest.approx(1.05 * 16), 0.0]]


def test_an_update_in_which_nothing_changed_sends_only_the_traffic(recorded, tmp_path):
    path = tmp_path / "again.rrd"
    traffic = TrafficLog()
    traffic.record("received", "odometry", "R0", 33, time_s=1000.0)
    live = RerunMapLog(RerunConfig(path=path, interval_s=0.0))
    for wall_s in (1.0, 2.0, 3.0):
        live.log(live.snapshot(recorded["server"]), traffic, wall_s=wall_s)
    live.close()
    rows = read_rows(path)
    for entity in ["/world/trajectories", "/world/keyframes", "/world/odometry", "/stats", "/world/loops/accepted",
                   "/world/loops/rejected"]:
        assert len(rows[entity]) == 1, entity
    assert "/world/loops/candidates" not in rows  # nothing pending, never drawn
    sent = {entity: sum(bool(row.get("Scalars:scalars")) for row in rows[entity]) for entity in ("/traffic/total_kB", "/traffic/rate")}
    assert sent == {"/traffic/total_kB": 3, "/traffic/rate": 2}


def test_an_image_received_as_jpeg_is_logged_as_received(tmp_path):
    path = tmp_path / "images.rrd"
    live = RerunMapLog(RerunConfig(path=path, image_quality=90))
    image = np.zeros((24, 40, 3), dtype=np.uint8)
    image[:, :20] = (200, 30, 30)  # red left half, black right half
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    live.image("r0", 3, image, jpeg=encoded.tobytes())
    live.image("r1", 4, image)  # compressed here, at image_quality
    live.image("r2", 5, image[:, :, 0].copy())  # gray
    with pytest.raises(ValueError, match="uint8"):
        live.image("r2", 6, image.astype(np.float32))
    live.close()  # sends the images kept since the last update (there was none)
    rows = read_rows(path)
    assert bytes(rows["/images/r0"][0]["EncodedImage:blob"][0]) == encoded.tobytes()
    colour, gray = (cv2.imdecode(np.asarray(rows[f"/images/{robot}"][0]["EncodedImage:blob"][0], dtype=np.uint8),
                                 cv2.IMREAD_UNCHANGED) for robot in ("r1", "r2"))
    assert colour.shape == (24, 40, 3) and gray.shape == (24, 40)
    np.testing.assert_allclose(colour[4:20, 4:16].mean(axis=(0, 1)), (30, 30, 200), atol=8)  # BGR: red stays red
    assert colour[:, 26:].max() < 30 and abs(float(gray[4:20, 4:16].mean()) - 200) < 8
    assert len(rows["/images/r2"]) == 1 and live.to_dict()["images"] == 3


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
    assert 1 <= len(strips) <= result["rerun"]["updates"]  # an update in which nothing moved sends no strips
    raw = read_kitti_poses(tmp_path / "server" / "robot_r0_odometry.txt").poses
    assert latest(strips, "LineStrips3D:labels") == ["r0"]
    np.testing.assert_allclose(np.asarray(strips[-1]["LineStrips3D:strips"][0]), raw[:, :3, 3], atol=1e-4)
    assert strips[-1]["frame"] == 29
    assert len(rows["/world/keyframes"][-1]["Points3D:positions"]) == 3
    assert rows["/stats"][-1]["Scalars:scalars"][0] == 3.0  # codes
    assert max(rows["/traffic/total_kB"][-1]["Scalars:scalars"] or [0]) > 0
    assert "/world/odometry" not in rows  # never joined: no common frame to put its odometry in
