"""Map views and deltas: a robot's view stays within the tolerance of the server's map through many
optimisations, a lost delta or a restart is repaired by a full update, and the wire costs less."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dslam.comm import MapDelta, MapUpdate, decode, encode
from dslam.comm.mapview import MapDeltaConfig, MapView, plan_delta, pose_deviation
from dslam.geometry import relative_se3, se3_from_vec6
from dslam.server import MapServer
from dslam.server.mapfeed import MapFeed, MapFeedConfig
from dslam.server.merge import MapUpdate as ServerMapUpdate
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route

CONFIG = MapDeltaConfig()
SQUARE = np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float)
NAMES = ("r0", "r1")


def token(robot: str, frame: int) -> np.ndarray:
    """A 1x1 'image' naming (robot, frame), read back by the estimator."""
    return np.array([[[NAMES.index(robot), frame // 256, frame % 256]]], dtype=np.uint8)


def true_estimator(truth):
    """The true ``a_from_b`` of the two frames the images name."""
    def estimate(image_a, image_b):
        (a, fa), (b, fb) = ((NAMES[int(i[0, 0, 0])], int(i[0, 0, 1]) * 256 + int(i[0, 0, 2])) for i in (image_a, image_b))
        return relative_se3(truth[a][fa], truth[b][fb])
    return estimate


def deliver(messages, views: dict[str, MapView]) -> dict[str, bool]:
    """Each message through the codec to its robot's view; whether it applied."""
    return {message.robot: views.setdefault(message.robot, MapView()).apply(decode(encode(message)))
            for message in messages}


def check_within_tolerance(view: MapView, update: ServerMapUpdate) -> tuple[float, float]:
    """The view holds every node of ``update``, within the tolerance of the server's poses of every
    frame it holds; returns the largest deviations."""
    assert set(update.keyframes.tolist()) <= set(view.frames.tolist())
    distance, angle = view.deviation(np.arange(len(update.trajectory_common_from_cam)), update.trajectory_common_from_cam)
    origin_distance, origin_angle = pose_deviation(view.world_from_origin, update.common_from_robot_origin)
    assert distance <= CONFIG.tolerance_m and angle <= CONFIG.tolerance_deg, (distance, angle)
    assert origin_distance[0] <= CONFIG.tolerance_m and origin_angle[0] <= CONFIG.tolerance_deg
    return distance, angle


def square_drive() -> list[list[ServerMapUpdate]]:
    """The square drive of test_server_merge (two robots, drifting odometry, a code every 5 frames)
    through a MapServer, optimised after every verified loop and every 10 frames once a loop is in:
    every optimisation's map updates, in order."""
    rng = np.random.default_rng(3)
    route = polyline_route(SQUARE)[:-1]
    truth = {"r0": route, "r1": np.roll(route, -302, axis=0)}
    model = PlaceCodeModel.random(rng)
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    codes = {name: model.codes(poses[::5], rng) for name, poses in truth.items()}
    server = MapServer(true_estimator(truth))
    optimisations: list[list[ServerMapUpdate]] = []
    for t in range(len(route)):
        for name in NAMES:
            step = np.eye(4) if t == 0 else np.linalg.solve(odometry[name][t - 1], odometry[name][t])
            server.on_odometry(name, t, step, t / 10)
            if t % 5 == 0:
                for request in server.on_code(name, t, codes[name][t // 5]):
                    updates = server.on_image(request.robot, request.frame, token(request.robot, request.frame))
                    if updates:
                        optimisations.append(updates)
        if t % 10 == 0 and server.map is not None:
            optimisations.append(server.optimise())
    optimisations.append(server.optimise())
    return optimisations


@pytest.fixture(scope="module")
def drive() -> list[list[ServerMapUpdate]]:
    return square_drive()


def test_the_view_stays_within_the_tolerance_through_many_optimisations(drive):
    assert len(drive) >= 40 and {u.robot for u in drive[-1]} == set(NAMES)
    feed = MapFeed(MapFeedConfig(min_interval_s=0.0))
    views: dict[str, MapView] = {}
    delta_bytes = full_bytes = 0
    worst = [0.0, 0.0]
    for number, updates in enumerate(drive):
        for update in updates:
            feed.offer(update)
        messages = feed.due(now_s=float(number))
        delta_bytes += sum(len(encode(m)) for m in messages)
        full_bytes += sum(len(encode(MapUpdate(robot=u.robot, version=u.version, anchored=True,
                                                 world_from_origin=u.common_from_robot_origin, frames=u.keyframes,
                                                 world_from_cam=u.common_from_cam))) for u in updates)
        assert all(deliver(messages, views).values())
        for update in updates:
            distance, angle = check_within_tolerance(views[update.robot], update)
            worst = [max(worst[0], distance), max(worst[1], angle)]
            mirror = feed.mirror(update.robot)  # the server's mirror is the robot's view, to the bit
            assert mirror.version == views[update.robot].version
            np.testing.assert_array_equal(mirror.poses(), views[update.robot].poses())
    counts = feed.stats()
    assert counts["full_messages"] == 2 and counts["delta_messages"] > 20  # one full per robot, deltas after
    assert counts["unchanged"] > 0  # optimisations that moved nothing beyond the tolerance: no message
    # the deltas carry only what moved: a small fraction of the full updates' bytes
    assert delta_bytes < 0.15 * full_bytes, (delta_bytes, full_bytes)
    # a sent pose is off by its quantization only; what is not sent is within the tolerance, and
    # some of it is near the tolerance (the test is not trivially met by sending everything)
    assert worst[0] > 0.3 * CONFIG.tolerance_m


def test_a_lost_delta_and_a_restart_are_repaired_by_a_full_update(drive):
    feed = MapFeed(MapFeedConfig(min_interval_s=0.0))
    views: dict[str, MapView] = {}
    lost = restarted = None
    requests = 0
    for number, updates in enumerate(drive):
        for update in updates:
            feed.offer(update)
        messages = feed.due(now_s=float(number))
        if lost is None and number > 10 and any(m.robot == "r1" and not m.full for m in messages):
            lost = number  # r1's delta never arrives
            messages = [m for m in messages if m.robot != "r1"]
        if restarted is None and lost is not None and number > lost + 10 and messages:
            restarted = number
            views["r0"] = MapView()  # r0 restarts: it holds nothing
        applied = deliver(messages, views)
        for robot, ok in applied.items():
            if not ok:  # a gap: the robot asks (MapRequest), the server answers with a full update
                requests += 1
                assert feed.request_full(robot, views[robot].version)
        if not all(applied.values()):
            repaired = feed.due(now_s=float(number) + 0.5)
            assert repaired and all(m.full for m in repaired)
            assert all(deliver(repaired, views).values())
        for update in updates:
            if lost is not None and update.robot == "r1" and number == lost:
                continue  # the robot does not know yet
            check_within_tolerance(views[update.robot], update)
    assert lost is not None and restarted is not None and requests == 2
    assert feed.stats()["full_messages"] == 4


def test_a_request_naming_the_held_version_is_ignored_and_a_full_one_is_sent_otherwise(drive):
    feed = MapFeed(MapFeedConfig(min_interval_s=0.0))
    views: dict[str, MapView] = {}
    for update in drive[0]:
        feed.offer(update)
    deliver(feed.due(0.0), views)
    robot = drive[0][0].robot
    assert not feed.request_full(robot, views[robot].version) and feed.due(1.0) == []
    assert feed.request_full(robot, views[robot].version + 7)
    again = feed.due(2.0)
    assert [m.robot for m in again] == [robot] and again[0].full


def test_updates_within_the_interval_are_coalesced_into_one_delta(drive):
    feed = MapFeed(MapFeedConfig(min_interval_s=2.0))
    views: dict[str, MapView] = {}
    sent = 0
    for number, updates in enumerate(drive):
        for update in updates:
            feed.offer(update)
        messages = feed.due(now_s=0.5 * number)  # two optimisations a second
        sent += len(messages)
        assert all(deliver(messages, views).values())
    final = feed.due(now_s=0.5 * len(drive), force=True)
    assert all(deliver(final, views).values())
    sent += len(final)
    assert sent <= sum(len(u) for u in drive) / 3
    for update in drive[-1]:
        check_within_tolerance(views[update.robot], update)


def test_a_far_entry_travels_wide_and_exact():
    view = MapView()
    origin = se3_from_vec6([5.0, 0.0, 2.0, 0.0, 0.3, 0.0])
    targets = np.stack([origin @ se3_from_vec6([0.0, 0.0, 3.0 * k, 0.0, 0.01 * k, 0.0]) for k in range(4)]
                       + [origin @ se3_from_vec6([500.0, 0.0, 0.0, 0.0, 0.0, 0.0])])
    frames = np.array([0, 6, 12, 18, 900])
    delta = plan_delta(view, robot="r0", version=3, anchored=True, world_from_origin=origin, frames=frames,
                       world_from_cam=targets)
    assert delta.full and delta.base_version == 0 and delta.wide.tolist() == [False] * 4 + [True]
    assert len(encode(delta)) == 52 + 48 + 2 + 14 * 5 + 1 + 36  # header, origin, 5 entries (1 wide), bits
    assert view.apply(decode(encode(delta)))
    distance, angle = pose_deviation(view.poses(), targets)
    assert distance[-1] < 1e-9 and distance[:4].max() <= CONFIG.quantization_error_m + 1e-12
    assert angle[:4].max() <= CONFIG.quantization_error_deg + 1e-9
    # nothing moved: no delta; one pose moved by 6 cm: a delta of that entry alone, on version 3
    assert plan_delta(view, robot="r0", version=4, anchored=True, world_from_origin=origin, frames=frames,
                      world_from_cam=targets) is None
    moved = targets.copy()
    moved[2] = moved[2] @ se3_from_vec6([0.06, 0.0, 0.0, 0.0, 0.0, 0.0])
    delta = plan_delta(view, robot="r0", version=4, anchored=True, world_from_origin=origin, frames=frames,
                       world_from_cam=moved)
    assert delta.frames.tolist() == [12] and delta.base_version == 3 and delta.world_from_origin is None
    assert len(encode(delta)) == 52 + 2 + 14 + 1  # one entry: first frame, 6 int16, bits
    assert view.apply(decode(encode(delta))) and view.version == 4
    assert view.deviation(frames, moved)[0] <= CONFIG.quantization_error_m + 1e-12


def test_a_view_does_not_apply_a_delta_built_on_another_version():
    view = MapView()
    full = MapDelta(robot="r0", version=2, full=True, world_from_origin=np.eye(4), frames=[0],
                    quantized=[[0, 0, 5, 0, 0, 0]])
    assert view.apply(full) and view.version == 2 and np.isclose(view.pose(0)[2, 3], 0.01)
    assert not view.apply(MapDelta(robot="r0", version=5, base_version=4, frames=[0], quantized=[[1, 0, 0, 0, 0, 0]]))
    assert view.version == 2 and np.isclose(view.pose(0)[0, 3], 0.0)
    assert not MapView().apply(MapDelta(robot="r0", version=3, base_version=2))  # a restarted robot
    # the version-1 full update replaces the view, unless it is older than what the view holds
    old = MapUpdate(robot="r0", version=1, anchored=True, world_from_origin=np.eye(4), frames=[4],
                    world_from_cam=[np.eye(4)])
    assert view.apply(old) and view.frames.tolist() == [0]
    assert view.apply(MapUpdate(robot="r0", version=9, anchored=True, world_from_origin=np.eye(4), frames=[4],
                                world_from_cam=[np.eye(4)])) and view.frames.tolist() == [4] and view.version == 9


def test_the_quantization_must_be_finer_than_the_tolerance():
    assert CONFIG.quantization_error_m == pytest.approx(math.sqrt(3) / 2 * 0.002, rel=1e-6)
    with pytest.raises(ValueError, match="not below the tolerance"):
        MapDeltaConfig(tolerance_m=0.001)
    with pytest.raises(ValueError, match="rotation step"):
        MapDeltaConfig(rotation_step_rad=0.01)
    with pytest.raises(ValueError, match="tolerance_deg"):
        MapDeltaConfig(tolerance_deg=float("nan"))
