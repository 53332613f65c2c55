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

What this does not give: confidentiality (Zenoh's user/password exchange does not encrypt the
session: use ``tls/`` endpoints with certificates for that, see the README) and the robots
authenticating the server (TLS with a CA the robots trust). The generated credentials
(:func:`generate_credentials`) are throwaway secrets for demos and tests, stored in plain files
readable only by their owner.

Files
-----
``server.json``: ``{"role": "server", "user": ..., "password": ..., "dictionary_file": "users.txt"}``
(the dictionary path relative to the JSON file); ``users.txt``: one ``robot:password`` per line;
``<robot>.json``: ``{"role": "robot", "user": <robot id>, "password": ...}``.
"""
from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from dslam.comm.keys import KEYS, Channel, KeyScheme
from dslam.comm.messages import validate_robot_id

__all__ = [
    "Credentials",
    "access_control_config",
    "generate_credentials",
    "load_credentials",
    "read_dictionary",
    "transport_settings",
]

Role = Literal["server", "robot"]


@dataclass(frozen=True)
class Credentials:
    """One process's login. ``role``: ``"server"`` or ``"robot"`` (then ``user`` is its robot id).
    ``dictionary_file``: the server's ``user:password`` file (None for a robot)."""

    role: Role
    user: str
    password: str
    dictionary_file: Path | None = None

    def __post_init__(self) -> None:
        if self.role not in ("server", "robot"):
            raise ValueError(f"credentials: role must be 'server' or 'robot', got {self.role!r}")
        if not self.password:
            raise ValueError(f"credentials of {self.user!r}: empty password")
        if self.role == "robot":
            validate_robot_id(self.user, "credentials user (a robot id)")
        if self.role == "server" and self.dictionary_file is None:
            raise ValueError("server credentials need a dictionary_file (the robots' user:password file)")

    def __repr__(self) -> str:  # never print the secret
        return f"Credentials(role={self.role!r}, user={self.user!r}, password='***', dictionary_file={self.dictionary_file!r})"


def _write_secret(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable and writable by the owner only (0600)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.chmod(path, 0o600)


def generate_credentials(out_dir: str | Path, robots: Iterable[str], server_user: str = "server") -> dict[str, Path]:
    """Throwaway credentials for a server and ``robots``: random 128-bit passwords
    (:func:`secrets.token_urlsafe`), files as in the module docstring, mode 0600.
    Returns ``{"server": server.json, "dictionary": users.txt, <robot>: <robot>.json, ...}``."""
    robots = [validate_robot_id(robot, "robot id") for robot in robots]
    if not robots:
        raise ValueError("generate_credentials: no robots")
    if len(set(robots)) != len(robots):
        raise ValueError(f"generate_credentials: robot ids repeat in {robots}")
    if server_user in robots:
        raise ValueError(f"generate_credentials: the server's user {server_user!r} is also a robot id")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    passwords = {robot: secrets.token_urlsafe(16) for robot in robots}
    paths: dict[str, Path] = {"server": out / "server.json", "dictionary": out / "users.txt"}
    _write_secret(paths["dictionary"], "".join(f"{robot}:{password}\n" for robot, password in passwords.items()))
    _write_secret(paths["server"], json.dumps({"role": "server", "user": server_user, "password": secrets.token_urlsafe(16),
                                               "dictionary_file": "users.txt"}, indent=1))
    for robot, password in passwords.items():
        paths[robot] = out / f"{robot}.json"
        _write_secret(paths[robot], json.dumps({"role": "robot", "user": robot, "password": password}, indent=1))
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
        return Credentials(data["role"], data["user"], data["password"], dictionary)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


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


def access_control_config(robots: Iterable[str], keys: KeyScheme = KEYS) -> dict:
    """Zenoh's ``access_control`` section for the server: deny by default, each robot allowed
    only what the module docstring's table lists, under its own id; egress allowed."""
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
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def transport_settings(credentials: Credentials, keys: KeyScheme = KEYS) -> dict[str, str]:
    """Zenoh settings (``TransportConfig.extra``: path -> JSON5 value) for these credentials:
    the user/password login; for the server also the dictionary and the access control over
    the robots the dictionary names."""
    settings = {
        "transport/auth/usrpwd/user": json.dumps(credentials.user),
        "transport/auth/usrpwd/password": json.dumps(credentials.password),
    }
    if credentials.role == "server":
        robots = list(read_dictionary(credentials.dictionary_file))
        settings["transport/auth/usrpwd/dictionary_file"] = json.dumps(str(credentials.dictionary_file))
        settings["access_control"] = json.dumps(access_control_config(robots, keys))
    return settings
