"""Who may join: Zenoh user/password authentication and per-robot access control on key expressions.

Model
-----
Each robot logs in with its robot id as user name and its own password; the server holds the
dictionary of every robot's password (a ``user:password`` text file, Zenoh's
``transport/auth/usrpwd/dictionary_file``) and refuses a session that does not present a pair
in it (an unauthenticated peer, or a wrong password, never gets a session: nothing it sends
arrives). On top of that the server runs Zenoh's access control (``access_control``) with
``default_permission: deny`` and, for each robot (subject ``usernames: [<id>]``), allows only
what a robot does, and only under its own id:

=========================  ========================================  =========================
message (ingress)           key expressions                           why
=========================  ========================================  =========================
``put``                     ``<root>/robot/<id>/{odom,code,heartbeat}``  odometry, codes, heartbeats
``declare_subscriber``      ``<root>/robot/<id>/ack``, ``<root>/map/<id>``  acknowledgements, map updates
``declare_queryable``       ``<root>/robot/<id>/image``               images on request
``reply``                   ``<root>/robot/<id>/image``               the image replies
``query``                   ``<root>/robot/<id>/heartbeat``           the resume query
=========================  ========================================  =========================

Everything the server sends towards a robot (egress) is allowed under ``<root>/**``; Zenoh only
routes to a robot what it subscribed to, and a robot may subscribe only to its own keys. So a
robot that publishes under another robot's id is dropped by the server's Zenoh before any
dslam code sees it, and a robot cannot listen to another's acknowledgements or map. The
payload's own robot id must also match the key's (:meth:`dslam.comm.keys.KeyScheme.check`,
done by every :class:`~dslam.comm.transport.Transport`), so a robot can speak only about itself.

User/password alone does not give confidentiality (Zenoh's user/password exchange does not
encrypt the session) nor the robots authenticating the server. TLS adds both: the server
listens on a ``tls/HOST:PORT`` endpoint with a certificate signed by a certificate authority
(CA), and each robot connects to ``tls/HOST:PORT`` trusting that CA only
(``transport/link/tls/root_ca_certificate``; Zenoh's rustls checks the certificate's chain and
that it names the host connected to). A peer without the CA, with another CA, or speaking plain
TCP to the TLS port gets no session. The login and the access control run inside the TLS
link, unchanged. Robots carry no certificate of their own (no mutual TLS): the password is
their identity.

The generated credentials (:func:`generate_credentials`, :func:`generate_tls_certificates`)
are throwaway secrets for demos and tests, stored in plain files readable only by their owner.
The certificates come from the ``openssl`` command (``cryptography`` is not a dependency);
the CA's private key is discarded once the server's certificate is signed, so nobody can sign
another server with it.

Files
-----
``server.json``: ``{"role": "server", "user": ..., "password": ..., "dictionary_file": "users.txt"}``
(the dictionary path relative to the JSON file); ``users.txt``: one ``robot:password`` per line;
``<robot>.json``: ``{"role": "robot", "user": <robot id>, "password": ...}``. With TLS
(``dslam credentials --tls``) also ``ca.pem`` (the CA certificate), ``server.pem`` and
``server.key`` (the server's certificate and private key, P-256 ECDSA), and a ``"tls"`` entry in
the JSON files: ``{"root_ca": "ca.pem", "certificate": "server.pem", "private_key": "server.key"}``
for the server, ``{"root_ca": "ca.pem"}`` for a robot (paths relative to the JSON file).
"""
from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from dslam.comm.keys import KEYS, Channel, KeyScheme
from dslam.comm.messages import validate_robot_id

__all__ = [
    "DEFAULT_TLS_HOSTS",
    "Credentials",
    "TlsFiles",
    "TlsUnavailableError",
    "access_control_config",
    "generate_credentials",
    "generate_tls_certificates",
    "load_credentials",
    "login_settings",
    "read_dictionary",
    "router_settings",
    "transport_settings",
]

Role = Literal["server", "robot"]

#: Names the generated server certificate is valid for (what robots may connect to).
DEFAULT_TLS_HOSTS = ("127.0.0.1", "localhost")


class TlsUnavailableError(RuntimeError):
    """Certificates cannot be made here (no ``openssl`` command, or it failed)."""


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for Zenoh's TLS links. ``root_ca``: the CA certificate the peer's certificate
    must chain to (a robot checks the server against it); ``certificate`` and ``private_key``:
    the server's own (None for a robot)."""

    root_ca: Path
    certificate: Path | None = None
    private_key: Path | None = None

    def __post_init__(self) -> None:
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("TLS files: a certificate needs its private key and the other way round")


@dataclass(frozen=True)
class Credentials:
    """One process's login. ``role``: ``"server"`` or ``"robot"`` (then ``user`` is its robot id).
    ``dictionary_file``: the server's ``user:password`` file (None for a robot). ``tls``: the
    certificates for ``tls/`` endpoints (None: user/password only)."""

    role: Role
    user: str
    password: str
    dictionary_file: Path | None = None
    tls: TlsFiles | None = None

    def __post_init__(self) -> None:
        if self.role not in ("server", "robot"):
            raise ValueError(f"credentials: role must be 'server' or 'robot', got {self.role!r}")
        if not self.password:
            raise ValueError(f"credentials of {self.user!r}: empty password")
        if self.role == "robot":
            validate_robot_id(self.user, "credentials user (a robot id)")
        if self.role == "server" and self.dictionary_file is None:
            raise ValueError("server credentials need a dictionary_file (the robots' user:password file)")
        if self.role == "server" and self.tls is not None and self.tls.certificate is None:
            raise ValueError("server credentials with TLS need the server's certificate and private_key")

    def __repr__(self) -> str:  # never print the secret
        return (f"Credentials(role={self.role!r}, user={self.user!r}, password='***', "
                f"dictionary_file={self.dictionary_file!r}, tls={self.tls!r})")


def _write_secret(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable and writable by the owner only (0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.chmod(path, 0o600)


def _openssl(args: list[str], cwd: Path) -> None:
    command = shutil.which("openssl")
    if command is None:
        raise TlsUnavailableError("TLS certificates need the 'openssl' command, which is not on the PATH")
    done = subprocess.run([command, *args], cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise TlsUnavailableError(f"openssl {args[0]} failed ({done.returncode}): {done.stderr.strip()[-500:]}")


def _subject_alt_names(hosts: Sequence[str]) -> str:
    names = []
    for host in hosts:
        try:
            names.append(f"IP:{ipaddress.ip_address(host)}")
        except ValueError:
            if not host or any(c.isspace() or c in ",=" for c in host):
                raise ValueError(f"TLS host {host!r}: not an IP address or a DNS name") from None
            names.append(f"DNS:{host}")
    if not names:
        raise ValueError("TLS certificates need at least one host name or address")
    return ",".join(names)


#: ``openssl req`` configuration: the subject and the CA's extensions, then ``openssl_config``'s leaf section
_OPENSSL_CA_CONFIG = """[req]
distinguished_name = subject
prompt = no
[subject]
CN = {common_name}
[ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
"""


def openssl_config(section: str, key_usage: str) -> str:
    """An ``openssl`` configuration (``{common_name}`` and ``{alt_names}`` left to fill) with the CA's
    extensions and a leaf certificate's section ``section`` for ``key_usage`` (e.g. ``serverAuth``)."""
    return _OPENSSL_CA_CONFIG + f"""[{section}]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = {key_usage}
subjectAltName = {{alt_names}}
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
"""


_OPENSSL_CONFIG = openssl_config("server", "serverAuth")


def generate_tls_certificates(out_dir: str | Path, hosts: Sequence[str] = DEFAULT_TLS_HOSTS,
                              days: int = 30) -> dict[str, Path]:
    """A throwaway CA and a server certificate it signs, valid ``days`` days for ``hosts`` (IP
    addresses or DNS names: what the robots will connect to), made with the ``openssl``
    command: P-256 ECDSA keys, SHA-256 signatures. Writes ``ca.pem``, ``server.pem`` and
    ``server.key`` (mode 0600) into ``out_dir``; the CA's key never leaves a private
    temporary folder and is deleted. Returns ``{"ca": ..., "certificate": ..., "private_key": ...}``.
    :class:`TlsUnavailableError` without ``openssl``."""
    if days < 1:
        raise ValueError(f"TLS certificates: days must be >= 1, got {days}")
    alt_names = _subject_alt_names(hosts)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dslam-tls-") as work_dir:  # mode 0700
        work = Path(work_dir)
        for name, common_name in (("ca", "dslam throwaway CA"), ("server", "dslam server")):
            (work / f"{name}.cnf").write_text(_OPENSSL_CONFIG.format(common_name=common_name, alt_names=alt_names))
            _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key"], work)
            os.chmod(work / f"{name}.key", 0o600)
        _openssl(["req", "-new", "-x509", "-config", "ca.cnf", "-extensions", "ca", "-key", "ca.key", "-sha256",
                  "-days", str(days), "-out", "ca.pem"], work)
        _openssl(["req", "-new", "-config", "server.cnf", "-key", "server.key", "-out", "server.csr"], work)
        _openssl(["x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-sha256",
                  "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", "server.cnf",
                  "-extensions", "server", "-out", "server.pem"], work)
        paths = {"ca": out / "ca.pem", "certificate": out / "server.pem", "private_key": out / "server.key"}
        for name, path in (("ca.pem", paths["ca"]), ("server.pem", paths["certificate"]), ("server.key", paths["private_key"])):
            _write_secret(path, (work / name).read_text(encoding="ascii"))
    return paths


def generate_credentials(out_dir: str | Path, robots: Iterable[str], server_user: str = "server",
                         tls_hosts: Sequence[str] | None = None) -> dict[str, Path]:
    """Throwaway credentials for a server and ``robots``: random 128-bit passwords
    (:func:`secrets.token_urlsafe`), files as in the module docstring, mode 0600.
    ``tls_hosts``: also make TLS certificates valid for these hosts
    (:func:`generate_tls_certificates`) and name them in the JSON files.
    Returns ``{"server": server.json, "dictionary": users.txt, <robot>: <robot>.json, ...}``
    (with TLS also ``"ca"``, ``"certificate"``, ``"private_key"``)."""
    robots = [validate_robot_id(robot, "robot id") for robot in robots]
    if not robots:
        raise ValueError("generate_credentials: no robots")
    if len(set(robots)) != len(robots):
        raise ValueError(f"generate_credentials: robot ids repeat in {robots}")
    if server_user in robots:
        raise ValueError(f"generate_credentials: the server's user {server_user!r} is also a robot id")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {"server": out / "server.json", "dictionary": out / "users.txt"}
    server_tls: dict[str, str] = {}
    robot_tls: dict[str, str] = {}
    if tls_hosts is not None:
        certificates = generate_tls_certificates(out, tls_hosts)
        paths.update(certificates)
        robot_tls = {"root_ca": certificates["ca"].name}
        server_tls = {**robot_tls, "certificate": certificates["certificate"].name,
                      "private_key": certificates["private_key"].name}
    passwords = {robot: secrets.token_urlsafe(16) for robot in robots}
    _write_secret(paths["dictionary"], "".join(f"{robot}:{password}\n" for robot, password in passwords.items()))
    server = {"role": "server", "user": server_user, "password": secrets.token_urlsafe(16), "dictionary_file": "users.txt"}
    _write_secret(paths["server"], json.dumps({**server, **({"tls": server_tls} if server_tls else {})}, indent=1))
    for robot, password in passwords.items():
        paths[robot] = out / f"{robot}.json"
        entry = {"role": "robot", "user": robot, "password": password, **({"tls": robot_tls} if robot_tls else {})}
        _write_secret(paths[robot], json.dumps(entry, indent=1))
    return paths


def load_credentials(path: str | Path) -> Credentials:
    """Read a credentials JSON file (module docstring); ``ValueError`` naming the file and field
    for anything missing or malformed."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"credentials file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a JSON credentials file ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object with role, user and password")
    for name in ("role", "user", "password"):
        if not isinstance(data.get(name), str):
            raise ValueError(f"{path}: field {name!r} missing or not a string")
    dictionary = data.get("dictionary_file")
    if dictionary is not None:
        if not isinstance(dictionary, str):
            raise ValueError(f"{path}: field 'dictionary_file' must be a path string")
        dictionary = (path.parent / dictionary).resolve()
        if not dictionary.is_file():
            raise FileNotFoundError(f"{path}: dictionary_file {dictionary} not found")
    try:
        return Credentials(data["role"], data["user"], data["password"], dictionary, _load_tls(path, data.get("tls")))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def _load_tls(path: Path, entry: object) -> TlsFiles | None:
    """The ``"tls"`` entry of credentials file ``path`` (None when absent)."""
    if entry is None:
        return None
    if not isinstance(entry, dict) or not isinstance(entry.get("root_ca"), str):
        raise ValueError("field 'tls' must be an object with a 'root_ca' path")
    files: dict[str, Path | None] = {}
    for name in ("root_ca", "certificate", "private_key"):
        value = entry.get(name)
        if value is None:
            files[name] = None
            continue
        if not isinstance(value, str):
            raise ValueError(f"field 'tls.{name}' must be a path string")
        files[name] = (path.parent / value).resolve()
        if not files[name].is_file():
            raise FileNotFoundError(f"{path}: tls.{name} {files[name]} not found")
    return TlsFiles(files["root_ca"], files["certificate"], files["private_key"])


def read_dictionary(path: str | Path) -> dict[str, str]:
    """``{user: password}`` of a Zenoh ``user:password`` dictionary file (blank lines ignored)."""
    users: dict[str, str] = {}
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}:{number}: expected user:password")
        if user in users:
            raise ValueError(f"{path}:{number}: user {user!r} appears twice")
        users[user] = password
    return users


def access_control_config(robots: Iterable[str], keys: KeyScheme = KEYS, trusted: Iterable[str] = ()) -> dict:
    """Zenoh's ``access_control`` section for the server: deny by default, each robot allowed
    only what the module docstring's table lists, under its own id; egress allowed. ``trusted``:
    user names allowed everything (the server's own user, with which the server and the routers on
    its side log in to each other; see :func:`router_settings`)."""
    rules: list[dict] = [{
        "id": "to-robots", "permission": "allow", "flows": ["egress"],
        "messages": ["put", "declare_subscriber", "query", "declare_queryable", "reply"],
        "key_exprs": [keys.everything],
    }]
    subjects: list[dict] = []
    policies: list[dict] = []
    for robot in robots:
        validate_robot_id(robot, "access control robot id")
        own = {channel: keys.robot(robot, channel) for channel in Channel}
        allowed = {
            "put": [own[Channel.ODOM], own[Channel.CODE], own[Channel.HEARTBEAT]],
            "declare_subscriber": [own[Channel.ACK], own[Channel.MAP]],
            "declare_queryable": [own[Channel.IMAGE]],
            "reply": [own[Channel.IMAGE]],
            "query": [own[Channel.HEARTBEAT]],
        }
        names = []
        for message, key_exprs in allowed.items():
            names.append(f"{robot}-{message}")
            rules.append({"id": names[-1], "permission": "allow", "flows": ["ingress"], "messages": [message],
                          "key_exprs": key_exprs})
        subjects.append({"id": f"robot-{robot}", "usernames": [robot]})
        policies.append({"id": f"policy-{robot}", "rules": [*names, "to-robots"], "subjects": [f"robot-{robot}"]})
    trusted = list(trusted)
    if trusted:
        rules.append({"id": "infrastructure", "permission": "allow", "flows": ["ingress", "egress"],
                      "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                                   "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                      "key_exprs": [keys.everything]})
        subjects.append({"id": "infrastructure", "usernames": trusted})
        policies.append({"id": "policy-infrastructure", "rules": ["infrastructure"], "subjects": ["infrastructure"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def login_settings(credentials: Credentials) -> dict[str, str]:
    """Only the login of these credentials (user/password, and the CA to trust on ``tls/`` links):
    for a server that reaches its robots through routers holding the access control
    (:func:`router_settings`). A router does not log in to the sessions that connect to it, so a
    server's own access control would refuse the router's link: behind routers the server has none."""
    settings = {
        "transport/auth/usrpwd/user": json.dumps(credentials.user),
        "transport/auth/usrpwd/password": json.dumps(credentials.password),
    }
    if credentials.tls is not None:
        settings["transport/link/tls/root_ca_certificate"] = json.dumps(str(credentials.tls.root_ca))
    return settings


def router_settings(credentials: Credentials, folder: str | Path, keys: KeyScheme = KEYS) -> dict[str, str]:
    """Zenoh settings of a router on the server's side (``dslam router --credentials server.json``):
    robots log in to it with their own passwords and are held to the same per-robot access control
    as at the server; the server (with :func:`login_settings`) and the other routers log in with the
    server's user, which the access control trusts (the routers are the base station's
    infrastructure and hold its secrets).
    The router's dictionary is the robots' plus the server's user, written (owner-only) to
    ``folder/router-users.txt``; TLS as for the server."""
    if credentials.role != "server":
        raise ValueError(f"a router needs the server's credentials (server.json), got {credentials.role} credentials")
    assert credentials.dictionary_file is not None
    robots = read_dictionary(credentials.dictionary_file)
    if credentials.user in robots:
        raise ValueError(f"{credentials.dictionary_file}: the server's user {credentials.user!r} is also a robot")
    dictionary = Path(folder) / "router-users.txt"
    Path(folder).mkdir(parents=True, exist_ok=True)
    _write_secret(dictionary, "".join(f"{user}:{password}\n" for user, password in
                                      {**robots, credentials.user: credentials.password}.items()))
    settings = transport_settings(credentials, keys)
    settings["transport/auth/usrpwd/dictionary_file"] = json.dumps(str(dictionary))
    settings["access_control"] = json.dumps(access_control_config(robots, keys, trusted=[credentials.user]))
    return settings


def transport_settings(credentials: Credentials, keys: KeyScheme = KEYS) -> dict[str, str]:
    """Zenoh settings (``TransportConfig.extra``: path -> JSON5 value) for these credentials:
    the user/password login; for the server also the dictionary and the access control over
    the robots the dictionary names; with TLS the CA to trust and, for the server, its
    certificate and key (``transport/link/tls/*``; they apply to ``tls/`` endpoints)."""
    settings = {
        "transport/auth/usrpwd/user": json.dumps(credentials.user),
        "transport/auth/usrpwd/password": json.dumps(credentials.password),
    }
    if credentials.tls is not None:
        settings["transport/link/tls/root_ca_certificate"] = json.dumps(str(credentials.tls.root_ca))
        if credentials.tls.certificate is not None:
            settings["transport/link/tls/listen_certificate"] = json.dumps(str(credentials.tls.certificate))
            settings["transport/link/tls/listen_private_key"] = json.dumps(str(credentials.tls.private_key))
    if credentials.role == "server":
        robots = list(read_dictionary(credentials.dictionary_file))
        settings["transport/auth/usrpwd/dictionary_file"] = json.dumps(str(credentials.dictionary_file))
        settings["access_control"] = json.dumps(access_control_config(robots, keys))
    return settings
