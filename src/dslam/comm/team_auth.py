"""Authentication and access control in a team without a server (:mod:`dslam.team`): mutual TLS with
one certificate per robot, and the same Zenoh access control on every robot's router.

Why certificates, not passwords
-------------------------------
In a team every robot runs a Zenoh router that the other robots' routers log in to. With Zenoh's
user/password login each router would need every robot's password in its dictionary (the
dictionary holds the passwords themselves), so any robot could log in as any other. With mutual
TLS (Zenoh's ``transport/link/tls/enable_mtls``) each robot holds only its own private key and a
certificate, signed by the team's certificate authority (CA), whose common name (CN) is its robot
id; every router checks the certificate of every link against the CA, and Zenoh's access control
matches the link's CN (subject ``cert_common_names``). The CA's private key is deleted once the
certificates are signed (:func:`generate_team_credentials`): nobody can make another.

Who may do what (:func:`team_access_control_config`, default deny, every router the same)
-----------------------------------------------------------------------------------------
For a team member ``<id>`` (``<root>`` is ``dslam``):

===========================  ================================================================
message (ingress)             key expressions
===========================  ================================================================
``put``                       own: ``<root>/robot/<id>/{odom,code,heartbeat,team,replica}``;
                              host role: ``<root>/robot/*/ack``, ``<root>/map/*``
``declare_subscriber``        ``<root>/**`` (a host reads every robot's data; the standby the
                              host's replica; everyone the team statuses)
``query``                     own ``<root>/robot/<id>/heartbeat`` (resume, join); host role:
                              ``<root>/robot/*/image`` (image requests)
``declare_queryable``         own ``<root>/robot/<id>/image``; host role: ``<root>/robot/*/heartbeat``
``reply``                     own ``<root>/robot/<id>/image``; host role: ``<root>/robot/*/heartbeat``
===========================  ================================================================

Egress to a member: everything. An *observer* (a certificate of the team's CA whose CN is not a
member: a monitoring station, a map display) may only subscribe to ``<root>/map/*`` and
``<root>/robot/*/team`` and gets only those (egress ``put`` on them); in particular not the replica
stream, nor the robots' data, and it may publish nothing. Anyone without a certificate of the
team's CA gets no link at all (the TLS handshake fails); plain TCP to a ``tls/`` endpoint, likewise.

What an authenticated but malicious member can still do: read everything of the team (its data,
the replica stream: a member may be the standby); publish acknowledgements and map updates for any
robot (the host role, which any member may hold: the access control is static and cannot follow
the election) — a forged acknowledgement makes a robot drop messages from its outbox, so a
malicious member can lose data; answer any robot's resume query and join query (the host's
``heartbeat`` queryable) with a wrong answer; claim the host role in its own team status (the
election trusts statuses); send a wrong copy if it is the host. What it cannot do: publish
odometry, codes, heartbeats, team statuses or replica batches under another robot's id, or answer
another robot's image requests (the honest routers drop them on the link from its router, and
every :class:`~dslam.comm.transport.Transport` checks that a message's robot id is its key's);
log in as another robot (it does not hold the other's private key). The rule is enforced by the
*receiving* routers: a member's own router is the member's, so what matters is the access control
of the others on the link from it; traffic relayed through a member's router is held to that
member's rights, so the robots' routers should be fully meshed (every robot connects to every
other), as ``dslam agent --team`` is used in ``docs/team.md``.

Files (:func:`generate_team_credentials`)
-----------------------------------------
``ca.pem`` (the team's CA certificate), ``<id>.pem`` / ``<id>.key`` (a member's or observer's
certificate and private key, P-256 ECDSA, mode 0600), ``<id>.json``:
``{"role": "team" | "observer", "user": <id>, "team": [...], "observers": [...],
"tls": {"root_ca": "ca.pem", "certificate": "<id>.pem", "private_key": "<id>.key"}}``. Copy to a
robot only its own three files and ``ca.pem``.
"""
from __future__ import annotations

import json
import os
import secrets
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from dslam.comm.auth import DEFAULT_TLS_HOSTS, TlsFiles, _openssl, _subject_alt_names, _write_secret, openssl_config
from dslam.comm.keys import KEYS, Channel, KeyScheme
from dslam.comm.messages import validate_robot_id

__all__ = ["TeamCredentials", "generate_team_credentials", "load_team_credentials", "team_access_control_config",
           "team_client_settings", "team_router_settings"]

TeamRole = Literal["team", "observer"]

_CONFIG = openssl_config("member", "serverAuth, clientAuth")  # a member's router serves and connects


@dataclass(frozen=True)
class TeamCredentials:
    """One team process's identity: ``user`` (its robot id, the CN of its certificate), the
    ``team`` (members, in election order), the ``observers``, and its TLS files (CA, its
    certificate and key). ``role``: ``"team"`` (a member) or ``"observer"``."""

    role: TeamRole
    user: str
    team: tuple[str, ...]
    observers: tuple[str, ...]
    tls: TlsFiles

    def __post_init__(self) -> None:
        if self.role not in ("team", "observer"):
            raise ValueError(f"team credentials: role must be 'team' or 'observer', got {self.role!r}")
        validate_robot_id(self.user, "team credentials user")
        for name in (*self.team, *self.observers):
            validate_robot_id(name, "team credentials member or observer")
        if set(self.team) & set(self.observers):
            raise ValueError(f"team credentials: {sorted(set(self.team) & set(self.observers))} both member and observer")
        if (self.role == "team") != (self.user in self.team):
            raise ValueError(f"team credentials: {self.user!r} is a {self.role} but the team is {list(self.team)}")
        if self.tls.certificate is None:
            raise ValueError("team credentials need the process's own certificate and private key")


def generate_team_credentials(out_dir: str | Path, team: Sequence[str], observers: Iterable[str] = (),
                              hosts: Sequence[str] = DEFAULT_TLS_HOSTS, days: int = 30) -> dict[str, Path]:
    """A throwaway team CA and one certificate per member and observer (CN = its id; valid ``days``
    days for ``hosts``, the addresses or names the robots' routers are reached at, for both server
    and client use), signed with the ``openssl`` command; the CA's key is deleted after signing.
    Writes the files of the module docstring into ``out_dir``; returns ``{"ca": ca.pem, <id>:
    <id>.json, ...}``. :class:`~dslam.comm.auth.TlsUnavailableError` without ``openssl``."""
    team = [validate_robot_id(member, "team member") for member in team]
    observers = [validate_robot_id(name, "observer") for name in observers]
    everyone = team + observers
    if not team:
        raise ValueError("generate_team_credentials: no team members")
    if len(set(everyone)) != len(everyone):
        raise ValueError(f"generate_team_credentials: ids repeat in {everyone}")
    if days < 1:
        raise ValueError(f"team certificates: days must be >= 1, got {days}")
    alt_names = _subject_alt_names(hosts)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {"ca": out / "ca.pem"}
    with tempfile.TemporaryDirectory(prefix="dslam-team-tls-") as work_dir:  # mode 0700; the CA key dies with it
        work = Path(work_dir)
        (work / "ca.cnf").write_text(_CONFIG.format(common_name="dslam team CA", alt_names=alt_names))
        _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", "ca.key"], work)
        os.chmod(work / "ca.key", 0o600)
        _openssl(["req", "-new", "-x509", "-config", "ca.cnf", "-extensions", "ca", "-key", "ca.key", "-sha256",
                  "-days", str(days), "-out", "ca.pem"], work)
        _write_secret(paths["ca"], (work / "ca.pem").read_text(encoding="ascii"))
        for name in everyone:
            (work / f"{name}.cnf").write_text(_CONFIG.format(common_name=name, alt_names=alt_names))
            _openssl(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key"], work)
            _openssl(["req", "-new", "-config", f"{name}.cnf", "-key", f"{name}.key", "-out", f"{name}.csr"], work)
            _openssl(["x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-sha256",
                      "-set_serial", str(secrets.randbits(63)), "-days", str(days), "-extfile", f"{name}.cnf",
                      "-extensions", "member", "-out", f"{name}.pem"], work)
            for suffix in ("pem", "key"):
                _write_secret(out / f"{name}.{suffix}", (work / f"{name}.{suffix}").read_text(encoding="ascii"))
            entry = {"role": "team" if name in team else "observer", "user": name, "team": team, "observers": observers,
                     "tls": {"root_ca": "ca.pem", "certificate": f"{name}.pem", "private_key": f"{name}.key"}}
            paths[name] = out / f"{name}.json"
            _write_secret(paths[name], json.dumps(entry, indent=1))
    return paths


def load_team_credentials(path: str | Path) -> TeamCredentials:
    """Read a ``<id>.json`` of :func:`generate_team_credentials`; ``ValueError`` naming the file and
    field for anything missing or malformed, ``FileNotFoundError`` for a missing TLS file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"team credentials file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a JSON credentials file ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("role"), str) or not isinstance(data.get("user"), str):
        raise ValueError(f"{path}: expected a JSON object with role and user")
    if data["role"] not in ("team", "observer"):
        raise ValueError(f"{path}: role {data['role']!r}: not team credentials (made by 'dslam credentials --team')")
    for name in ("team", "observers"):
        if not isinstance(data.get(name), list) or not all(isinstance(x, str) for x in data[name]):
            raise ValueError(f"{path}: field {name!r} missing or not a list of ids")
    tls = data.get("tls")
    if not isinstance(tls, dict):
        raise ValueError(f"{path}: field 'tls' missing")
    files = {}
    for name in ("root_ca", "certificate", "private_key"):
        if not isinstance(tls.get(name), str):
            raise ValueError(f"{path}: field 'tls.{name}' missing or not a path")
        files[name] = (path.parent / tls[name]).resolve()
        if not files[name].is_file():
            raise FileNotFoundError(f"{path}: tls.{name} {files[name]} not found")
    try:
        return TeamCredentials(data["role"], data["user"], tuple(data["team"]), tuple(data["observers"]),
                               TlsFiles(files["root_ca"], files["certificate"], files["private_key"]))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def team_access_control_config(team: Iterable[str], observers: Iterable[str] = (), keys: KeyScheme = KEYS) -> dict:
    """Zenoh's ``access_control`` section of every team router (module docstring's table)."""
    team, observers = list(team), list(observers)
    everything = keys.everything
    rules: list[dict] = [
        {"id": "to-members", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "declare_subscriber", "query", "declare_queryable", "reply"], "key_exprs": [everything]},
        {"id": "member-subscribe", "permission": "allow", "flows": ["ingress"], "messages": ["declare_subscriber"],
         "key_exprs": [everything]},
        {"id": "host-put", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [keys.all_robots(Channel.ACK), keys.all_robots(Channel.MAP)]},
        {"id": "host-query", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [keys.all_robots(Channel.IMAGE)]},
        {"id": "host-serve", "permission": "allow", "flows": ["ingress"], "messages": ["declare_queryable", "reply"],
         "key_exprs": [keys.all_robots(Channel.HEARTBEAT)]},
    ]
    host_rules = ["to-members", "member-subscribe", "host-put", "host-query", "host-serve"]
    subjects: list[dict] = []
    policies: list[dict] = []
    for member in team:
        validate_robot_id(member, "team member")
        own = {channel: keys.robot(member, channel) for channel in Channel}
        allowed = {
            "put": [own[c] for c in (Channel.ODOM, Channel.CODE, Channel.HEARTBEAT, Channel.TEAM, Channel.REPLICA)],
            "query": [own[Channel.HEARTBEAT]],
            "declare_queryable": [own[Channel.IMAGE]],
            "reply": [own[Channel.IMAGE]],
        }
        names = []
        for message, key_exprs in allowed.items():
            names.append(f"{member}-{message}")
            rules.append({"id": names[-1], "permission": "allow", "flows": ["ingress"], "messages": [message],
                          "key_exprs": key_exprs})
        subjects.append({"id": f"member-{member}", "cert_common_names": [member]})
        policies.append({"id": f"policy-{member}", "rules": [*names, *host_rules], "subjects": [f"member-{member}"]})
    if observers:
        for name in observers:
            validate_robot_id(name, "observer")
        watched = [keys.all_robots(Channel.MAP), keys.all_robots(Channel.TEAM)]
        rules.append({"id": "observe-subscribe", "permission": "allow", "flows": ["ingress"],
                      "messages": ["declare_subscriber"], "key_exprs": watched})
        rules.append({"id": "observe-receive", "permission": "allow", "flows": ["egress"], "messages": ["put"],
                      "key_exprs": watched})
        subjects.append({"id": "observers", "cert_common_names": observers})
        policies.append({"id": "policy-observers", "rules": ["observe-subscribe", "observe-receive"],
                         "subjects": ["observers"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _tls_settings(credentials: TeamCredentials) -> dict[str, str]:
    tls = credentials.tls
    return {
        "transport/link/tls/root_ca_certificate": json.dumps(str(tls.root_ca)),
        "transport/link/tls/enable_mtls": "true",
        "transport/link/tls/connect_certificate": json.dumps(str(tls.certificate)),
        "transport/link/tls/connect_private_key": json.dumps(str(tls.private_key)),
    }


def team_client_settings(credentials: TeamCredentials) -> dict[str, str]:
    """Zenoh settings of a session that connects, with these credentials, to a team router's
    ``tls/`` endpoint (a robot's own sessions, an observer)."""
    return _tls_settings(credentials)


def team_router_settings(credentials: TeamCredentials, keys: KeyScheme = KEYS) -> dict[str, str]:
    """Zenoh settings of a member's router (:class:`dslam.team.TeamRouter`): its certificate on its
    ``tls/`` listen endpoints and on its links to the other routers, mutual TLS (a link without a
    certificate of the team's CA is refused), and the team's access control."""
    if credentials.role != "team":
        raise ValueError(f"a team router needs a member's credentials, got {credentials.role} credentials "
                         f"({credentials.user!r} is not in the team {list(credentials.team)})")
    settings = _tls_settings(credentials)
    settings["transport/link/tls/listen_certificate"] = json.dumps(str(credentials.tls.certificate))
    settings["transport/link/tls/listen_private_key"] = json.dumps(str(credentials.tls.private_key))
    settings["access_control"] = json.dumps(team_access_control_config(credentials.team, credentials.observers, keys))
    return settings
