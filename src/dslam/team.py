"""A team of robots without a dedicated server: one of them hosts the map, the next keeps a copy.

Every team robot runs, beside its agent, a :class:`TeamMember`. The map host runs the ordinary
:class:`~dslam.server.node.ServerNode` (the same :class:`~dslam.server.merge.MapServer`, store,
acknowledgements, map feed as ``dslam server``) in its own process; its standby keeps a copy of
the host's store, streamed commit by commit (:mod:`dslam.server.replica`). ``dslam server`` stays
what a fixed base station runs; a team needs none.

Election rule
-------------
The team is a fixed, ordered list of robot ids (``TeamConfig.members``, e.g. ``r0 r1 r2``); the
order is the election order. Every member puts a :class:`~dslam.comm.TeamStatus` on
``dslam/robot/<id>/team`` every ``status_every_s`` (0.2 s); a member is **alive** when its status
was heard within ``timeout_s`` (T, 2 s by default). A **quorum** is a majority of the members
(``TeamConfig.quorum`` to change it).

1. *Start* (term 0, no host known): once a quorum is alive and every member was heard (or T has
   passed since the start), the first alive member in the list is the host of term 1. Every
   member applies the same rule to what it heard (a member that hears itself named host of term
   1 by another before its own wait ends hosts too). A member that, at the end of its wait, has
   heard that the team is already at work (a member hosting, holding a copy, or a term above 1)
   never hosts on this rule: it follows.
2. *Follow*: a member that hears a status with a higher term adopts that term and its host. The
   host role is sticky: a member that comes back (a restart, a healed partition) follows the host
   in office even if it comes first in the list; a restarted host that hears itself named host
   does not host again (its copy of the map is gone with its process): it says it is not
   hosting, and its standby takes over after T. Two hosts claiming the same term (a start in
   which two members did not hear each other): the one earlier in the list keeps it.
3. *Standby*: the host picks its standby, the first alive member after itself in the list
   (cyclically), keeps it while it is alive, names it in its status and streams its store to it
   (a snapshot, then every commit).
4. *Takeover*: when the host has not been heard hosting for T s, its standby, if it holds a complete copy
   of the host's current stream and a quorum is alive, becomes the host of term + 1 and starts
   its server node from the copy. Nobody else takes over (a member without the copy would start
   an empty map).
5. *Acknowledgements*: the host acknowledges a robot only up to what its standby has confirmed
   holding, and only while it sees a quorum; without a standby (a team whose quorum is 1) on its
   own commit. So an acknowledged message is in two stores, and a host cut off from the
   majority acknowledges nothing more: the majority's new host has everything that was
   acknowledged, the robots' outboxes send it the rest again.

What it does not survive: the host and its standby lost within the time the standby needs to
take over (one copy); a team with fewer than a quorum alive has no host (robots keep their
outboxes and wait). A whole team restarted starts a new map (``dslam server`` resumes from its
store; a team does not, yet).

Network
-------
Each team process runs a Zenoh router (:class:`TeamRouter`, a session in Zenoh's own ``router``
mode) listening on the robot's endpoint and connected to the other robots' routers (or to
infrastructure routers); the agent, the team member and the host's server node are peers of that
local router. Routers route between each other (Zenoh's link-state routing), so the robots reach
the host wherever it runs, and losing one robot loses only its own router. With the team's
credentials (:mod:`dslam.comm.team_auth`) every link is mutual TLS with one certificate per robot
and every router runs the team's access control.

A member tells its robot when it hears a new host (``on_new_host``), so that the robot sends
what is not acknowledged at once instead of at its next resend.
"""
from __future__ import annotations

import json
import logging
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dslam.comm import KEYS, ReplicaBatch, TeamStatus
from dslam.comm.keys import Channel
from dslam.comm.messages import validate_robot_id
from dslam.comm.transport import Transport, TransportConfig
from dslam.server.replica import ReplicaReceiver, ReplicaSender
from dslam.server.store import ServerStore

__all__ = ["Election", "TeamConfig", "TeamMember", "TeamRouter", "HOST_DIR"]

log = logging.getLogger(__name__)

#: The folder (inside ``TeamConfig.out_dir``) of the host's store and outputs, and of the standby's copy.
HOST_DIR = "host"


@dataclass(frozen=True)
class TeamConfig:
    """One member's view of its team (see the module docstring).

    ``robot``: this member. ``members``: the team in election order (``robot`` among them).
    ``timeout_s``: T, a member not heard this long is lost (the host included: the takeover's
    trigger). ``status_every_s``: how often a status goes out. ``quorum``: members that must be
    alive for a host to be elected, take over or acknowledge (default: a majority).
    ``replica_resend_s``: a replica batch not confirmed this long is sent again. ``out_dir``:
    where the host writes its store and outputs (``out_dir/host``) and the standby its copy.
    """

    robot: str
    members: tuple[str, ...]
    out_dir: Path
    timeout_s: float = 2.0
    status_every_s: float = 0.2
    quorum: int | None = None
    replica_resend_s: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "members", tuple(self.members))
        for member in self.members:
            validate_robot_id(member, "TeamConfig.members")
        if len(set(self.members)) != len(self.members):
            raise ValueError(f"TeamConfig.members: {list(self.members)} names a robot twice")
        if self.robot not in self.members:
            raise ValueError(f"TeamConfig: robot {self.robot!r} is not in the team {list(self.members)}")
        if not 0 < self.status_every_s < self.timeout_s:
            raise ValueError(f"TeamConfig: status_every_s ({self.status_every_s}) must be > 0 and below timeout_s "
                             f"({self.timeout_s}), or every member would look lost between two statuses")
        if self.quorum is not None and not 1 <= self.quorum <= len(self.members):
            raise ValueError(f"TeamConfig.quorum: {self.quorum} outside 1..{len(self.members)}")
        if self.replica_resend_s <= 0:
            raise ValueError(f"TeamConfig.replica_resend_s: expected > 0, got {self.replica_resend_s}")

    @property
    def quorum_size(self) -> int:
        return self.quorum if self.quorum is not None else len(self.members) // 2 + 1


class Election:
    """The election rule of the module docstring, on what one member heard (no transport, no clock
    of its own: every call takes ``now_s``). ``term``, ``host``, ``standby`` are this member's view."""

    def __init__(self, config: TeamConfig, now_s: float) -> None:
        self.config = config
        self.me = config.robot
        self.term = 0
        self.host: str | None = None
        self.standby: str | None = None
        self.host_stream = 0  # the stream the host last named (its standby's copy must be of it)
        self.host_seen_s = now_s  # when the host was last heard hosting (or adopted)
        self._started_s = now_s
        self._bootstrapping = True  # until the first decision, at the end of the start's wait
        self._running = False  # some member hosts, holds a copy or is past term 1: the team ran before
        self._seen: dict[str, float] = {}
        self._order = {robot: i for i, robot in enumerate(config.members)}

    def heard(self, status: TeamStatus, now_s: float) -> None:
        """A member's status (own statuses and strangers are ignored)."""
        if status.robot == self.me or status.robot not in self._order:
            return
        self._seen[status.robot] = now_s
        if status.hosting or status.replica_stream > 0 or status.term >= 2:
            self._running = True
        if status.term > self.term and status.host is not None and status.host in self._order:
            self.term, self.host, self.standby, self.host_stream = status.term, status.host, None, 0
            self.host_seen_s = now_s
        elif (status.hosting and status.term == self.term and self.host is not None and status.robot != self.host
              and self._order[status.robot] < self._order[self.host]):
            self.host, self.standby, self.host_stream = status.robot, None, 0  # same term: the earlier one keeps it
            self.host_seen_s = now_s
        if status.robot == self.host and status.term == self.term and status.hosting and self.host != self.me:
            self.standby, self.host_stream, self.host_seen_s = status.standby, status.replica_stream, now_s

    def host_lost(self, now_s: float) -> bool:
        """The host (another member) has not been heard hosting for ``timeout_s``."""
        return self.host is not None and self.host != self.me and now_s - self.host_seen_s > self.config.timeout_s

    def alive(self, now_s: float) -> list[str]:
        """The members alive, in election order (this member always)."""
        return [m for m in self.config.members
                if m == self.me or now_s - self._seen.get(m, -float("inf")) <= self.config.timeout_s]

    def quorum(self, now_s: float) -> bool:
        return len(self.alive(now_s)) >= self.config.quorum_size

    def _after(self, robot: str, alive: list[str]) -> str | None:
        members = self.config.members
        start = self._order[robot]
        for k in range(1, len(members)):
            candidate = members[(start + k) % len(members)]
            if candidate in alive:
                return candidate
        return None

    def step(self, now_s: float, holds_copy: Callable[[str, int, int], bool]) -> str | None:
        """Apply the rule; returns ``"elected"`` (a first host, term 1), ``"takeover"`` (this member
        became the host from its copy) or None. ``holds_copy(host, term, stream)``: this member has a
        complete copy of that stream."""
        alive = self.alive(now_s)
        if self._bootstrapping:
            everyone = len(alive) == len(self.config.members)
            if not (len(alive) >= self.config.quorum_size and (everyone or now_s - self._started_s >= self.config.timeout_s)):
                return None
            self._bootstrapping = False
            if self._running:
                return None  # a team at work (this member restarted): follow, never host from nothing
            if self.term == 0:
                self.term, self.host = 1, alive[0]
            if self.host != self.me:
                return None
            self.standby = self._after(self.me, alive)
            self.host_seen_s = now_s
            return "elected"
        if self.host == self.me:
            if self.standby not in alive or self.standby == self.me:
                self.standby = self._after(self.me, alive)
            return None
        if self.host_lost(now_s) and self.standby == self.me and len(alive) >= self.config.quorum_size \
                and holds_copy(self.host, self.term, self.host_stream):
            self.term, self.host = self.term + 1, self.me
            self.standby = self._after(self.me, alive)
            return "takeover"
        return None


class TeamRouter:
    """A Zenoh router in this process (Zenoh's own router mode): ``listen`` is where this robot's
    sessions and the other robots' routers connect, ``connect`` the other routers. Multicast and
    gossip scouting stay off; ``extra``: further Zenoh settings (TLS, authentication)."""

    def __init__(self, listen: tuple[str, ...], connect: tuple[str, ...] = (), extra: dict[str, str] | None = None) -> None:
        if not listen:
            raise ValueError("TeamRouter: a router needs a listen endpoint (where this robot's sessions connect)")
        self.config = TransportConfig(mode="router", listen=tuple(listen), connect=tuple(connect), extra=extra or {})
        self.transport = Transport(self.config)

    @property
    def local_endpoint(self) -> str:
        return self.config.listen[0]

    def close(self) -> None:
        self.transport.close()


class _HostReplication:
    """The map host's :class:`~dslam.server.node.Replication`: the stream to the standby through the
    member's transport, acknowledgements limited by the standby's confirmations and the quorum."""

    def __init__(self, member: "TeamMember", sender: ReplicaSender) -> None:
        self.member, self.sender = member, sender

    def on_commit(self, store: ServerStore, ops: list) -> None:
        for batch in self.sender.on_commit(store, ops):
            self.member.publish(batch)

    def wants_commit(self) -> bool:
        return self.sender.snapshot_wanted()

    def ack_limit(self, robot: str) -> int | None:
        if not self.member.has_quorum():
            return 0  # cut off from the majority: acknowledge nothing more
        if self.sender.standby is None:
            return None if self.member.config.quorum_size == 1 else 0
        return self.sender.confirmed_seq(robot)

    def to_dict(self) -> dict:
        return self.sender.to_dict()


@dataclass
class _Event:
    t_s: float
    what: str
    detail: dict = field(default_factory=dict)


class TeamMember:
    """One robot's part in the team (module docstring): statuses, the election, the replica (as
    standby) and the server node (as host). ``transport``: a session config reaching the team
    (normally a peer of the local :class:`TeamRouter`); ``make_node(out_dir, transport, replication)``
    builds the host's :class:`~dslam.server.node.ServerNode` (the caller chooses its estimator and
    settings). :meth:`start`, then :meth:`stop` when the robot is done (a host first waits for its
    node to finish, up to ``host_wait_s``). ``events`` is the timeline, written to ``team.json``."""

    def __init__(self, config: TeamConfig, transport: TransportConfig,
                 make_node: Callable[[Path, TransportConfig, object], object],
                 on_new_host: Callable[[str, int], None] | None = None) -> None:
        self.config = config
        self.on_new_host = on_new_host
        self.transport_config = transport
        self.make_node = make_node
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self.election = Election(config, self._t0)
        self.host_dir = Path(config.out_dir) / HOST_DIR
        self.receiver = ReplicaReceiver(self.host_dir / "server.sqlite")
        self.sender: ReplicaSender | None = None
        self.node = None
        self._node_thread: threading.Thread | None = None
        self._replica_sub = None
        self._replica_from: str | None = None
        self.events: list[_Event] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.transport: Transport | None = None
        self.node_summary: dict | None = None
        self._last_status: tuple | None = None

    # -- plumbing ---------------------------------------------------------------------------

    def _now(self) -> float:
        return time.monotonic()

    def _event(self, what: str, **detail) -> None:
        self.events.append(_Event(round(time.monotonic() - self._t0, 3), what, detail))
        log.info("team %s: %s %s", self.config.robot, what, detail)

    def publish(self, message) -> None:
        if self.transport is not None and not self.transport.closed:
            self.transport.publish(message)

    def has_quorum(self) -> bool:
        with self._lock:
            return self.election.quorum(self._now())

    @property
    def hosting(self) -> bool:
        return self.node is not None and self._node_thread is not None and self._node_thread.is_alive()

    def start(self) -> "TeamMember":
        self.transport = Transport(self.transport_config)
        self.transport.subscribe(KEYS.all_robots(Channel.TEAM), self._on_status)
        self._thread = threading.Thread(target=self._loop, name=f"team-{self.config.robot}", daemon=True)
        self._thread.start()
        self._event("started", members=list(self.config.members), timeout_s=self.config.timeout_s,
                    quorum=self.config.quorum_size)
        return self

    def stop(self, host_wait_s: float = 60.0) -> None:
        """Stop (a host waits for its node's run to end first, at most ``host_wait_s``)."""
        if self._node_thread is not None:
            self._node_thread.join(timeout=host_wait_s)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            self._stop_node("stopped")
            if self._replica_sub is not None:
                self._replica_sub.close()
                self._replica_sub = None
            self.receiver.close()
        if self.transport is not None:
            self.transport.close()
        self.write()

    def write(self) -> dict:
        out = Path(self.config.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        report = {"robot": self.config.robot, "members": list(self.config.members), "timeout_s": self.config.timeout_s,
                  "quorum": self.config.quorum_size, "term": self.election.term, "host": self.election.host,
                  "standby": self.election.standby, "events": [vars(e) for e in self.events],
                  "replica": self.receiver.to_dict(), "sender": None if self.sender is None else self.sender.to_dict()}
        (out / "team.json").write_text(json.dumps(report, indent=1, default=str))
        return report

    # -- messages ---------------------------------------------------------------------------

    def _on_status(self, status, key: str) -> None:
        if not isinstance(status, TeamStatus):
            return
        with self._lock:
            before = (self.election.term, self.election.host)
            self.election.heard(status, self._now())
            if (self.election.term, self.election.host) != before:
                self._event("following", term=self.election.term, host=self.election.host, heard_from=status.robot)
                self._new_host(before)
            sender = self.sender
        if sender is not None and status.host == self.config.robot:
            if sender.on_confirmed(status.robot, status.term, status.replica_stream, status.replica_index,
                                   status.replica_complete):
                self._event("streaming", standby=status.robot, stream=sender.stream, why="the standby lost its copy")

    def _on_replica(self, batch, key: str) -> None:
        if not isinstance(batch, ReplicaBatch):
            return
        with self._lock:
            host, term, standby = self.election.host, self.election.term, self.election.standby
        if standby != self.config.robot or host is None:
            return
        if self.receiver.on_batch(batch, host, term):
            if batch.snapshot_end:
                self._event("copy complete", host=host, term=term, stream=batch.stream, index=batch.seq)
            self._send_status()  # the confirmation, at once

    def _status(self) -> TeamStatus:
        election = self.election
        hosting = self.hosting and election.host == self.config.robot
        if hosting and self.sender is not None:
            stream, index, complete = self.sender.stream, 0, False
        else:
            stream, index, complete = self.receiver.state()
        return TeamStatus(robot=self.config.robot, time_s=time.time() % 1e6, term=election.term, host=election.host,
                          standby=election.standby, hosting=hosting, replica_stream=stream, replica_index=index,
                          replica_complete=complete)

    def _send_status(self) -> None:
        with self._lock:
            status = self._status()
        self.publish(status)

    # -- the loop ---------------------------------------------------------------------------

    def _loop(self) -> None:
        next_status = 0.0
        while not self._stop.wait(min(0.05, self.config.status_every_s / 2)):
            now = self._now()
            try:
                with self._lock:
                    self._tick(now)
            except Exception:  # noqa: BLE001 - the team loop must keep running
                log.exception("team %s: tick failed", self.config.robot)
            if now >= next_status:
                next_status = now + self.config.status_every_s
                self._send_status()
            if self.sender is not None:
                for batch in self.sender.due(now, self.config.replica_resend_s):
                    self.publish(batch)

    def _tick(self, now: float) -> None:
        election = self.election
        before_alive = election.alive(now)
        event = election.step(now, self.receiver.holds)
        if event == "elected":
            self._event("elected", term=election.term, host=election.host, alive=before_alive)
        elif event == "takeover":
            self._event("host lost", host_was=self.receiver.host, term=election.term - 1, alive=before_alive)
        me = self.config.robot
        if event is not None and election.host == me and self.node is None and not self._stop.is_set():
            self._start_node(from_copy=event == "takeover")
            if event == "takeover":
                self._new_host((election.term - 1, self.receiver.host))
        elif election.host != me and self.node is not None:
            self._stop_node("deposed")
        if election.host == me and self.sender is not None:
            if self.sender.standby != election.standby:
                self.sender.follow(election.standby)
                self._event("streaming", standby=election.standby, stream=self.sender.stream)
        # the replica subscription: only while this member is the host's standby
        wanted = election.host if election.standby == me and election.host != me else None
        if wanted != self._replica_from:
            if self._replica_sub is not None:
                self._replica_sub.close()
                self._replica_sub = None
            if wanted is not None and self.transport is not None:
                self._replica_sub = self.transport.subscribe(KEYS.replica(wanted), self._on_replica)
                self._event("standby", host=wanted, term=election.term)
            self._replica_from = wanted

    def _new_host(self, before: tuple[int, str | None]) -> None:
        """(under the lock) the host changed: tell ``on_new_host`` (on a thread of its own: it may wait),
        not for the first host a member learns of (nothing was sent to another yet)."""
        term, host = self.election.term, self.election.host
        if self.on_new_host is None or host is None or before[1] is None:
            return
        threading.Thread(target=self.on_new_host, args=(host, term), name=f"team-{self.config.robot}-new-host",
                         daemon=True).start()

    def _start_node(self, from_copy: bool) -> None:
        election = self.election
        if self._replica_sub is not None:
            self._replica_sub.close()
            self._replica_sub = None
            self._replica_from = None
        self.receiver.close()
        if not from_copy and self.host_dir.exists():
            shutil.rmtree(self.host_dir)  # a first election starts a new map (module docstring)
        self.host_dir.mkdir(parents=True, exist_ok=True)
        self.sender = ReplicaSender(self.config.robot, election.term)
        tick = time.perf_counter()
        self.node = self.make_node(self.host_dir, self.transport_config, _HostReplication(self, self.sender))
        restored = getattr(self.node, "restored", None)
        self._event("hosting", term=election.term, from_copy=from_copy,
                    node_start_ms=round(1e3 * (time.perf_counter() - tick), 1),
                    restored=None if restored is None else {"inputs": restored.get("inputs"), "loops": restored.get("loops"),
                                                            "restore_ms": restored.get("restore_ms")})
        self.sender.follow(election.standby)
        if election.standby is not None:
            self._event("streaming", standby=election.standby, stream=self.sender.stream)

        def run() -> None:
            try:
                self.node_summary = self.node.run()
                self._event("host finished")
            except Exception as err:  # noqa: BLE001 - reported in the timeline
                log.exception("team %s: the server node failed", self.config.robot)
                self._event("host failed", error=f"{type(err).__name__}: {err}")

        self._node_thread = threading.Thread(target=run, name=f"team-{self.config.robot}-host", daemon=True)
        self._node_thread.start()
        self._send_status()

    def _stop_node(self, why: str) -> None:
        if self.node is None:
            return
        if self._node_thread is not None and self._node_thread.is_alive():
            self.node.stop()
            self._node_thread.join(timeout=30.0)
            self._event(f"host {why}")
        self.node = None
        self._node_thread = None
        self.sender = None
