"""A team without a dedicated server (:mod:`dslam.team`): the election rule on its own, the replica
of the store, and three protocol-level robots as processes (each with its Zenoh router) through a
SIGKILLed host and a partitioned robot.

What the process tests assert: every robot is released, the final host's store holds every
odometry frame and every place code of every robot, every robot is in the merged map, the
merged map's ATE (against the scene's truth, no alignment: the map is in robot r0's first camera
frame) is within 5 % (+ 5 cm) of the undisturbed run's, and everything a robot saw acknowledged
before the host was killed is in the copy the standby took over from.
"""
from __future__ import annotations

import json
import re
import signal
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from dslam.comm import ReplicaBatch, TeamStatus
from dslam.comm.transport import free_tcp_port
from dslam.server.replica import JournalingStore, ReplicaReceiver, ReplicaSender
from dslam.server.store import RobotProgressRow, ServerStore, restore_map_server
from dslam.server.merge import ServerConfig
from dslam.team import Election, TeamConfig
from dslam.team_robot import LoopbackTeam, ProtocolScene
from test_node_support import node_assets  # noqa: F401 - a fixture

TEAM = ("r0", "r1", "r2")
FRAMES = 200
CODE_PERIOD = 5
TIMEOUT_S = 2.0
RUN_TIMEOUT_S = 90.0
PARTITION_S = 30.0  # the partition: longer than Zenoh's 10 s lease, so every session to r2 is closed


# ---------------------------------------------------------------------------------------------
# the rule


def status(robot, term=0, host=None, standby=None, hosting=False, stream=0, index=0, complete=False):
    return TeamStatus(robot=robot, term=term, host=host, standby=standby, hosting=hosting, replica_stream=stream,
                      replica_index=index, replica_complete=complete)


def election(robot, tmp_path, now=0.0, **kw):
    return Election(TeamConfig(robot=robot, members=TEAM, out_dir=tmp_path, timeout_s=TIMEOUT_S, **kw), now)


def never(*_):
    return False


def test_start_elects_the_first_member_once_everyone_is_heard(tmp_path):
    e0, e1 = election("r0", tmp_path), election("r1", tmp_path)
    assert e0.step(0.1, never) is None  # nobody heard yet, the wait is not over
    for e, others in ((e0, ("r1", "r2")), (e1, ("r0", "r2"))):
        for robot in others:
            e.heard(status(robot), 0.2)
    assert e0.step(0.3, never) == "elected" and (e0.term, e0.host, e0.standby) == (1, "r0", "r1")
    assert e1.step(0.3, never) is None and (e1.term, e1.host) == (1, "r0")


def test_no_host_without_a_quorum(tmp_path):
    e2 = election("r2", tmp_path)
    assert e2.step(10.0, never) is None and e2.term == 0  # alone: 1 of 3
    e2.heard(status("r1"), 10.0)
    assert e2.step(10.1, never) is None and (e2.term, e2.host) == (1, "r1")  # r0 silent past T: r1 is first alive


def test_the_standby_takes_over_after_T_from_its_copy_only(tmp_path):
    e1, e2 = election("r1", tmp_path), election("r2", tmp_path)
    for e in (e1, e2):
        e.heard(status("r0", 1, "r0", "r1", hosting=True, stream=3), 1.0)
        e.heard(status("r2" if e is e1 else "r1", 1, "r0"), 1.0)
    holds = lambda host, term, stream: (host, term, stream) == ("r0", 1, 3)  # noqa: E731
    for e in (e1, e2):
        e.heard(status("r2" if e is e1 else "r1", 1, "r0"), 1.0 + TIMEOUT_S)
    assert e1.step(1.0 + TIMEOUT_S - 0.1, holds) is None  # the host was heard less than T ago
    assert e2.step(1.0 + TIMEOUT_S + 0.1, holds) is None  # not the standby
    assert e1.step(1.0 + TIMEOUT_S + 0.1, never) is None  # the standby without a complete copy
    assert e1.step(1.0 + TIMEOUT_S + 0.1, holds) == "takeover"
    assert (e1.term, e1.host, e1.standby) == (2, "r1", "r2")
    e2.heard(status("r1", 2, "r1", "r2", hosting=True, stream=1), 3.2)
    assert (e2.term, e2.host, e2.standby) == (2, "r1", "r2")


def test_a_returning_member_follows_the_host_in_office(tmp_path):
    e0 = election("r0", tmp_path, now=50.0)  # r0 restarted: the team runs under r1 in term 2
    e0.heard(status("r2", 2, "r1", "r2", stream=1, index=9, complete=True), 50.1)
    e0.heard(status("r1", 2, "r1", "r2", hosting=True, stream=1), 50.1)
    assert e0.step(50.2, never) is None and (e0.term, e0.host) == (2, "r1")


def test_a_restarted_host_does_not_host_again(tmp_path):
    e0 = election("r0", tmp_path, now=50.0)  # r0 restarted before its standby took over
    e0.heard(status("r2", 1, "r0"), 50.05)
    e0.heard(status("r1", 1, "r0", stream=2, index=40, complete=True), 50.1)
    assert e0.step(50.2, never) is None and (e0.term, e0.host) == (1, "r0")


def test_team_config_is_checked(tmp_path):
    with pytest.raises(ValueError, match="not in the team"):
        TeamConfig(robot="r9", members=TEAM, out_dir=tmp_path)
    with pytest.raises(ValueError, match="twice"):
        TeamConfig(robot="r0", members=("r0", "r0"), out_dir=tmp_path)
    with pytest.raises(ValueError, match="status_every_s"):
        TeamConfig(robot="r0", members=TEAM, out_dir=tmp_path, timeout_s=0.1)
    with pytest.raises(ValueError, match="quorum"):
        TeamConfig(robot="r0", members=TEAM, out_dir=tmp_path, quorum=4)


# ---------------------------------------------------------------------------------------------
# the replica


def test_the_copy_holds_what_the_host_committed_and_rebuilds_its_map(tmp_path):
    scene = ProtocolScene(robots=2, frames=120, seed=4)
    sender = ReplicaSender("r0", term=1, max_batch_bytes=4096)
    receiver = ReplicaReceiver(tmp_path / "copy" / "server.sqlite")
    wire: list[ReplicaBatch] = []
    host = JournalingStore(tmp_path / "host" / "server.sqlite", on_commit=lambda store, ops: wire.extend(
        sender.on_commit(store, ops)))
    rng = np.random.default_rng(0)
    for frame in range(60):  # before the standby: only the snapshot will carry these
        for k, robot in enumerate(("r0", "r1")):
            host.add_odometry(robot, frame, frame + 1, 0.05 * frame, scene.motions[k][frame], keyframe=frame % 3 == 0)
            if frame % 5 == 0:
                host.add_code(robot, frame, 1000 + frame, scene.codes[k][frame // 5])
    host.save_progress("r0", RobotProgressRow(60, {62, 64}, None, 1))
    host.commit()
    assert wire == []  # no standby yet
    sender.follow("r1")
    host.commit()  # the snapshot
    for frame in range(60, 120):
        for k, robot in enumerate(("r0", "r1")):
            host.add_odometry(robot, frame, frame + 1, 0.05 * frame, scene.motions[k][frame])
        if frame % 5 == 0:
            host.add_code("r1", frame, 1000 + frame, scene.codes[1][frame // 5])
        host.save_progress("r1", RobotProgressRow(frame + 1, set(), None, 0))
        host.commit()
    assert wire[0].reset and sum(b.snapshot_end for b in wire) == 1 and len(wire) > 10
    order = list(rng.permutation(len(wire)))  # out of order, with duplicates: applied in order all the same
    for i in order + order:  # the second round: the resends of what was dropped before the reset came
        receiver.on_batch(wire[i], "r0", 1)
    assert receiver.index == wire[-1].seq and receiver.holds("r0", 1, sender.stream)
    assert sender.confirmed_seq("r1") == 0  # nothing confirmed: nothing may be acknowledged
    sender.on_confirmed("r1", 1, sender.stream, receiver.index, True)
    assert sender.confirmed_seq("r1") == 120 and sender.confirmed_seq("r0") == 60 and sender.unconfirmed() == 0
    receiver.close()
    host.close()
    with ServerStore(tmp_path / "host" / "server.sqlite") as a, ServerStore(tmp_path / "copy" / "server.sqlite") as b:
        for name in ("inputs", "progress", "cameras", "keyframe_frames", "loops"):
            left, right = getattr(a, name)(), getattr(b, name)()
            if name == "inputs":
                left = [(i.kind, i.robot, i.frame, i.seq, i.time_s, i.value.tobytes()) for i in left]
                right = [(i.kind, i.robot, i.frame, i.seq, i.time_s, i.value.tobytes()) for i in right]
            elif name == "progress":
                left, right = {r: vars(v) for r, v in left.items()}, {r: vars(v) for r, v in right.items()}
            assert left == right, name
        maps = [restore_map_server(s, lambda x, y: np.eye(4), ServerConfig(anchor="r0")) for s in (a, b)]
    assert np.array_equal(maps[0].trajectory("r1"), maps[1].trajectory("r1"))


def test_a_standby_that_lost_its_copy_gets_a_new_stream(tmp_path):
    """A standby restarted quicker than T reports an empty copy of no stream: the host must not wait
    for it to confirm the old stream (it never will), it sends a new snapshot."""
    sender = ReplicaSender("r0", term=1)
    host = JournalingStore(tmp_path / "host.sqlite", on_commit=lambda store, ops: wire.extend(sender.on_commit(store, ops)))
    wire: list[ReplicaBatch] = []
    sender.follow("r1")
    host.add_odometry("r2", 0, 1, 0.0, np.eye(4))
    host.save_progress("r2", RobotProgressRow(1, set(), None, 0))
    host.commit()
    receiver = ReplicaReceiver(tmp_path / "copy.sqlite")
    assert all(receiver.on_batch(b, "r0", 1) for b in wire)
    assert not sender.on_confirmed("r1", 1, *receiver.state())
    assert sender.confirmed_seq("r2") == 1 and sender.stream == 1
    assert not sender.on_confirmed("r1", 1, 1, receiver.index, True)  # the same confirmation again: nothing new
    assert not sender.on_confirmed("r1", 1, 1, receiver.index - 1, False)  # a stale status (sent before): no restart
    assert sender.stream == 1 and sender.confirmed_seq("r2") == 1
    receiver.close()
    restarted = ReplicaReceiver(tmp_path / "copy.sqlite")  # the standby's process again: no stream, no copy
    assert sender.on_confirmed("r1", 1, *restarted.state())
    assert sender.stream == 2 and sender.confirmed_seq("r2") == 0 and sender.snapshot_wanted()
    assert not sender.on_confirmed("r1", 1, *restarted.state())  # once: now it waits for the new snapshot
    wire.clear()
    host.commit()
    assert wire and wire[0].reset and wire[-1].snapshot_end and wire[0].stream == 2
    assert all(restarted.on_batch(b, "r0", 1) for b in wire)
    sender.on_confirmed("r1", 1, *restarted.state())
    assert sender.confirmed_seq("r2") == 1 and sender.to_dict()["restarted"] == 1
    restarted.close()
    host.close()


class InProcessStandby:
    """A node's replication whose standby is in this process: every batch applied and confirmed as
    soon as it is made (a ``Replication`` of :mod:`dslam.server.node`)."""

    def __init__(self, path: Path) -> None:
        self.sender = ReplicaSender("r0", term=1)
        self.receiver = ReplicaReceiver(path)
        self.sender.follow("r1")

    def on_commit(self, store, ops) -> None:
        for batch in self.sender.on_commit(store, ops):
            self.receiver.on_batch(batch, "r0", 1)
        self.sender.on_confirmed("r1", 1, *self.receiver.state())

    def wants_commit(self) -> bool:
        return self.sender.snapshot_wanted()

    def ack_limit(self, robot: str) -> int:
        return self.sender.confirmed_seq(robot)


def test_a_resume_answer_waiting_for_the_copy_lets_a_new_snapshot_out(tmp_path):
    """The worker waiting for the standby to hold a robot (a resume answer) must itself make the
    snapshot a new stream waits for (it is made on the worker's commit): else it waits its whole
    timeout (measured: a restarted standby stalled every robot's acknowledgements for 11 s)."""
    from dslam.comm import Odometry
    from dslam.comm.transport import TransportConfig
    from dslam.server.node import ServerNode, ServerNodeConfig

    standby = InProcessStandby(tmp_path / "copy.sqlite")
    config = ServerNodeConfig(transport=TransportConfig.listening(free_tcp_port()), out_dir=tmp_path / "host",
                              expect_robots=1, server=ServerConfig(anchor="r1"))
    node = ServerNode(config, lambda a, b: np.eye(4), replication=standby)
    try:
        for seq in range(1, 4):
            node._enqueue(Odometry(robot="r1", seq=seq, frame=seq - 1, cam_prev_from_cam=np.eye(4)), "dslam/robot/r1/odom")
        while node.step(wait_s=0.1):
            pass
        assert standby.ack_limit("r1") == 3
        assert standby.sender.on_confirmed("r1", 1, 0, 0, False)  # the standby restarted: a new stream
        assert standby.ack_limit("r1") == 0 and standby.wants_commit()
        started = time.monotonic()
        assert node._replicated(3.0, "r1")
        assert time.monotonic() - started < 1.0 and standby.ack_limit("r1") == 3
    finally:
        node.stop()
        node.transport.close()
        standby.receiver.close()


def test_a_batch_that_cannot_be_applied_is_rolled_back_and_named(tmp_path):
    receiver = ReplicaReceiver(tmp_path / "server.sqlite")
    good = ReplicaBatch(robot="r0", seq=1, term=1, stream=1, reset=True, snapshot_end=True,
                        ops=[["odometry", "r1", 0, 1, 0.0, np.eye(4).ravel().tolist(), False]])
    assert receiver.on_batch(good, "r0", 1)
    again = ReplicaBatch(robot="r0", seq=2, term=1, stream=1, ops=[
        ["odometry", "r1", 1, 2, 0.1, np.eye(4).ravel().tolist(), False],
        ["odometry", "r1", 0, 3, 0.0, np.eye(4).ravel().tolist(), False]])  # frame 0 twice: refused by the store
    assert not receiver.on_batch(again, "r0", 1)
    assert receiver.index == 1 and "op 1 (odometry" in receiver.errors[0]
    assert not receiver.on_batch(ReplicaBatch(robot="r2", seq=2, term=1, stream=1), "r0", 1)  # not the host
    receiver.close()
    with ServerStore(tmp_path / "server.sqlite") as store:
        assert store.odometry_frames("r1").tolist() == [0]  # the refused batch left nothing


# ---------------------------------------------------------------------------------------------
# three robot processes


class Team(LoopbackTeam):
    """Three ``python -m dslam.team_robot`` processes on loopback, each with its router."""

    def __init__(self, root: Path, credentials: dict[str, Path] | None = None) -> None:
        """``credentials``: each robot's team credentials (then its links are mutual TLS)."""
        super().__init__(root, TEAM, ("--frames", str(FRAMES), "--team-timeout", str(TIMEOUT_S)), credentials)

    def wait(self, timeout_s: float = RUN_TIMEOUT_S) -> dict[str, int]:
        return super().wait(timeout_s)

    def wait_for(self, name: str, pattern: str, timeout_s: float = 30.0) -> re.Match:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            match = re.search(pattern, self.log(name)) if (self.root / name).is_file() else None
            if match:
                return match
            time.sleep(0.05)
        raise AssertionError(f"{name}: no {pattern!r} within {timeout_s} s:\n{self.log(name)[-3000:]}")

    def robot_report(self, robot: str) -> dict:
        return json.loads((self.root / robot / "robot.json").read_text())

    def final_host(self) -> Path:
        hosts = [self.root / r / "host" for r in TEAM if (self.root / r / "host" / "summary.json").is_file()
                 and json.loads((self.root / r / "host" / "summary.json").read_text())["frames"]]
        finished = [h for h in hosts if all(f"robot_{r}_merged.txt" in {p.name for p in h.iterdir()} for r in TEAM)]
        assert finished, f"no host wrote a merged map of every robot ({hosts})"
        return max(finished, key=lambda h: (h / "summary.json").stat().st_mtime)


def log_time(line_match: re.Match, text: str) -> float:
    """The UNIX time of the log line holding ``line_match``."""
    start = text.rfind("\n", 0, line_match.start()) + 1
    stamp = text[start:start + 23]
    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp()


def merged_ate_m(host: Path, scene: ProtocolScene) -> tuple[float, dict[str, float]]:
    """RMSE (m) of the merged positions against the truth in r0's first camera frame, and per robot."""
    from dslam.data.trajectory import read_kitti_poses

    errors, per_robot = [], {}
    for k, robot in enumerate(TEAM):
        merged = read_kitti_poses(host / f"robot_{robot}_merged.txt").poses[:, :3, 3]
        truth = scene.truth_in_common(k)[:, :3, 3]
        error = np.linalg.norm(merged - truth, axis=1)
        errors.append(error)
        per_robot[robot] = float(np.sqrt(np.mean(error ** 2)))
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2))), per_robot


def check_complete(host: Path) -> dict:
    summary = json.loads((host / "summary.json").read_text())
    with ServerStore(host / "server.sqlite") as store:
        for robot in TEAM:
            assert store.odometry_frames(robot).tolist() == list(range(FRAMES)), robot
            assert store.code_frames(robot).tolist() == list(range(0, FRAMES, CODE_PERIOD)), robot
    assert sorted(summary["joined"]) == list(TEAM)
    assert summary["internal_errors"] == [] and summary["handler_errors"] == []
    return summary


SCENE = ProtocolScene(robots=len(TEAM), frames=FRAMES, seed=0)


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    team = Team(tmp_path_factory.mktemp("team-undisturbed"))
    try:
        for robot in TEAM:
            team.start(robot)
        assert team.wait() == {r: 0 for r in TEAM}, team.log("r0.log")[-3000:]
    finally:
        team.stop()
    host = team.final_host()
    assert host == team.root / "r0" / "host"  # the first member hosted throughout
    summary = check_complete(host)
    ate, per_robot = merged_ate_m(host, SCENE)
    print(f"undisturbed: merged ATE {ate:.3f} m {per_robot}, {summary['inter_robot_loops_verified']} inter-robot loops")
    return {"ate": ate, "team": team}


@pytest.fixture(scope="module")
def team_credentials(tmp_path_factory):
    """The team's credentials (mutual TLS, access control), or None where openssl is missing."""
    from dslam.comm.auth import TlsUnavailableError
    from dslam.comm.team_auth import generate_team_credentials

    try:
        return generate_team_credentials(tmp_path_factory.mktemp("team-credentials"), TEAM)
    except TlsUnavailableError:
        return None


def test_host_killed_mid_run_the_standby_takes_over(tmp_path, undisturbed, team_credentials):
    """With the team's credentials on (mutual TLS between the routers, the team's access control on
    each): the path without them is the other process tests'."""
    credentials = team_credentials
    login = "open (no openssl)" if credentials is None else "mutual TLS and the team's access control"
    team = Team(tmp_path, credentials)
    try:
        for robot in TEAM:
            team.start(robot)
        team.wait_for("r0.log", r"hosting \{'term': 1")
        team.wait_for("r1.log", r"copy complete")
        time.sleep(FRAMES / 20.0 / 2)  # half the run
        killed_at = time.time()
        team.processes["r0"].send_signal(signal.SIGKILL)
        team.processes["r0"].wait()
        took_over = team.wait_for("r1.log", r"hosting \{'term': 2, 'from_copy': True.*")
        takeover_at = log_time(took_over, team.log("r1.log"))
        team.start("r0", log_name="r0_restarted.log")  # the killed robot comes back and catches up
        codes = team.wait()
    finally:
        team.stop()
    assert codes == {r: 0 for r in TEAM}, team.log("r1.log")[-3000:]
    host = team.final_host()
    assert host == tmp_path / "r1" / "host"
    summary = check_complete(host)
    assert summary["restored"] is not None
    restored = summary["restored"]["inputs"]["odometry"]
    # nothing acknowledged lost: every frame r1 and r2 saw acknowledged before the kill was in the copy
    for robot in ("r1", "r2"):
        report = team.robot_report(robot)
        before = max([seq for t, seq in report["acks"] if t < killed_at], default=0)
        acked = {f for seq, (kind, frames) in report["sent"].items() if int(seq) <= before and kind == "odometry"
                 for f in frames}
        assert len(acked) > 0 and restored[robot] >= max(acked) + 1, (robot, restored, max(acked))
    ate, per_robot = merged_ate_m(host, SCENE)
    takeover_s = takeover_at - killed_at
    gaps = {r: team.robot_report(r)["longest_ack_gap_s"] for r in ("r1", "r2")}
    print(f"host killed ({login}): takeover {takeover_s:.2f} s after the kill (T = {TIMEOUT_S} s), longest ack gap {gaps}, "
          f"merged ATE {ate:.3f} m (undisturbed {undisturbed['ate']:.3f}) {per_robot}")
    assert takeover_s <= TIMEOUT_S + 5.0
    assert ate <= 1.05 * undisturbed["ate"] + 0.05


def test_partitioned_robot_and_restarted_standby_catch_up(tmp_path, undisturbed):
    """Two faults in one run (one run of test time): r2's router closed for 30 s from frame 60
    (longer than Zenoh's 10 s lease: every session to r2 ends; r2 drives on, then waits); while it
    is cut off, the standby r1 SIGKILLed and started again at once with the same id and out dir (it
    resumes from the host's answer, the host streams it a new copy). r0 alone has no quorum while
    r1 is down: nothing is acknowledged then, nobody hosts but r0."""
    team = Team(tmp_path)
    try:
        for robot in TEAM:
            team.start(robot, *(("--partition-at", "60", "--partition-s", str(PARTITION_S)) if robot == "r2" else ()))
        team.wait_for("r0.log", r"hosting \{'term': 1")
        team.wait_for("r1.log", r"copy complete")
        time.sleep(FRAMES / 20.0 / 2)
        team.processes["r1"].send_signal(signal.SIGKILL)
        team.processes["r1"].wait()
        team.start("r1", log_name="r1_restarted.log")
        team.wait_for("r1_restarted.log", r"copy complete", timeout_s=60.0)
        codes = team.wait()
    finally:
        team.stop()
    assert codes == {r: 0 for r in TEAM}, team.log("r0.log")[-3000:]
    host = team.final_host()
    assert host == tmp_path / "r0" / "host"  # the host never changed; r2 alone never hosted
    assert "hosting" not in team.log("r2.log") and "hosting" not in team.log("r1_restarted.log")
    summary = check_complete(host)
    assert summary["replication"]["standby"] == "r1" and summary["replication"]["unconfirmed"] == 0
    with ServerStore(tmp_path / "r1" / "host" / "server.sqlite") as copy:  # the restarted standby's new copy
        for robot in TEAM:
            assert copy.odometry_frames(robot).tolist() == list(range(FRAMES)), robot
    cut = team.robot_report("r2")
    assert cut["partition"] is not None and cut["partition"]["end"] - cut["partition"]["start"] >= PARTITION_S
    assert cut["longest_ack_gap_s"] >= PARTITION_S and cut["resent"] > 0  # nothing acknowledged while cut off
    restarted = team.robot_report("r1")
    assert restarted["released"] and restarted["start_frame"] > 0  # it resumed, it did not start again from frame 0
    # r0's acknowledgements while it drives (its release waits for r2, cut off, so its last one comes late)
    r0 = team.robot_report("r0")
    gap_r0 = float(np.diff([t for t, seq in r0["acks"] if seq < r0["last_seq"]]).max())
    ate, per_robot = merged_ate_m(host, SCENE)
    print(f"r2 partitioned {PARTITION_S:.0f} s: longest ack gap {cut['longest_ack_gap_s']:.2f} s, resent {cut['resent']}; "
          f"standby r1 killed and restarted: resumed at frame {restarted['start_frame']}, r0's longest ack gap driving "
          f"{gap_r0:.2f} s; merged ATE {ate:.3f} m (undisturbed {undisturbed['ate']:.3f})")
    assert gap_r0 < TIMEOUT_S + 4.0  # not the resume timeout (10 s): nobody waits for it
    assert ate <= 1.05 * undisturbed["ate"] + 0.05


# ---------------------------------------------------------------------------------------------
# dslam agent --team


@pytest.mark.parametrize("extra, words", [
    (["--serve"], "exclude each other"),
    (["--fresh"], "exclude each other"),
    ([], "needs --listen"),
])
def test_team_agent_refuses_what_it_cannot_do(tmp_path, capsys, extra, words):
    from dslam.cli import main

    listen = [] if not extra else ["--listen", "tcp/127.0.0.1:1"]
    code = main(["agent", "--robot", "r0", "--team", "r0", "r1", "--sequence", str(tmp_path), *listen, *extra])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err


@pytest.mark.slow
def test_two_real_agents_elect_a_host_among_themselves(tmp_path, node_assets):  # noqa: F811
    """``dslam agent --team`` end to end, with the team's credentials (``dslam credentials --team``):
    mutual TLS between the two robots' routers, the team's access control on each."""
    from dslam.cli import main
    from test_node_support import CODE_GATE_OFF, SCENE_FRAMES, dslam_command, start, stop_all, wait_all

    if main(["credentials", "--team", "r0", "r1", "--out", str(tmp_path / "creds")]) != 0:
        pytest.skip("no team credentials here (openssl)")
    ports = [free_tcp_port(), free_tcp_port()]
    processes = []
    for i, robot in enumerate(("r0", "r1")):
        args = dslam_command(
            "agent", "--robot", robot, "--team", "r0", "r1", "--listen", f"tls/127.0.0.1:{ports[i]}",
            "--connect", f"tls/127.0.0.1:{ports[1 - i]}", "--credentials", str(tmp_path / "creds" / f"{robot}.json"),
            "--sequence", str(node_assets["scene"] / f"robot_{i}"),
            "--out", str(tmp_path / robot), "--backend", "torch", "--precision", "fp32", "--offline",
            "--pose-model", str(node_assets["drive_pose"]), "--allow-random-weights", "--n", "5", "--resend-after", "1.0",
            "--no-depth", "--code", "float16", *CODE_GATE_OFF)
        processes.append(start(args, tmp_path / f"{robot}.log"))
    try:
        assert wait_all(processes, 240.0) == [0, 0], (tmp_path / "r0.log").read_text()[-3000:]
    finally:
        stop_all(processes)
    host = tmp_path / "r0" / "team" / "host"  # the first robot of --team hosted, r1 kept the copy
    summary = json.loads((host / "summary.json").read_text())
    assert summary["replication"]["standby"] == "r1" and summary["replication"]["unconfirmed"] == 0
    with ServerStore(host / "server.sqlite") as store, ServerStore(tmp_path / "r1" / "team" / "host" / "server.sqlite") as copy:
        for robot in ("r0", "r1"):
            assert store.odometry_frames(robot).tolist() == list(range(SCENE_FRAMES))
            assert copy.odometry_frames(robot).tolist() == list(range(SCENE_FRAMES))
            assert copy.code_frames(robot).tolist() == store.code_frames(robot).tolist()
        assert len(copy.loops()) == len(store.loops())


def test_image_tags_survive_jpeg_on_grey_and_on_a_textured_base():
    import cv2

    from dslam.team_robot import IMAGE_SIZE, read_tag, tag_image

    rng = np.random.default_rng(0)
    textured = rng.integers(60, 200, (IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8)
    for base in (None, textured):
        image = tag_image(7, 123456, base)
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 75])
        assert ok and read_tag(cv2.imdecode(encoded, cv2.IMREAD_COLOR)) == (7, 123456)
    assert np.array_equal(textured[100:], tag_image(7, 123456, textured)[100:])  # only the tag rows change
    with pytest.raises(ValueError, match="base"):
        tag_image(1, 2, textured[:, :100])
    with pytest.raises(ValueError, match="disagree"):
        read_tag(textured)


def test_an_agent_sends_its_outbox_at_once_to_a_new_host(node_assets):  # noqa: F811
    """``Agent.on_new_host`` (wired to the team member by ``dslam agent --team``): what is not
    acknowledged goes out again now, not when it is ``resend_after_s`` old."""
    from dslam.agent import Agent, AgentConfig
    from dslam.comm import KEYS, Odometry
    from dslam.comm.keys import Channel
    from dslam.comm.transport import Transport, TransportConfig

    port = free_tcp_port()
    got: list[int] = []
    with Transport(TransportConfig.listening(port)) as host:
        agent = Agent(AgentConfig(robot="r0", sequence=node_assets["scene"] / "robot_0",
                                  transport=TransportConfig.connecting(port), resend_after_s=30.0))
        with Transport(agent.config.transport) as session:
            agent.transport = session
            for seq in (1, 2, 3):
                agent.outbox.add(Odometry(robot="r0", seq=seq, frame=seq, cam_prev_from_cam=np.eye(4)), time.monotonic())
            assert agent.outbox.due(time.monotonic(), 30.0) == []  # the age-based resend would wait 30 s
            host.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: got.append(m.seq))
            started = time.monotonic()
            agent.on_new_host("r1", 2)
            deadline = time.monotonic() + 10.0
            while sorted(got) != [1, 2, 3] and time.monotonic() < deadline:
                time.sleep(0.05)
            agent.transport = None
    assert sorted(got) == [1, 2, 3] and time.monotonic() - started < 10.0 and agent.outbox.resent == 3
