"""Authentication and access control in a team (:mod:`dslam.comm.team_auth`): mutual TLS with one
certificate per robot, the team's access control on every robot's router. Two member routers on
loopback (r0's and r1's, connected as in a team), sessions of members, of an observer (a
certificate of the team's CA that is not a member's), of strangers; and a malicious member whose
own router enforces nothing."""
from __future__ import annotations

import time

import numpy as np
import pytest

from dslam.comm import KEYS, Ack, Odometry, ReplicaBatch, TeamStatus
from dslam.comm.auth import TlsUnavailableError
from dslam.comm.keys import Channel
from dslam.comm.team_auth import (
    generate_team_credentials,
    load_team_credentials,
    team_access_control_config,
    team_client_settings,
    team_router_settings,
)
from dslam.comm.transport import Transport, TransportConfig, TransportError, free_tcp_port
from polling import wait_until

WAIT_S = 10.0
SETTLE_S = 1.0
TEAM = ("r0", "r1", "r2")


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    root = tmp_path_factory.mktemp("team-creds")
    try:
        paths = generate_team_credentials(root / "team", TEAM, observers=["watch"])
        other = generate_team_credentials(root / "other", ("r0",))  # another team's CA, the same robot id
    except TlsUnavailableError as err:
        pytest.skip(str(err))
    return {**paths, "other_r0": other["r0"]}


def router(credentials_path, listen, connect=(), acl=True) -> Transport:
    credentials = load_team_credentials(credentials_path)
    extra = team_router_settings(credentials)
    if not acl:
        del extra["access_control"]  # a malicious member's router: its own rules are its own
    return Transport(TransportConfig(mode="router", listen=(listen,), connect=tuple(connect), extra=extra))


def client(credentials_path, endpoint) -> Transport:
    extra = team_client_settings(load_team_credentials(credentials_path)) if credentials_path else {}
    return Transport(TransportConfig(mode="client", connect=(endpoint,), extra=extra))


@pytest.fixture
def team(creds):
    a, b = f"tls/127.0.0.1:{free_tcp_port()}", f"tls/127.0.0.1:{free_tcp_port()}"
    routers = [router(creds["r0"], a)]
    routers.append(router(creds["r1"], b, connect=(a,)))
    sessions: list[Transport] = []

    def open_client(name, endpoint) -> Transport:
        sessions.append(client(creds[name] if name else None, endpoint))
        return sessions[-1]

    try:
        yield {"a": a, "b": b, "client": open_client, "creds": creds, "routers": routers}
    finally:
        for session in sessions:
            session.close()
        for r in reversed(routers):
            r.close()


def odometry(robot: str, seq: int) -> Odometry:
    return Odometry(robot=robot, seq=seq, frame=seq, cam_prev_from_cam=np.eye(4))


def replica(seq: int) -> ReplicaBatch:
    return ReplicaBatch(robot="r0", seq=seq, term=1, stream=1, reset=seq == 1,
                        ops=[["odometry", "r1", seq, seq, 0.0, np.eye(4).ravel().tolist(), False]])


def test_members_reach_each_other_and_the_host_acknowledges_another_robot(team):
    host, robot = team["client"]("r0", team["a"]), team["client"]("r1", team["b"])
    received, acks = [], []
    host.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: received.append((m.robot, m.seq)))
    robot.subscribe(KEYS.ack("r1"), lambda m, k: acks.append(m.acked_seq))
    assert robot.wait_for_subscribers(KEYS.odom("r1"), WAIT_S)
    robot.publish(odometry("r1", 1))
    assert wait_until(lambda: received == [("r1", 1)], WAIT_S)
    assert wait_until(lambda: host.wait_for_subscribers(KEYS.ack("r1"), 0.1), WAIT_S)
    host.publish(Ack(robot="r1", acked_seq=1))  # the host role: r0 acknowledges r1, through r1's router
    assert wait_until(lambda: acks == [1], WAIT_S)


def test_a_malicious_member_cannot_publish_under_another_id(team):
    """r2's own router runs without access control (it is r2's machine); r0's router holds the
    link from it to r2's rights: r2's own odometry and status pass, r0's and r1's ids do not."""
    c = f"tls/127.0.0.1:{free_tcp_port()}"
    team["routers"].append(router(team["creds"]["r2"], c, connect=(team["a"],), acl=False))
    host, rogue = team["client"]("r0", team["a"]), team["client"]("r2", c)
    received = []
    for channel in (Channel.ODOM, Channel.TEAM, Channel.REPLICA):
        host.subscribe(KEYS.all_robots(channel), lambda m, k: received.append((type(m).__name__, m.robot)))
    assert rogue.wait_for_subscribers(KEYS.odom("r2"), WAIT_S)
    rogue.publish(odometry("r1", 1))
    rogue.publish(odometry("r0", 1))
    rogue.publish(TeamStatus(robot="r1", term=9, host="r2", hosting=False))
    rogue.publish(ReplicaBatch(robot="r1", seq=1, term=9, stream=1, reset=True, ops=[]))
    rogue.publish(odometry("r2", 2))  # its own: passes (the link works, the refusals are the ACL's)
    rogue.publish(TeamStatus(robot="r2", term=1, host="r0"))
    assert wait_until(lambda: ("TeamStatus", "r2") in received and ("Odometry", "r2") in received, WAIT_S)
    time.sleep(SETTLE_S)
    assert sorted(set(received)) == [("Odometry", "r2"), ("TeamStatus", "r2")]


def test_the_replica_stream_is_for_members_only(team):
    host, standby = team["client"]("r0", team["a"]), team["client"]("r1", team["b"])
    watcher = team["client"]("watch", team["a"])  # a certificate of the team's CA, not a member's
    got = {"standby": [], "watch": [], "watch_team": []}
    standby.subscribe(KEYS.replica("r0"), lambda m, k: got["standby"].append(m.seq))
    watcher.subscribe(KEYS.replica("r0"), lambda m, k: got["watch"].append(m.seq))
    watcher.subscribe(KEYS.everything_of("r0"), lambda m, k: got["watch"].append(m.seq)
                      if isinstance(m, ReplicaBatch) else None)  # its statuses (under r0/team) it may read
    watcher.subscribe(KEYS.all_robots(Channel.TEAM), lambda m, k: got["watch_team"].append(m.robot))
    assert host.wait_for_subscribers(KEYS.replica("r0"), WAIT_S)
    seq = 0
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and not (got["standby"] and got["watch_team"]):
        seq += 1
        host.publish(replica(seq))
        host.publish(TeamStatus(robot="r0", term=1, host="r0", hosting=True))
        time.sleep(0.1)
    assert got["standby"] and set(got["watch_team"]) == {"r0"}  # the standby reads the copy; the observer the status
    for _ in range(5):
        seq += 1
        host.publish(replica(seq))
    time.sleep(SETTLE_S)
    assert got["watch"] == []  # the observer sees the team's statuses, never the copy
    heard = []  # and it may publish nothing: the host hears the standby's status, not the observer's
    host.subscribe(KEYS.all_robots(Channel.TEAM), lambda m, k: heard.append(m.robot))
    host.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: heard.append(m.robot))
    for _ in range(3):
        watcher.publish(TeamStatus(robot="watch", term=5, host="watch", hosting=True))
        watcher.publish(odometry("r0", 1))
        standby.publish(TeamStatus(robot="r1", term=1, host="r0"))
        time.sleep(0.2)
    assert wait_until(lambda: "r1" in heard, WAIT_S)
    time.sleep(SETTLE_S)
    assert set(heard) == {"r1"}


def test_strangers_get_no_link(team):
    for how, make in (
        ("no certificate", lambda: client(None, team["a"])),
        ("another team's CA", lambda: client(team["creds"]["other_r0"], team["a"])),
        ("plain TCP to the TLS port", lambda: Transport(TransportConfig(mode="client",
                                                                        connect=(team["a"].replace("tls/", "tcp/"),)))),
    ):
        with pytest.raises(TransportError):
            make().close()
            pytest.fail(f"{how}: the session opened")


def test_team_credentials_and_their_rules(creds, tmp_path):
    r1, watch = load_team_credentials(creds["r1"]), load_team_credentials(creds["watch"])
    assert (r1.role, r1.user, r1.team, r1.observers) == ("team", "r1", TEAM, ("watch",))
    assert watch.role == "observer" and watch.tls.certificate.name == "watch.pem"
    assert (creds["r1"].stat().st_mode & 0o777) == 0o600 and (creds["r1"].parent / "r1.key").stat().st_mode & 0o077 == 0
    assert not list(creds["r1"].parent.glob("ca.key"))  # the CA's key is gone
    with pytest.raises(ValueError, match="member's credentials"):
        team_router_settings(watch)
    acl = team_access_control_config(TEAM, ["watch"])
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert acl["default_permission"] == "deny"
    assert rules["r1-put"]["key_exprs"] == [f"dslam/robot/r1/{c}" for c in ("odom", "code", "heartbeat", "team", "replica")]
    assert "dslam/robot/*/replica" not in rules["observe-subscribe"]["key_exprs"]
    bad = tmp_path / "bad.json"
    bad.write_text('{"role": "robot", "user": "r0", "password": "x"}')
    with pytest.raises(ValueError, match="not team credentials"):
        load_team_credentials(bad)
    with pytest.raises(ValueError, match="repeat"):
        generate_team_credentials(tmp_path / "x", ["r0", "r1"], observers=["r1"])


def test_dslam_credentials_team_writes_one_login_per_robot(tmp_path, capsys):
    from dslam.cli import main

    assert main(["credentials", "--team", "r0", "r1", "--observer", "watch", "--out", str(tmp_path / "c"),
                 "--tls-host", "10.0.0.10"]) == 0
    written = capsys.readouterr().out
    for name in ("r0", "r1", "watch"):
        assert f"{name}.json" in written and load_team_credentials(tmp_path / "c" / f"{name}.json").user == name
    assert main(["credentials", "--robots", "r0", "--observer", "watch", "--out", str(tmp_path / "d")]) == 2
    assert "--observer needs --team" in capsys.readouterr().err


@pytest.mark.parametrize("robot, team, endpoint, words", [
    ("r1", ("r0", "r1", "r2"), "tls", "but --robot is 'r1'"),
    ("r0", ("r0", "r1"), "tls", "made for the team"),
    ("r0", ("r0", "r1", "r2"), "tcp", "is not tls/HOST:PORT"),
])
def test_team_agent_with_credentials_refuses_what_would_not_hold(creds, tmp_path, capsys, robot, team, endpoint, words):
    from dslam.cli import main

    code = main(["agent", "--robot", robot, "--team", *team, "--sequence", str(tmp_path), "--listen",
                 f"{endpoint}/127.0.0.1:1", "--credentials", str(creds["r0"])])
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err


def test_team_agent_with_a_tls_endpoint_needs_credentials(tmp_path, capsys):
    from dslam.cli import main

    code = main(["agent", "--robot", "r0", "--team", "r0", "r1", "--sequence", str(tmp_path), "--listen",
                 "tls/127.0.0.1:1"])
    assert code == 2 and "needs --credentials" in capsys.readouterr().err
