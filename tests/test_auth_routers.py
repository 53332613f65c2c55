"""Authentication and access control through a Zenoh router on the server's side
(:func:`dslam.comm.auth.router_settings`, ``dslam router --credentials server.json``): robots log in
to the router with their own passwords and may publish only under their own id; the server logs in
to the router with the server's user, which the router trusts."""
from __future__ import annotations

import time

import numpy as np
import pytest

from dslam.comm import KEYS, Ack, Odometry
from dslam.comm.auth import generate_credentials, load_credentials, login_settings, router_settings, transport_settings
from dslam.comm.keys import Channel
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from polling import wait_until

WAIT_S = 10.0
SETTLE_S = 1.0


def odometry(robot: str, seq: int) -> Odometry:
    return Odometry(robot=robot, seq=seq, frame=seq, cam_prev_from_cam=np.eye(4))


@pytest.fixture
def routed(tmp_path):
    paths = generate_credentials(tmp_path / "creds", ["r0", "r1"])
    server_credentials = load_credentials(paths["server"])
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Transport(TransportConfig(mode="router", listen=(endpoint,),
                                       extra=router_settings(server_credentials, tmp_path / "router")))
    server = Transport(TransportConfig(mode="peer", connect=(endpoint,), extra=login_settings(server_credentials)))
    received: list[Odometry] = []
    server.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: received.append(m))

    def robot(credentials_path=None, user=None, password=None) -> Transport:
        extra = transport_settings(load_credentials(credentials_path)) if credentials_path is not None else (
            {"transport/auth/usrpwd/user": f'"{user}"', "transport/auth/usrpwd/password": f'"{password}"'} if user else {})
        # an intruder as a peer: a client refused by the router fails at open, a peer opens and keeps trying
        return Transport(TransportConfig(mode="client" if credentials_path else "peer", connect=(endpoint,), extra=extra))

    try:
        assert server.wait_for_peers(1, WAIT_S), "the server did not log in to the router"
        yield server, received, robot, paths
    finally:
        server.close()
        router.close()


def test_a_robot_is_heard_through_the_router_and_acknowledged(routed):
    server, received, robot, paths = routed
    with robot(paths["r0"]) as r0:
        assert r0.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
        acks: list[int] = []
        r0.subscribe(KEYS.ack("r0"), lambda m, k: acks.append(m.acked_seq))
        r0.publish(odometry("r0", 1))
        assert wait_until(lambda: [m.seq for m in received] == [1], WAIT_S)
        assert wait_until(lambda: server.wait_for_subscribers(KEYS.ack("r0"), 0.1), WAIT_S)
        server.publish(Ack(robot="r0", acked_seq=1))
        assert wait_until(lambda: acks == [1], WAIT_S)


@pytest.mark.parametrize("how", ["no credentials", "wrong password", "the server's user with a robot's password"])
def test_the_router_refuses_whoever_has_no_password(routed, how):
    server, received, robot, paths = routed
    robot_password = load_credentials(paths["r0"]).password
    kwargs = {"no credentials": {}, "wrong password": {"user": "r0", "password": "guess"},
              "the server's user with a robot's password": {"user": "server", "password": robot_password}}[how]
    with robot(**kwargs) as intruder:
        assert not intruder.wait_for_peers(1, 2.0)
        intruder.publish(odometry("r0", 1))
        time.sleep(SETTLE_S)
    assert received == []


def test_the_router_drops_a_robot_publishing_under_another_id(routed):
    server, received, robot, paths = routed
    with robot(paths["r0"]) as r0:
        assert r0.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
        r0.publish(odometry("r1", 1))  # r1's key, r0's login: the router's access control drops it
        r0.publish(odometry("r0", 2))
        assert wait_until(lambda: [m.seq for m in received] == [2], WAIT_S)
        time.sleep(SETTLE_S)
        assert [m.seq for m in received] == [2]


def test_router_settings_need_the_server_credentials(routed, tmp_path):
    server, received, robot, paths = routed
    with pytest.raises(ValueError, match="server's credentials"):
        router_settings(load_credentials(paths["r0"]), tmp_path)
