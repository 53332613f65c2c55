"""dslam.server.merge: the MapServer message flow and the offline merge, with a fake pose estimator.

Images are tiny tokens that name (robot, frame); the fake estimator reads them and answers the
true relative pose, so the server's logic is tested without networks.
"""
import numpy as np
import pytest

from dslam.eval.trajectory import ate
from dslam.geometry import relative_se3, se3_from_vec6
from dslam.server import LoopStatus, MapServer, RobotInput, ServerConfig, merge_offline
from dslam.server.synthetic import PlaceCodeModel, drifting_odometry, polyline_route

SQUARE = np.array([[0, 0], [0, 200], [100, 200], [100, 0], [0, 0]], float)
EVERY = 5
NAMES = ("R0", "R1")


def token(robot: str, frame: int) -> np.ndarray:
    return np.array([[[NAMES.index(robot), frame // 256, frame % 256]]], dtype=np.uint8)


def untoken(image: np.ndarray) -> tuple[str, int]:
    return NAMES[int(image[0, 0, 0])], int(image[0, 0, 1]) * 256 + int(image[0, 0, 2])


class TrueEstimator:
    """Answers the true ``a_from_b``; ``lie_about`` maps (robot, frame) pairs to a wrong answer."""

    def __init__(self, truth, lie_about=None):
        self.truth = truth
        self.lie_about = lie_about or {}
        self.calls = 0

    def __call__(self, img_a, img_b):
        self.calls += 1
        a, b = untoken(img_a), untoken(img_b)
        if (a, b) in self.lie_about:
            return self.lie_about[(a, b)]
        if (b, a) in self.lie_about:
            return np.linalg.inv(self.lie_about[(b, a)])
        return relative_se3(self.truth[a[0]][a[1]], self.truth[b[0]][b[1]])


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    route = polyline_route(SQUARE)[:-1]
    truth = {"R0": route, "R1": np.roll(route, -302, axis=0)}
    model = PlaceCodeModel.random(rng)
    robots = {}
    for name, poses in truth.items():
        frames = np.arange(0, len(poses), EVERY)
        robots[name] = RobotInput(drifting_odometry(poses, rng), model.codes(poses[frames], rng), frames)
    return truth, robots


def test_offline_merge_finds_verifies_and_merges(scene):
    truth, robots = scene
    server = merge_offline(robots, token, TrueEstimator(truth))
    summary = server.summary()
    assert summary["inter_robot_loops_verified"] >= 5 and summary["inter_robot_loops_rejected"] == 0
    assert summary["joined"] == ["R0", "R1"] and summary["anchor"] == "R0"
    assert summary["images_held"] == 0 and summary["loops_by_status"]["pending"] == 0
    merged = np.concatenate([server.common_trajectory(name) for name in NAMES])
    assert merged.shape == (1200, 4, 4)
    raw = [ate(truth[name], robots[name].origin_from_cam).rmse_m for name in NAMES]
    assert ate(np.concatenate([truth[name] for name in NAMES]), merged).rmse_m < 0.5 * min(raw)
    for record in server.loops:
        assert record.verification is not None and record.verification.accepted
        assert record.weight == pytest.approx(1.0) and "gnc weight 1.00" in record.reason


def test_a_lying_estimator_is_caught(scene):
    truth, robots = scene
    first = merge_offline(robots, token, TrueEstimator(truth))
    loops = [record.candidate for record in first.loops]
    # Lie about two candidates: one answer inconsistent between the two orders (caught by the
    # forward-backward check), one consistent but wrong by 4 m (caught by GNC in the graph).
    inconsistent, wrong = loops[2], loops[4]
    lies = {
        ((inconsistent.robot_a, inconsistent.frame_a), (inconsistent.robot_b, inconsistent.frame_b)): se3_from_vec6([1, 0, 0, 0, 0, 0]),
        ((wrong.robot_a, wrong.frame_a), (wrong.robot_b, wrong.frame_b)): se3_from_vec6([4, 0, 2, 0, 0.15, 0]),
    }

    inconsistent_key, wrong_key = lies

    class HalfLying(TrueEstimator):
        """Lies in one order only about the pairs in ``one_way`` (and both ways about ``lie_about``)."""

        def __init__(self, one_way, lie_about=None):
            super().__init__(truth, lie_about)
            self.one_way = one_way

        def __call__(self, img_a, img_b):
            key = (untoken(img_a), untoken(img_b))
            if key in self.one_way:
                return lies[key]
            return super().__call__(img_a, img_b)

    server = merge_offline(robots, token, HalfLying({inconsistent_key}, {wrong_key: lies[wrong_key]}))
    by_key = {record.candidate.key: record for record in server.loops}
    caught = by_key[inconsistent.key]
    assert caught.status is LoopStatus.REJECTED and caught.reason == "verification: forward-backward"
    assert caught.verification.fb_translation_m > ServerConfig().verify.max_fb_translation_m
    outlier = by_key[wrong.key]
    assert outlier.status is LoopStatus.OUTLIER and outlier.weight == 0.0 and outlier.verification.accepted
    assert server.summary()["inter_robot_loops_rejected"] == 2
    # The outlier does not move the map: compare with a run in which verification stops it.
    without = merge_offline(robots, token, HalfLying({inconsistent_key, wrong_key}))
    assert {record.candidate.key: record for record in without.loops}[wrong.key].status is LoopStatus.REJECTED
    for name in NAMES:
        shift = np.linalg.norm(server.common_trajectory(name)[:, :3, 3] - without.common_trajectory(name)[:, :3, 3], axis=1)
        assert shift.max() < 1e-3, (name, shift.max())


def test_message_flow_requests_images_and_keeps_none(scene):
    truth, robots = scene
    estimator = TrueEstimator(truth)
    server = MapServer(estimator)
    r0, r1 = robots["R0"], robots["R1"]
    steps = {name: np.linalg.inv(run.origin_from_cam[:-1]) @ run.origin_from_cam[1:] for name, run in robots.items()}
    for name in NAMES:  # odometry first, out of order: the trajectory grows over the contiguous prefix
        for frame in [0] + list(range(400, 0, -1)):
            server.on_odometry(name, frame, np.eye(4) if frame == 0 else steps[name][frame - 1], frame / 10)
    assert len(server.trajectory("R0")) == 401
    np.testing.assert_allclose(server.trajectory("R1"), r1.origin_from_cam[:401], atol=1e-9)
    with pytest.raises(ValueError, match="received twice"):
        server.on_odometry("R0", 5, np.eye(4), 0.5)
    assert server.on_image("R0", 0, token("R0", 0)) == [] and server.unrequested_images == 1

    requests = []
    for row in range(len(r1.code_frames)):  # robot 1 first: its frame f is robot 0's frame f + 302
        if r1.code_frames[row] <= 400:
            requests += server.on_code("R1", int(r1.code_frames[row]), r1.codes[row])
    assert requests == []
    for row in range(len(r0.code_frames)):
        frame = int(r0.code_frames[row])
        if frame > 400:
            break
        new = server.on_code("R0", frame, r0.codes[row])
        if new:
            requests = new
            break
    assert {(r.robot, r.frame) for r in requests} == {tuple(key) for key in server.loops[-1].needs}
    assert server.pending_count() == 1 and estimator.calls == 0
    first, second = requests
    assert server.on_image(first.robot, first.frame, token(first.robot, first.frame)) == []
    assert server.held_images() == {(first.robot, first.frame)}
    updates = server.on_image(second.robot, second.frame, token(second.robot, second.frame))
    assert estimator.calls == 2 and server.held_images() == set() and server.pending_count() == 0
    assert [u.robot for u in updates] == ["R0", "R1"] and all(u.version == 1 for u in updates)
    np.testing.assert_allclose(updates[0].common_from_robot_origin, np.eye(4), atol=1e-6)
    assert updates[1].common_from_cam.shape == (len(updates[1].keyframes), 4, 4)
    # A robot that stops answering: its pending candidates are dropped and nothing is held.
    before = len(server.loops)
    for row in range(len(r0.code_frames)):
        frame = int(r0.code_frames[row])
        if server.pending_count() or frame > 400:
            break
        if frame > server.loops[-1].candidate.frame_a:
            pending = server.on_code("R0", frame, r0.codes[row])
            if pending:
                server.on_image(pending[0].robot, pending[0].frame, token(pending[0].robot, pending[0].frame))
    assert len(server.loops) > before and server.pending_count() == 1 and len(server.held_images()) == 1
    assert server.cancel_pending("R1", reason="R1 timed out") == 1
    assert server.pending_count() == 0 and server.held_images() == set()
    assert server.loops[-1].status is LoopStatus.DROPPED and server.loops[-1].reason == "R1 timed out"
    # New odometry after the optimisation is chained onto the corrected poses.
    server.on_odometry("R1", 401, steps["R1"][400], 40.1)
    assert server.common_trajectory("R1").shape == (402, 4, 4)


def test_pending_candidates_are_bounded(scene):
    truth, robots = scene
    server = merge_offline(robots, lambda robot, frame: token(robot, frame), TrueEstimator(truth), ServerConfig(max_pending=0))
    assert server.loops and all(record.status is LoopStatus.DROPPED for record in server.loops)
    assert server.map is None and server.held_images() == set()


def test_offline_input_is_checked(scene):
    truth, robots = scene
    bad = {"R0": RobotInput(robots["R0"].origin_from_cam, robots["R0"].codes, robots["R0"].code_frames + 10_000)}
    with pytest.raises(ValueError, match="robot 'R0'"):
        merge_offline(bad, token, TrueEstimator(truth))
    with pytest.raises(ValueError, match="anchor"):
        merge_offline(robots, token, TrueEstimator(truth), ServerConfig(anchor="R7"))


def test_a_neighbouring_candidate_reuses_a_cached_image():
    """Three robots on one square: the third pass of a place is matched against an image the
    server fetched for the second pass; with the cache it is not asked for again."""
    import threading
    from collections import Counter

    from dslam.server.loops import LoopWorkerConfig, make_loop_runner

    names = ("R0", "R1", "R2")
    rng = np.random.default_rng(3)
    route = polyline_route(SQUARE)[:-1]
    truth = {"R0": route, "R1": np.roll(route, -302, axis=0), "R2": np.roll(route, -150, axis=0)}
    model = PlaceCodeModel.random(rng)
    odometry = {name: drifting_odometry(poses, rng) for name, poses in truth.items()}
    codes = {name: model.codes(poses[::EVERY], rng) for name, poses in truth.items()}

    def tokens(robot: str, frame: int) -> np.ndarray:
        return np.array([[[names.index(robot), frame // 256, frame % 256]]], dtype=np.uint8)

    def estimate(image_a, image_b):
        (a, fa), (b, fb) = ((names[int(i[0, 0, 0])], int(i[0, 0, 1]) * 256 + int(i[0, 0, 2])) for i in (image_a, image_b))
        return relative_se3(truth[a][fa], truth[b][fb])

    def run(cache: int):
        server = MapServer(estimate, ServerConfig(image_cache_per_robot=cache))
        asked: Counter = Counter()

        def fetch(robot, frame):
            asked[(robot, frame)] += 1
            return tokens(robot, frame)

        runner = make_loop_runner(server, threading.RLock(), fetch, lambda updates: None, LoopWorkerConfig(mode="inline"))
        for t in range(len(route)):
            for name in names:
                step = np.eye(4) if t == 0 else np.linalg.solve(odometry[name][t - 1], odometry[name][t])
                server.add_odometry(name, t, step, t / 10)
                if t % EVERY == 0:
                    for request in server.on_code(name, t, codes[name][t // EVERY]):
                        runner.submit_fetch(request.robot, request.frame)
                    assert all(len([k for k in server.cached_images() if k[0] == r]) <= cache for r in names)
        return server, asked, runner.stats()

    without, asked_without, _ = run(0)
    with_cache, asked_with, stats = run(8)
    assert without.summary()["loops_by_status"] == with_cache.summary()["loops_by_status"]
    assert with_cache.summary()["loops_by_status"]["verified"] == len(with_cache.loops) >= 20
    hits = with_cache.summary()["image_cache"]["hits"]
    assert hits >= 1 and stats["images_from_memory"] == hits
    # Each hit is one request saved, and no image is asked for more often than without the cache
    # (an image asked for twice with it was evicted between two passes far apart in time).
    assert sum(asked_with.values()) + hits == sum(asked_without.values())
    assert set(asked_with) == set(asked_without) and all(asked_with[k] <= asked_without[k] for k in asked_with)
    assert with_cache.held_images() == set() and len(with_cache.cached_images()) == 3 * 8


def test_reads_from_a_frame_on_are_the_tails_of_the_full_reads(scene):
    """``trajectory``/``timestamps``/``code_frames`` with ``start`` (what the live view copies at
    each update) and ``common_trajectory``, which stacks only the frames after the last
    optimisation, against the full reads."""
    truth, robots = scene
    server = merge_offline(robots, token, TrueEstimator(truth))
    for name in NAMES:
        np.testing.assert_array_equal(server.trajectory(name, start=250), server.trajectory(name)[250:])
        np.testing.assert_array_equal(server.timestamps(name, start=250), server.timestamps(name)[250:])
        assert server.code_frames(name, start=7) == server.code_frames(name)[7:]
        assert server.trajectory(name, start=server.frames_received(name)).shape == (0, 4, 4)
    done = server.frames_received("R1")
    step = se3_from_vec6([0.5, 0, 1.0, 0, 0.02, 0])
    for frame in range(done, done + 12):  # odometry after the last optimisation: chained onto its last pose
        server.on_odometry("R1", frame, step, frame / 10)
    raw, corrected = server.trajectory("R1"), server.map.common_from_cam["R1"]
    assert len(corrected) == done and server.frames_received("R1") == done + 12
    chained = corrected[-1] @ np.linalg.inv(raw[done - 1]) @ raw[done:]
    np.testing.assert_allclose(server.common_trajectory("R1"), np.concatenate([corrected, chained]), atol=1e-9)
    np.testing.assert_array_equal(server.common_trajectory("R0"), server.map.common_from_cam["R0"])
