"""The Zenoh adapter on loopback: configuration, no multicast, pub/sub, queries, bad input, processes."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from dslam.comm.keys import KEYS, Channel
from dslam.comm.messages import (
    Ack,
    CodeEncoding,
    Heartbeat,
    ImageFormat,
    ImageReply,
    ImageRequest,
    MapUpdate,
    Odometry,
    OdometryBatch,
    PlaceCode,
    encode,
)
from dslam.comm.transport import Transport, TransportConfig, TransportError, free_tcp_port
from dslam.geometry import se3, se3_from_vec6
from polling import wait_until as poll_until

WAIT_S = 10.0  # generous: the machine runs training jobs beside the tests


def wait_until(condition, timeout_s: float = WAIT_S) -> bool:
    return poll_until(condition, timeout_s, poll_s=0.005)


@pytest.fixture
def pair():
    """A listening 'server' session and a connected 'agent' session on a fresh loopback port."""
    port = free_tcp_port()
    with Transport(TransportConfig.listening(port)) as server, Transport(TransportConfig.connecting(port)) as agent:
        assert agent.wait_for_peers(1, WAIT_S) and server.wait_for_peers(1, WAIT_S)
        yield server, agent


def test_config_settings_are_explicit_with_scouting_off():
    config = TransportConfig.listening(7447)
    assert config.zenoh_settings() == {
        "mode": "peer",
        "listen/endpoints": ["tcp/127.0.0.1:7447"],
        "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "transport/shared_memory/enabled": False,
    }
    zconfig = config.to_zenoh()
    assert json.loads(zconfig.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zconfig.get_json("scouting/gossip/enabled")) is False
    assert json.loads(zconfig.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(zconfig.get_json("connect/endpoints")) == []
    assert json.loads(TransportConfig.connecting(9000, mode="client").to_zenoh().get_json("mode")) == "client"


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"mode": "hub", "listen": ("tcp/127.0.0.1:1",)}, "mode"),
        ({"listen": ("127.0.0.1:7447",)}, "PROTOCOL/ADDRESS"),
        ({"connect": ("tcp/",)}, "PROTOCOL/ADDRESS"),
        ({"mode": "client", "listen": ("tcp/127.0.0.1:1",)}, "connect endpoint"),
        ({}, "reach nobody"),
    ],
)
def test_bad_configs_are_refused(kwargs, words):
    with pytest.raises(ValueError, match=words):
        TransportConfig(**kwargs)


def test_misspelled_extra_setting_fails_instead_of_being_ignored():
    config = TransportConfig(listen=("tcp/127.0.0.1:7447",), extra={"scouting/multicast/enabeld": "true"})
    with pytest.raises(TransportError, match="enabeld"):
        config.to_zenoh()


_SOCKETS_OF_THIS_PROCESS = '''
import os
def sockets():
    """This process's TCP/UDP sockets from /proc: {proto: [(local_hex, state_hex)]}."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = {}
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        rows = [line.split() for line in open(f"/proc/net/{proto}").read().splitlines()[1:]]
        out[proto] = [(row[1], row[3]) for row in rows if row[9] in inodes]
    return out
'''


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/net")
def test_default_session_opens_no_udp_socket_and_listens_only_on_loopback():
    port = free_tcp_port()
    child = _SOCKETS_OF_THIS_PROCESS + textwrap.dedent(f"""
        import json, socket, time
        from dslam.comm.transport import Transport, TransportConfig
        with Transport(TransportConfig.listening({port})) as a, Transport(TransportConfig.connecting({port})) as b:
            assert b.wait_for_peers(1, 10.0)
            time.sleep(0.5)  # scouting would have started by now
            session = sockets()
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            probe.bind(("127.0.0.1", 0))
            with_probe = sockets()
            probe.close()
        print(json.dumps({{"session": session, "with_probe": with_probe}}))
    """)
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    session = result["session"]
    assert session["udp"] == [] and session["udp6"] == [], session
    # the detector does see a UDP socket when there is one
    assert len(result["with_probe"]["udp"]) == 1
    listening = [local for local, state in session["tcp"] + session["tcp6"] if state == "0A"]
    assert listening == [f"0100007F:{port:04X}"], session  # 127.0.0.1:PORT only
    established = [local for local, state in session["tcp"] if state == "01"]
    assert len(established) == 2 and all(local.startswith("0100007F:") for local in established)


def test_pub_sub_every_published_type(pair):
    server, agent = pair
    got: list = []
    server.subscribe("dslam/robot/*/*", lambda message, key: got.append((message, key)))
    server.subscribe(KEYS.all_robots(Channel.MAP), lambda message, key: got.append((message, key)))
    pose = se3_from_vec6([0.1, 0.0, 1.0, 0.0, 0.02, 0.0])
    messages = [
        Odometry(robot="r0", seq=1, frame=1, time_s=0.1, cam_prev_from_cam=pose, world_from_cam=pose),
        PlaceCode(robot="r0", seq=2, frame=1, time_s=0.1, code=np.linspace(-1, 1, 128), encoding=CodeEncoding.INT8),
        Heartbeat(robot="r0", seq=3, frame=1, time_s=0.2, last_seq=2),
        Ack(robot="r0", seq=1, time_s=5.0, acked_seq=2),
        MapUpdate(robot="r0", seq=2, time_s=5.0, version=1, anchored=True, world_from_origin=pose),
        OdometryBatch.of("r0", 4, [2, 3, 4], [0.2, 0.3, 0.4], np.stack([pose] * 3)),
    ]
    for message in messages:
        assert agent.wait_for_subscribers(KEYS.for_message(message), WAIT_S)
    sizes = [agent.publish(message) for message in messages]
    assert sizes == [len(encode(m)) for m in messages]
    assert wait_until(lambda: len(got) == len(messages))
    by_type = {type(message): (message, key) for message, key in got}
    odom, key = by_type[Odometry]
    assert key == "dslam/robot/r0/odom" and odom.frame == 1 and np.allclose(odom.cam_prev_from_cam, pose, atol=1e-6)
    assert by_type[PlaceCode][0].encoding is CodeEncoding.INT8
    assert by_type[MapUpdate][1] == "dslam/map/r0"
    assert by_type[Ack][0].acked_seq == 2
    batch, key = by_type[OdometryBatch]
    assert key == "dslam/robot/r0/odom" and batch.frames.tolist() == [2, 3, 4] and np.allclose(batch.times_s, [0.2, 0.3, 0.4])
    sent, received = agent.traffic.totals()["sent"], server.traffic.totals()["received"]
    assert sent["by_kind"] == received["by_kind"] and sent["bytes"] == sum(sizes)
    assert received["by_robot"] == {"r0": {"bytes": sum(sizes), "messages": len(messages)}}
    assert server.errors.total == 0


def test_client_mode_reaches_a_listening_peer():
    port = free_tcp_port()
    with Transport(TransportConfig.listening(port)) as server, \
            Transport(TransportConfig.connecting(port, mode="client")) as client:
        inbox = server.inbox(KEYS.all_robots(Channel.ODOM))
        assert client.wait_for_subscribers(KEYS.odom("c1"), WAIT_S)
        client.publish(Odometry(robot="c1", seq=1, frame=0, cam_prev_from_cam=np.eye(4)))
        item = inbox.get(WAIT_S)
        assert item is not None and item[0].robot == "c1"


def _serve_images(agent: Transport, robot: str, frames: dict[int, np.ndarray]) -> None:
    def on_request(request, key):
        image = frames.get(request.frame)
        if image is None:
            return None
        return ImageReply(robot=robot, frame=request.frame, time_s=request.frame * 0.1, image=image,
                          image_format=request.image_format, quality=request.quality)

    agent.serve(KEYS.image(robot), on_request)


def test_image_request_get_and_queryable(pair):
    server, agent = pair
    rng = np.random.default_rng(3)
    image = np.clip(rng.normal(128, 20, (160, 608, 3)), 0, 255).astype(np.uint8)
    image = np.ascontiguousarray(np.repeat(np.repeat(image[::8, ::8], 8, 0), 8, 1))  # blocky: compresses well
    _serve_images(agent, "r0", {12: image})
    assert server.wait_for_queryable(KEYS.image("r0"), WAIT_S)
    for image_format in ImageFormat:
        reply = server.request(KEYS.image("r0"), ImageRequest(robot="r0", seq=1, frame=12, image_format=image_format,
                                                               quality=90), timeout_s=WAIT_S, expect=ImageReply)
        assert isinstance(reply, ImageReply) and reply.frame == 12 and reply.image_format is image_format
        assert reply.image.shape == (160, 608, 3)
        assert np.mean(np.abs(reply.image.astype(float) - image)) < 6.0
    totals = server.traffic.totals()
    assert totals["received"]["by_kind"]["image_reply"]["messages"] == 2
    assert totals["sent"]["by_kind"]["image_request"]["messages"] == 2
    assert agent.traffic.totals()["sent"]["by_kind"]["image_reply"] == totals["received"]["by_kind"]["image_reply"]
    # a frame the agent does not have: an error reply, at once rather than at the timeout
    start = time.monotonic()
    missing = server.request(KEYS.image("r0"), ImageRequest(robot="r0", frame=99), timeout_s=WAIT_S)
    assert missing is None and time.monotonic() - start < WAIT_S / 2
    assert server.errors.counts() == {"error_reply": 1}
    assert "unavailable" in server.errors.recent()[-1].detail


def test_request_without_queryable_returns_none(pair):
    server, _ = pair
    assert server.request(KEYS.image("nobody"), ImageRequest(robot="nobody", frame=1), timeout_s=0.5) is None


def test_malformed_requests_get_an_error_reply(pair):
    server, agent = pair
    _serve_images(agent, "r0", {1: np.zeros((16, 16), np.uint8)})
    assert server.wait_for_queryable(KEYS.image("r0"), WAIT_S)
    spoofed = ImageRequest(robot="r5", frame=1)  # asks r0's queryable about r5
    assert server.request(KEYS.image("r0"), spoofed, timeout_s=WAIT_S) is None
    assert agent.errors.counts() == {"key_mismatch": 1}
    assert "key_mismatch" in server.errors.recent()[-1].detail


def test_malformed_payloads_are_counted_and_the_callback_thread_survives(pair):
    server, agent = pair
    delivered: list = []
    reported: list = []
    sub = server.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: delivered.append(m.seq),
                           on_error=lambda key, reason: reported.append((key, reason)))
    key = KEYS.odom("r0")
    assert agent.wait_for_subscribers(key, WAIT_S)
    good = encode(Odometry(robot="r0", seq=1, frame=1, cam_prev_from_cam=np.eye(4)))
    corrupted = bytearray(good)
    corrupted[-3] ^= 0x10
    bad_inputs = [
        b"",  # empty
        b"garbage",  # too short
        b"XX" + good[2:],  # wrong magic
        good[:-5],  # truncated
        bytes(corrupted),  # bad checksum
        encode(Odometry(robot="r9", seq=1, frame=1, cam_prev_from_cam=np.eye(4))),  # another robot's id
        encode(Ack(robot="r0", acked_seq=1)),  # a type this key does not carry
    ]
    for data in bad_inputs:
        agent.publish_bytes(key, data)
    agent.publish(Odometry(robot="r0", seq=2, frame=2, cam_prev_from_cam=np.eye(4)))
    assert wait_until(lambda: delivered == [2])
    assert wait_until(lambda: len(reported) == len(bad_inputs))
    assert server.errors.counts() == {"bad_checksum": 1, "bad_magic": 1, "key_mismatch": 2, "truncated": 3}
    assert {reason for _, reason in reported} == {"bad_checksum", "bad_magic", "key_mismatch", "truncated"}
    assert (sub.delivered, sub.rejected) == (1, len(bad_inputs))
    malformed = server.traffic.totals()["received"]["by_kind"]["malformed"]
    assert malformed == {"bytes": sum(len(d) for d in bad_inputs), "messages": len(bad_inputs)}
    assert "robot 'r9'" in " ".join(r.detail for r in server.errors.recent())


def test_a_raising_callback_is_counted_and_delivery_goes_on(pair):
    server, agent = pair
    seen: list = []

    def fragile(message, key):
        seen.append(message.seq)
        if message.seq == 1:
            raise RuntimeError("application bug")

    server.subscribe(KEYS.odom("r0"), fragile)
    assert agent.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
    for seq in (1, 2, 3):
        agent.publish(Odometry(robot="r0", seq=seq, frame=seq, cam_prev_from_cam=np.eye(4)))
    assert wait_until(lambda: seen == [1, 2, 3])
    assert server.errors.counts() == {"handler_error": 1}
    assert "application bug" in server.errors.recent()[0].detail


def test_inbox_is_bounded(pair):
    server, agent = pair
    inbox = server.inbox(KEYS.odom("r0"), maxsize=3)
    assert agent.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
    for seq in range(1, 6):
        agent.publish(Odometry(robot="r0", seq=seq, frame=seq, cam_prev_from_cam=np.eye(4)))
    assert wait_until(lambda: inbox.dropped == 2)
    assert [message.seq for message, _ in inbox.drain()] == [1, 2, 3]
    assert server.errors.counts() == {"inbox_full": 2}


def test_taken_port_and_closed_transport_raise_transport_error():
    port = free_tcp_port()
    with Transport(TransportConfig.listening(port)) as first:
        with pytest.raises(TransportError, match=str(port)):
            Transport(TransportConfig.listening(port))
        first.close()
        first.close()  # idempotent
        assert first.closed
        with pytest.raises(TransportError, match="closed"):
            first.publish(Ack(robot="r0", acked_seq=1))


_AGENT_PROCESS = textwrap.dedent("""
    import json, sys, threading
    import numpy as np
    from dslam.comm.keys import KEYS
    from dslam.comm.messages import ImageReply, Odometry
    from dslam.comm.transport import Transport, TransportConfig
    from dslam.geometry import se3

    port, robot = int(sys.argv[1]), sys.argv[2]
    acked = threading.Event()
    with Transport(TransportConfig.connecting(port)) as agent:
        image = np.full((160, 608), 77, np.uint8)
        agent.serve(KEYS.image(robot), lambda req, key: ImageReply(robot=robot, frame=req.frame, image=image))
        agent.subscribe(KEYS.ack(robot), lambda message, key: acked.set() if message.acked_seq >= 5 else None)
        assert agent.wait_for_subscribers(KEYS.odom(robot), 20.0), "no server subscribed"
        for seq in range(1, 6):
            agent.publish(Odometry(robot=robot, seq=seq, frame=seq, time_s=0.1 * seq,
                                   cam_prev_from_cam=se3(translation=[0.0, 0.0, float(seq)])))
        ok = acked.wait(30.0)
        print(json.dumps({"acked": ok, "sent": agent.traffic.totals()["sent"], "errors": agent.errors.counts()}))
""")


def test_agent_in_another_process():
    port = free_tcp_port()
    with Transport(TransportConfig.listening(port)) as server:
        inbox = server.inbox(KEYS.all_robots(Channel.ODOM))
        child = subprocess.Popen([sys.executable, "-c", _AGENT_PROCESS, str(port), "r1"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            received = []
            while len(received) < 5:
                item = inbox.get(30.0)
                assert item is not None, "no odometry from the agent process"
                received.append(item[0])
            assert [m.seq for m in received] == [1, 2, 3, 4, 5]
            assert [m.cam_prev_from_cam[2, 3] for m in received] == [1.0, 2.0, 3.0, 4.0, 5.0]
            assert server.wait_for_queryable(KEYS.image("r1"), WAIT_S)
            reply = server.request(KEYS.image("r1"), ImageRequest(robot="r1", frame=4), timeout_s=WAIT_S,
                                   expect=ImageReply)
            assert reply is not None and reply.frame == 4 and reply.image.shape == (160, 608)
            assert abs(int(np.median(reply.image)) - 77) <= 1
            assert server.wait_for_subscribers(KEYS.ack("r1"), WAIT_S)
            server.publish(Ack(robot="r1", seq=1, time_s=time.time(), acked_seq=5))
            stdout, stderr = child.communicate(timeout=60)
        finally:
            if child.poll() is None:
                child.kill()
                child.communicate()
        assert child.returncode == 0, stderr
        report = json.loads(stdout.strip().splitlines()[-1])
        assert report["acked"] is True and report["errors"] == {}
        received_totals = server.traffic.totals()["received"]["by_kind"]
        assert report["sent"]["by_kind"]["odometry"] == received_totals["odometry"]
        assert report["sent"]["by_kind"]["image_reply"] == received_totals["image_reply"]


def test_publishing_from_threads(pair):
    server, agent = pair
    inbox = server.inbox(KEYS.all_robots(Channel.ODOM))
    for robot in ("a", "b", "c"):
        assert agent.wait_for_subscribers(KEYS.odom(robot), WAIT_S)

    def send(robot: str) -> None:
        for seq in range(1, 51):
            agent.publish(Odometry(robot=robot, seq=seq, frame=seq, cam_prev_from_cam=se3()))

    threads = [threading.Thread(target=send, args=(robot,)) for robot in ("a", "b", "c")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wait_until(lambda: inbox.queue.qsize() == 150)
    per_robot: dict[str, list[int]] = {}
    for message, _ in inbox.drain():
        per_robot.setdefault(message.robot, []).append(message.seq)
    assert all(seqs == list(range(1, 51)) for seqs in per_robot.values())  # in order per publisher
