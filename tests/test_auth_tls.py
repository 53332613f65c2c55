"""TLS on the links (Zenoh ``tls/`` endpoints with throwaway certificates), on loopback.

The server listens on ``tls/127.0.0.1:PORT`` with the certificate ``dslam credentials --tls``
makes; a robot trusting that CA and holding its password is heard. A peer without the CA,
with another CA, or speaking plain TCP to the TLS port gets no session, even with a valid
password.
"""
from __future__ import annotations

import json
import shutil
import stat
import subprocess
import time

import numpy as np
import pytest

from dslam.cli import main
from dslam.comm import KEYS, Channel, Odometry
from dslam.comm.auth import generate_credentials, generate_tls_certificates, load_credentials, transport_settings
from dslam.comm.transport import Transport, TransportConfig, free_tcp_port
from polling import wait_until as poll_until

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl command makes the certificates")

WAIT_S = 10.0
SETTLE_S = 1.0

ROOT_CA = "transport/link/tls/root_ca_certificate"


def wait_until(condition, timeout_s: float = WAIT_S) -> bool:
    return poll_until(condition, timeout_s)


def odometry(robot: str, seq: int) -> Odometry:
    return Odometry(robot=robot, seq=seq, frame=seq, cam_prev_from_cam=np.eye(4))


@pytest.fixture(scope="module")
def credentials(tmp_path_factory):
    return generate_credentials(tmp_path_factory.mktemp("creds"), ["r0", "r1"], tls_hosts=("127.0.0.1", "localhost"))


@pytest.fixture
def tls_server(credentials):
    """A server session on tls/127.0.0.1:PORT with the generated certificate, login and ACL."""
    port = free_tcp_port()
    config = TransportConfig(listen=(f"tls/127.0.0.1:{port}",),
                             extra=transport_settings(load_credentials(credentials["server"])))
    with Transport(config) as server:
        received: list[Odometry] = []
        server.subscribe(KEYS.all_robots(Channel.ODOM), lambda m, k: received.append(m))
        yield server, received, port


def test_tls_files_are_made_and_named(credentials, tmp_path):
    folder = credentials["server"].parent
    assert not (folder / "ca.key").exists()  # the CA key is gone: nobody can sign another server
    assert stat.S_IMODE(credentials["private_key"].stat().st_mode) == 0o600
    server = load_credentials(credentials["server"])
    robot = load_credentials(credentials["r0"])
    assert server.tls.certificate == credentials["certificate"].resolve() and robot.tls.certificate is None
    assert robot.tls.root_ca == server.tls.root_ca == credentials["ca"].resolve()
    settings = transport_settings(robot)
    assert json.loads(settings[ROOT_CA]) == str(credentials["ca"].resolve())
    assert "transport/link/tls/listen_certificate" in transport_settings(server)
    text = subprocess.run(["openssl", "x509", "-in", str(credentials["certificate"]), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "IP Address:127.0.0.1" in text and "DNS:localhost" in text and "CA:FALSE" in text
    verified = subprocess.run(["openssl", "verify", "-CAfile", str(credentials["ca"]), str(credentials["certificate"])],
                              capture_output=True, text=True)
    assert verified.returncode == 0, verified.stderr
    with pytest.raises(ValueError, match="not an IP address or a DNS name"):
        generate_tls_certificates(tmp_path, hosts=("bad host",))


def test_robot_trusting_the_ca_is_heard_over_tls(tls_server, credentials):
    server, received, port = tls_server
    config = TransportConfig(connect=(f"tls/127.0.0.1:{port}",),
                             extra=transport_settings(load_credentials(credentials["r0"])))
    with Transport(config) as robot:
        assert robot.wait_for_peers(1, WAIT_S)
        assert robot.wait_for_subscribers(KEYS.odom("r0"), WAIT_S)
        robot.publish(odometry("r0", 1))
        assert wait_until(lambda: [m.seq for m in received] == [1])


@pytest.mark.parametrize("how", ["no CA", "another CA", "plain TCP"])
def test_peer_without_the_ca_is_refused(tls_server, credentials, tmp_path, how):
    server, received, port = tls_server
    extra = transport_settings(load_credentials(credentials["r0"]))  # a valid login: only TLS can refuse it
    endpoint = f"tls/127.0.0.1:{port}"
    if how == "no CA":
        del extra[ROOT_CA]  # Zenoh then trusts the usual web roots, none of which signed the server
    elif how == "another CA":
        extra[ROOT_CA] = json.dumps(str(generate_tls_certificates(tmp_path / "other")["ca"]))
    else:
        del extra[ROOT_CA]
        endpoint = f"tcp/127.0.0.1:{port}"
    with Transport(TransportConfig(connect=(endpoint,), extra=extra)) as intruder:
        assert not intruder.wait_for_peers(1, 2.0)
        intruder.publish(odometry("r0", 1))
        time.sleep(SETTLE_S)
    assert received == [] and server.peers() == []


def test_cli_matches_endpoints_and_tls_files(credentials, tmp_path, capsys):
    plain = generate_credentials(tmp_path / "plain", ["r0"])
    common = ["agent", "--robot", "r0", "--sequence", str(tmp_path)]
    assert main([*common, "--connect", "tls/127.0.0.1:7447", "--credentials", str(plain["r0"])]) == 2
    assert "hold no TLS files" in capsys.readouterr().err
    assert main([*common, "--connect", "tcp/127.0.0.1:7447", "--credentials", str(credentials["r0"])]) == 2
    assert "would not be encrypted" in capsys.readouterr().err
    assert main([*common, "--connect", "tls/127.0.0.1:7447"]) == 2
    assert "needs --credentials with TLS files" in capsys.readouterr().err
    assert main(["credentials", "--robots", "r0", "--out", str(tmp_path / "x"), "--tls-host", "10.0.0.2"]) == 2
    assert "--tls-host needs --tls" in capsys.readouterr().err
