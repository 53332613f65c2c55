"""dslam.server.loops: loop verification and optimisation beside the message path.

The synthetic two-robot scene of ``test_server_merge`` (token images, a true estimator) is fed
the way the server node feeds it: odometry and codes under the lock, image fetches handed to the
runner. The inline runner must reproduce ``merge_offline`` exactly; the thread and process
workers must decide every candidate the same way and end on the same map after ``drain`` and a
last optimisation; the lock must be free while a verification or an optimisation runs.
"""
from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from dslam.geometry import se3_inverse
from dslam.server import LoopStatus, MapServer, ServerConfig, merge_offline
from dslam.server.loops import InlineLoops, LoopMode, LoopWorker, LoopWorkerConfig, make_loop_runner
from dslam.server.merge import GraphProblem
from test_server_merge import NAMES, TrueEstimator, scene, token  # noqa: F401 - scene is a fixture

WAIT_S = 60.0
#: No candidate dropped for being one too many: the outcome must not depend on timing.
ROOMY = ServerConfig(max_pending=10_000)


def feed(server: MapServer, runner, lock: threading.RLock, robots, start: int = 0, until=None) -> int:
    """What ServerNode._handle does, frame by frame for every robot (merge_offline's order),
    from frame ``start``; stops after the first frame at which ``until()`` holds. Returns the
    next frame to feed."""
    steps = {name: se3_inverse(run.origin_from_cam[:-1]) @ run.origin_from_cam[1:] for name, run in robots.items()}
    code_rows = {name: {int(f): row for row, f in enumerate(run.code_frames)} for name, run in robots.items()}
    count = max(len(run.origin_from_cam) for run in robots.values())
    for t in range(start, count):
        for name, run in robots.items():
            with lock:
                due = server.add_odometry(name, t, np.eye(4) if t == 0 else steps[name][t - 1], t / 10.0)
            if due:
                runner.request_optimisation()
            if t in code_rows[name]:
                with lock:
                    requests = server.on_code(name, t, run.codes[code_rows[name][t]])
                for request in requests:
                    runner.submit_fetch(request.robot, request.frame)
        if until is not None and until():
            return t + 1
    return count


def run_with(mode: LoopMode, truth, robots, config: ServerConfig = ROOMY, estimator=None, fetch=None):
    server = MapServer(estimator or TrueEstimator(truth), config)
    lock = threading.RLock()
    published: list = []
    runner = make_loop_runner(server, lock, fetch or token, published.extend, LoopWorkerConfig(mode=mode))
    try:
        feed(server, runner, lock, robots)
        assert runner.drain(WAIT_S)
        final = runner.optimise_now()
        stats = runner.stats()
    finally:
        runner.close()
    return server, published, final, stats


def decisions(server: MapServer) -> list[tuple]:
    return [(record.candidate.key, record.status, record.verification is not None) for record in server.loops]


@pytest.fixture(scope="module")
def inline_run(scene):
    truth, robots = scene
    return run_with(LoopMode.INLINE, truth, robots)


def test_inline_runner_is_the_offline_merge(scene):
    truth, robots = scene
    server, published, _, stats = run_with(LoopMode.INLINE, truth, robots, config=ServerConfig())
    offline = merge_offline(robots, token, TrueEstimator(truth))
    assert decisions(server) == decisions(offline)
    assert stats["mode"] == "inline" and stats["verifications"] == len(offline.loops) > 0
    assert server.version == offline.version  # both end with one fresh optimisation
    assert published and published[-1].version == offline.version - 1
    for name in NAMES:
        np.testing.assert_array_equal(server.common_trajectory(name), offline.common_trajectory(name))


@pytest.mark.parametrize("mode", [LoopMode.THREAD, LoopMode.PROCESS])
def test_worker_decides_and_merges_like_inline(scene, inline_run, mode):
    truth, robots = scene
    inline = inline_run[0]
    worker, published, final, stats = run_with(mode, truth, robots)
    assert decisions(worker) == decisions(inline)
    assert all(record.status is LoopStatus.VERIFIED for record in worker.loops)
    assert stats["mode"] == mode.value and stats["errors"] == [] and stats["verifications"] == len(inline.loops)
    assert 1 <= stats["optimisations"] <= len(inline.loops)  # loops verified together share an optimisation
    assert published and [u.robot for u in final] == ["R0", "R1"]
    assert worker.pending_count() == 0 and worker.held_images() == set()
    for name in NAMES:  # both final maps optimise all odometry and loops; only the warm start differs
        shift = np.linalg.norm(worker.common_trajectory(name)[:, :3, 3] - inline.common_trajectory(name)[:, :3, 3], axis=1)
        assert shift.max() < 1e-3, (name, shift.max())


def first_frames(robots, frames: int = 400):
    """The scene cut to its first ``frames`` frames (enough for the first candidates)."""
    from dslam.server import RobotInput

    out = {}
    for name, run in robots.items():
        keep = run.code_frames < frames
        out[name] = RobotInput(run.origin_from_cam[:frames], run.codes[keep], run.code_frames[keep])
    return out


def test_lock_is_free_while_a_candidate_is_verified(scene):
    truth, robots = scene
    release = threading.Event()
    entered = threading.Event()
    true = TrueEstimator(truth)

    def slow_estimator(img_a, img_b):
        entered.set()
        assert release.wait(WAIT_S)
        return true(img_a, img_b)

    server = MapServer(slow_estimator, ROOMY)
    lock = threading.RLock()
    runner = LoopWorker(server, lock, token, lambda updates: None, LoopWorkerConfig(mode=LoopMode.THREAD))
    try:
        feed(server, runner, lock, first_frames(robots))
        assert entered.wait(WAIT_S), "no candidate reached verification"
        assert not runner.idle() and not runner.drain(0.2)
        assert lock.acquire(timeout=5.0), "the worker holds the lock while the pose CNN runs"
        try:
            assert server.pending_count() >= 1  # the candidate in verification is still pending
            assert server.cancel_pending(reason="test") >= 0  # never drops the one being verified
        finally:
            lock.release()
        release.set()
        assert runner.drain(WAIT_S)
    finally:
        release.set()
        runner.close()
    verified = [record for record in server.loops if record.status is LoopStatus.VERIFIED]
    assert verified and all(record.verification is not None for record in verified)


def test_lock_is_free_while_the_graph_is_solved(scene, monkeypatch):
    truth, robots = scene
    release = threading.Event()
    entered = threading.Event()
    solve = GraphProblem.solve

    def slow_solve(problem):
        entered.set()
        assert release.wait(WAIT_S)
        return solve(problem)

    monkeypatch.setattr(GraphProblem, "solve", slow_solve)
    server = MapServer(TrueEstimator(truth), ROOMY)
    lock = threading.RLock()
    runner = LoopWorker(server, lock, token, lambda updates: None, LoopWorkerConfig(mode=LoopMode.THREAD))
    try:
        feed(server, runner, lock, first_frames(robots))
        assert entered.wait(WAIT_S), "no optimisation started"
        assert lock.acquire(timeout=5.0), "the worker holds the lock while GTSAM runs"
        try:
            version = server.version
            server.add_odometry("R0", 400, np.eye(4), 40.0)  # ingestion goes on meanwhile
        finally:
            lock.release()
        assert version == 0 and not runner.idle()
        release.set()
        assert runner.drain(WAIT_S)
    finally:
        release.set()
        runner.close()
    assert server.version >= 1 and server.map is not None and server.map.joined == ("R0", "R1")


def test_a_full_queue_drops_candidates_never_blocks(scene):
    truth, robots = scene
    release = threading.Event()

    def slow_fetch(robot, frame):
        assert release.wait(WAIT_S)
        return token(robot, frame)

    server = MapServer(TrueEstimator(truth), ROOMY)
    lock = threading.RLock()
    runner = LoopWorker(server, lock, slow_fetch, lambda updates: None,
                        LoopWorkerConfig(mode=LoopMode.THREAD, queue_size=2))
    try:
        feed(server, runner, lock, robots)  # returns although the worker is stuck on its first fetch
        assert runner.queue_depth() <= 2
        dropped = [record for record in server.loops if record.reason == "loop worker queue full"]
        assert dropped and all(record.status is LoopStatus.DROPPED for record in dropped)
        assert runner.stats()["dropped_queue_full"] == len(dropped)
        release.set()
        assert runner.drain(WAIT_S)
    finally:
        release.set()
        runner.close()
    assert server.pending_count() == 0 and server.held_images() == set()


def test_failures_drop_candidates_and_the_worker_goes_on(scene):
    truth, robots = scene
    robots = first_frames(robots, 450)
    true = TrueEstimator(truth)
    broken = {"calls": 0}

    def flaky_estimator(img_a, img_b):
        broken["calls"] += 1
        if broken["calls"] == 1:
            raise RuntimeError("the pose CNN fell over")
        return true(img_a, img_b)

    probe = merge_offline(robots, token, TrueEstimator(truth), ROOMY)
    never_sent = probe.loops[1].needs[1]  # the second candidate: its second image never comes

    def fetch(robot, frame):
        return None if (robot, frame) == never_sent else token(robot, frame)

    server = MapServer(flaky_estimator, ROOMY)
    lock = threading.RLock()
    runner = LoopWorker(server, lock, fetch, lambda updates: None, LoopWorkerConfig(mode=LoopMode.THREAD))
    try:
        # up to the second candidate, then let the worker fail on both; the candidates after it must go through
        next_frame = feed(server, runner, lock, robots, until=lambda: len(server.loops) >= 2)
        assert runner.drain(WAIT_S)
        feed(server, runner, lock, robots, start=next_frame)
        assert runner.drain(WAIT_S)
        stats = runner.stats()
    finally:
        runner.close()
    reasons = [record.reason for record in server.loops]
    assert reasons[0] == "verification failed: RuntimeError"
    assert reasons[1] == f"robot {never_sent[0]} did not send frame {never_sent[1]}"
    assert stats["fetches_failed"] >= 1  # again if a later candidate needs the same image
    assert any("the pose CNN fell over" in error for error in stats["errors"])
    assert len(server.loops) > 2 and any(record.status is LoopStatus.VERIFIED for record in server.loops[2:])
    assert server.pending_count() == 0 and runner.idle()


def test_config_is_checked():
    with pytest.raises(ValueError, match="queue_size"):
        LoopWorkerConfig(queue_size=0)
    with pytest.raises(ValueError, match="nice_increment"):
        LoopWorkerConfig(nice_increment=20)
    with pytest.raises(ValueError, match="'fast'"):
        LoopWorkerConfig(mode="fast")
    assert LoopWorkerConfig(mode="thread").mode is LoopMode.THREAD
    with pytest.raises(ValueError, match="inline"):
        LoopWorker(MapServer(lambda a, b: np.eye(4)), threading.RLock(), token, lambda u: None,
                   LoopWorkerConfig(mode=LoopMode.INLINE))
    assert isinstance(make_loop_runner(MapServer(lambda a, b: np.eye(4)), threading.RLock(), token, lambda u: None,
                                       LoopWorkerConfig(mode="inline")), InlineLoops)


SERVER_WITH_WORKER = """
import threading, time, numpy as np
from dslam.server.merge import MapServer
from dslam.server.loops import LoopWorker, LoopWorkerConfig
worker = LoopWorker(MapServer(lambda a, b: np.eye(4)), threading.RLock(), lambda r, f: None, lambda u: None,
                    LoopWorkerConfig(mode="process"))
worker.drain(60)
print("ready", flush=True)
time.sleep(300)
"""


def children_of(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:  # field 4 of /proc/PID/stat: the parent
            found.append(int(stat.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_optimiser_process_ends_with_a_killed_server():
    import subprocess
    import sys
    import time

    server = subprocess.Popen([sys.executable, "-c", SERVER_WITH_WORKER], stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + WAIT_S
        while not children_of(server.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        children = children_of(server.pid)
        assert children, "the process mode started no optimiser process"
    finally:
        server.kill()
        server.wait()
    deadline = time.monotonic() + 10.0
    while any(Path(f"/proc/{child}").exists() for child in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [child for child in children if Path(f"/proc/{child}").exists()]
    for child in left:  # do not leave them behind even when the test fails
        os.kill(child, signal.SIGKILL)
    assert not left, f"processes {left} outlived their server"
