"""Who may join: user/password login and per-robot access control, on loopback."""
from __future__ import annotations

import json
import stat
import time

import numpy as np
import pytest

from dslam.comm import KEYS, Ack, Channel, Heartbeat, ImageReply, ImageRequest, Odometry
from dslam.comm.auth import (
    access_control_config,
    generate_credentials,
    load_credentials,
    read_dictionary,
    transport_settings,
)
from dslam.comm.transport import Transport, TransportConfig, TransportError, free_tcp_port
from polling import wait_until as poll_until

WAIT_S = 10.0
SETTLE_S = 1.0  # long enough for a put to cross loopback on a loaded machine


def wait_until(condition, timeout_s: float = WAIT_S) -> bool:
    return poll_until(condition, timeout_s)


@pytest.fixture
def secured(tmp_path):
    """A server session with the robots r0 and r1 in its dictionary and access control on."""
    paths = generate_credentials(tmp_path / "creds", ["r0", "r1"])
    port = free_tcp_port()
    server_config = TransportConfig(listen=(f"tcp/127.0.0.1:{port}",),
                                    extra=transport_settings(load_credentials(paths["server"])))
    with Transport(server_config) as server:
        received: list[Odometry] = []
        server.subscribe(KEYS.all_robots(Channel.ODOM),
                         lambda m, k: received.append(m))

        def connect(credentials_path=None, user=None, password=None) -> Transport:
            extra = {}
            if credentials_path is not None:
                extra = transport_settings(load_credentials(credentials_path))
            elif user is not None:
                extra = {"transport/auth/usrpwd/user": json.dumps(user), "transport/auth/usrpwd/password": json.dumps(password)}
            return Transport(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",), extra=extra))

        yield server, received, connect, paths


def odometry(robot: str, seq: int) -> Odometry:
    return Odometry(robot=robot, seq=seq, frame=seq, cam_prev_from_cam=np.eye(4))


def test_generated_files_are_private_and_consistent(tmp_path):
    paths = generate_credentials(tmp_path, ["r0", "r1"])
    for path in paths.values():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    users = read_dictionary(paths["dictionary"])
    assert set(users) == {"r0", "r1"} and users["r0"] != users["r1"]
    assert load_credentials(paths["r0"]).password == users["r0"]
    assert "***" in repr(load_credentials(paths["r0"])) and users["r0"] not in repr(load_credentials(paths["r0"]))
    server = load_credentials(paths["server"])
    assert server.role == "server" and server.dictionary_file == paths["dictionary"].resolve()
    again = generate_credentials(tmp_path / "again", ["r0", "r1"])
    assert read_dictionary(again["dictionary"])["r0"] != users["r0"]  # random, never reused


@pytest.mark.parametrize("content, words", [
    ("{", "not a JSON credentials file"),
    ('{"role": "robot", "user": "r0"}', "'password' missing"),
    ('{"role": "robot", "user": "R 0", "password": "x"}', "not a robot id"),
    ('{"role": "server", "user": "s", "password": "x"}', "dictionary_file"),
    ('{"role": "admin", "user": "s", "password": "x"}', "role must be"),
])
def test_bad_credentials_files_are_named(tmp_path, content, words):
    path = tmp_path / "creds.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=words):
        load_credentials(path)


def test_access_control_lists_only_own_keys():
    config = access_control_config(["r0", "r1"])
    assert config["default_permission"] == "deny"
    ingress = [rule for rule in config["rules"] if rule["flows"] == ["ingress"]]
    for rule in ingress:
        robot = rule["id"].split("-")[0]
        assert all(f"/{robot}/" in key or key.endswith(f"/{robot}") for key in rule["key_exprs"]), rule
    assert {p["subjects"][0] for p in config["policies"]} == {"robot-r0", "robot-r1"}


def test_authenticated_robot_is_heard(secured):
    server, received, connect, paths = secured
    with connect(paths["r0"]) as robot:
        assert robot.wait_for_peers(1, WAIT_S)
        assert robot.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
        robot.publish(odometry("r0", 1))
        assert wait_until(lambda: len(received) == 1)
        # the server can reach it back: acks, image queries, and it can ask to resume
        acks: list[int] = []
        robot.subscribe(KEYS.ack("r0"), lambda m, k: acks.append(m.acked_seq))
        robot.serve(KEYS.image("r0"), lambda m, k: ImageReply(robot="r0", frame=m.frame, image=np.zeros((8, 8), np.uint8)))
        server.serve(KEYS.all_robots(Channel.HEARTBEAT),
                     lambda m, k: Heartbeat(robot=m.robot, frame=3, last_seq=7))
        assert wait_until(lambda: server.wait_for_subscribers(KEYS.ack("r0"), 0.1))
        server.publish(Ack(robot="r0", acked_seq=1))
        assert wait_until(lambda: acks == [1])
        reply = server.request(KEYS.image("r0"), ImageRequest(robot="r0", frame=2), timeout_s=WAIT_S, expect=ImageReply)
        assert reply is not None and reply.frame == 2
        answer = robot.request(KEYS.heartbeat("r0"), Heartbeat(robot="r0", frame=0, last_seq=0), timeout_s=WAIT_S,
                               expect=Heartbeat)
        assert answer is not None and answer.last_seq == 7


@pytest.mark.parametrize("how", ["no credentials", "wrong password", "unknown user"])
def test_unauthenticated_peer_is_rejected(secured, how):
    server, received, connect, paths = secured
    kwargs = {"no credentials": {}, "wrong password": {"user": "r0", "password": "guess"},
              "unknown user": {"user": "r9", "password": "guess"}}[how]
    with connect(**kwargs) as intruder:
        assert not intruder.wait_for_peers(1, 2.0)  # the server never lets the session open
        intruder.publish(odometry("r0", 1))
        time.sleep(SETTLE_S)
    assert received == [] and server.peers() == []


def test_robot_spoofing_another_id_is_rejected(secured):
    server, received, connect, paths = secured
    with connect(paths["r0"]) as robot:
        assert robot.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
        robot.publish(odometry("r1", 1))  # r1's message on r1's key, sent by r0: Zenoh's ACL drops it
        robot.publish(odometry("r1", 2), key=KEYS.odom("r0"))  # r1's message on r0's key: the key check drops it
        robot.serve(KEYS.image("r1"), lambda m, k: ImageReply(robot="r1", frame=m.frame, image=np.zeros((8, 8), np.uint8)))
        robot.publish(odometry("r0", 3))  # and its own message still arrives, after the others
        assert wait_until(lambda: [m.seq for m in received] == [3])
        time.sleep(SETTLE_S)
        assert [m.seq for m in received] == [3]
        assert server.errors.counts().get("key_mismatch") == 1
        # r0 cannot pose as r1's camera either: no image of r1 reaches the server
        assert server.request(KEYS.image("r1"), ImageRequest(robot="r1", frame=2), timeout_s=1.0) is None


def test_misspelled_setting_fails_at_open():
    with pytest.raises(TransportError, match="rejected"):
        Transport(TransportConfig(listen=(f"tcp/127.0.0.1:{free_tcp_port()}",),
                                  extra={"transport/auth/usrpwd/passwrd": '"x"'}))
