"""A thin adapter over Zenoh (eclipse-zenoh 1.10): typed publish, subscribe, query and serve.

Only this module imports ``zenoh``. Everything that crosses it is a
:mod:`dslam.comm.messages` message; every byte is counted in a :class:`TrafficLog`; every
payload that does not decode (or arrives under another robot's key) is counted in an
:class:`ErrorLog` and dropped, and never reaches the application's callback.

Configuration (:class:`TransportConfig`)
----------------------------------------
Explicit endpoints only: ``listen`` (e.g. ``tcp/127.0.0.1:7447``) and ``connect``; multicast
scouting and gossip are **off** unless turned on, so a session finds nobody it was not told
about and opens no UDP socket (Zenoh's defaults would open a multicast socket and listen on
all interfaces). Shared memory is off too, so that local runs measure what a network would
carry. Mode ``peer`` (default), ``client`` (through a Zenoh router or a peer that accepts
clients) or ``router``. Measured on Zenoh 1.10 over loopback:

* peers that ``connect`` to one listening peer (the server) reach it, but the hub does not
  relay between them; a ``client`` connected to the hub does receive what the peers publish
  (a logger should connect as a client);
* a peer whose ``connect`` endpoint is not up yet still opens (after about 0.5 s) and keeps
  retrying, so an agent may start before the server, and reconnects after a server restart.

Threads
-------
Callbacks run on Zenoh's threads. They must return quickly: hand work to a queue
(:meth:`Transport.inbox` does exactly that, with a bounded queue). An exception in a callback
is logged and counted (reason ``handler_error``); the thread keeps delivering.
"""
from __future__ import annotations

import json
import logging
import queue
import re
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import zenoh

from dslam.comm.keys import KEYS, KeyScheme
from dslam.comm.messages import (
    DEFAULT_LIMITS,
    DecodeLimits,
    Heartbeat,
    MapRequest,
    Message,
    MessageError,
    TeamStatus,
    decode,
    encode,
)
from dslam.comm.traffic import MALFORMED, UNKNOWN_ROBOT, TrafficLog

__all__ = [
    "ErrorLog",
    "ErrorRecord",
    "Inbox",
    "Subscription",
    "Transport",
    "TransportConfig",
    "TransportError",
    "free_tcp_port",
    "loopback_endpoint",
]

log = logging.getLogger("dslam.comm")

Mode = Literal["peer", "client", "router"]
_ENDPOINT = re.compile(r"(tcp|tls|udp|quic|ws|unixsock-stream)/[^\s#]+(#[^\s]*)?")


class TransportError(RuntimeError):
    """Zenoh could not open the session (e.g. the listen port is taken), or it is closed."""


def loopback_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/127.0.0.1:PORT``."""
    if not 1 <= int(port) <= 65535:
        raise ValueError(f"TCP port {port} outside 1..65535")
    return f"tcp/{host}:{int(port)}"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (the OS picks it; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the Zenoh network.

    Attributes:
        mode: ``"peer"``, ``"client"`` (needs ``connect``) or ``"router"``.
        listen: endpoints to accept connections on, e.g. ``("tcp/127.0.0.1:7447",)``.
        connect: endpoints to connect to.
        multicast_scouting: UDP multicast discovery (off: nothing is discovered or announced).
        gossip_scouting: learning peers from connected peers (off).
        shared_memory: Zenoh's shared-memory transport between local processes (off).
        extra: further Zenoh settings as ``{path: JSON5 value}`` (e.g. TLS certificates,
            ``transport/auth/usrpwd/...``), inserted last. Zenoh rejects unknown paths, so a
            typo fails at open instead of being ignored.
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    shared_memory: bool = False
    extra: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"transport mode must be 'peer', 'client' or 'router', got {self.mode!r}")
        for endpoint in self.listen + self.connect:
            if not isinstance(endpoint, str) or _ENDPOINT.fullmatch(endpoint) is None:
                raise ValueError(f"endpoint {endpoint!r}: expected PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client needs at least one connect endpoint (a router or a peer to attach to)")
        if not (self.listen or self.connect or self.multicast_scouting):
            raise ValueError("no listen or connect endpoint and no scouting: this session could reach nobody")

    @classmethod
    def listening(cls, port: int, host: str = "127.0.0.1", mode: Mode = "peer") -> "TransportConfig":
        """A session that accepts connections on ``tcp/HOST:PORT`` (the server's side)."""
        return cls(mode=mode, listen=(loopback_endpoint(port, host),))

    @classmethod
    def connecting(cls, port: int, host: str = "127.0.0.1", mode: Mode = "peer") -> "TransportConfig":
        """A session that connects to ``tcp/HOST:PORT`` (an agent's side)."""
        return cls(mode=mode, connect=(loopback_endpoint(port, host),))

    def zenoh_settings(self) -> dict[str, Any]:
        """The Zenoh configuration paths this config sets, with their values (JSON-ready)."""
        settings: dict[str, Any] = {
            "mode": self.mode,
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/gossip/enabled": self.gossip_scouting,
            "transport/shared_memory/enabled": self.shared_memory,
        }
        return settings

    def to_zenoh(self) -> zenoh.Config:
        """A ``zenoh.Config`` with exactly these settings; ``TransportError`` for a bad ``extra`` path."""
        config = zenoh.Config()
        for path, value in self.zenoh_settings().items():
            config.insert_json5(path, json.dumps(value))
        for path, value in self.extra.items():
            try:
                config.insert_json5(path, value)
            except zenoh.ZError as err:
                raise TransportError(f"Zenoh setting {path!r} = {value!r} rejected: {err}") from None
        return config


@dataclass(frozen=True)
class ErrorRecord:
    """One rejected payload or failed callback."""

    time_s: float
    key: str
    reason: str
    detail: str


class ErrorLog:
    """Thread-safe counts of rejected input and callback failures, and the latest ``keep`` of them.

    Reasons are :attr:`MessageError.reason` tags (``"bad_checksum"``, ``"truncated"``,
    ``"key_mismatch"``, ...), ``"handler_error"`` (the application's callback raised),
    ``"error_reply"`` (a queryable answered with an error) and ``"inbox_full"``.
    """

    def __init__(self, keep: int = 100):
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._recent: deque[ErrorRecord] = deque(maxlen=keep)

    def record(self, key: str, reason: str, detail: str) -> None:
        with self._lock:
            self._counts[reason] += 1
            self._recent.append(ErrorRecord(time.time(), key, reason, detail))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        """``{reason: count}``."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    def recent(self) -> list[ErrorRecord]:
        """The latest records, oldest first."""
        with self._lock:
            return list(self._recent)

    def to_dict(self) -> dict:
        return {"counts": self.counts(), "recent": [vars(r) for r in self.recent()]}


class Subscription:
    """A declared subscriber or queryable; :meth:`close` undeclares it (idempotent)."""

    def __init__(self, entity: Any, key_expr: str):
        self._entity = entity
        self.key_expr = key_expr
        self.delivered = 0
        self.rejected = 0
        self._closed = False

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._entity.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed, which undeclared it

    def __enter__(self) -> "Subscription":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class Inbox:
    """A bounded queue of ``(message, key)`` filled by a subscription; full means dropped (counted)."""

    def __init__(self, maxsize: int):
        self.queue: queue.Queue[tuple[Message, str]] = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.subscription: Subscription | None = None

    def get(self, timeout_s: float | None = None) -> tuple[Message, str] | None:
        """The next ``(message, key)``, or ``None`` after ``timeout_s`` seconds without one."""
        try:
            return self.queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[tuple[Message, str]]:
        """Everything queued now."""
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                return out

    def close(self) -> None:
        if self.subscription is not None:
            self.subscription.close()


MessageCallback = Callable[[Message, str], None]
QueryHandler = Callable[[Message, str], "Message | None"]


class Transport:
    """One Zenoh session that speaks dslam messages.

    Args:
        config: endpoints and mode (:class:`TransportConfig`).
        traffic: where bytes are counted (a new :class:`TrafficLog` when omitted).
        keys: the key scheme (:data:`dslam.comm.keys.KEYS`).
        limits: what decoding accepts.
        check_keys: reject a message whose robot or type does not match its key.

    Raises :class:`TransportError` when Zenoh cannot open the session (e.g. the port is taken).
    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        config: TransportConfig,
        *,
        traffic: TrafficLog | None = None,
        keys: KeyScheme = KEYS,
        limits: DecodeLimits = DEFAULT_LIMITS,
        check_keys: bool = True,
    ):
        self.config = config
        self.traffic = traffic if traffic is not None else TrafficLog()
        self.errors = ErrorLog()
        self.keys = keys
        self.limits = limits
        self.check_keys = check_keys
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._subscriptions: list[Subscription] = []
        try:
            self._session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as err:
            raise TransportError(f"cannot open a Zenoh session with {config.zenoh_settings()}: {err}") from None
        self._closed = False

    # lifecycle -----------------------------------------------------------------------------
    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subscriptions, self._subscriptions = self._subscriptions, []
            publishers, self._publishers = self._publishers, {}
        for sub in subscriptions:
            sub.close()
        for pub in publishers.values():
            pub.undeclare()
        self._session.close()

    def _require_open(self) -> None:
        if self._closed:
            raise TransportError("the transport is closed")

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self._session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers and routers this session is connected to."""
        info = self._session.info
        return [str(z) for z in info.peers_zid()] + [str(z) for z in info.routers_zid()]

    def wait_for_peers(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Wait until at least ``count`` peers or routers are connected; ``False`` on timeout."""
        return _poll(lambda: len(self.peers()) >= count, timeout_s)

    def wait_for_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        """Wait until some subscriber (local or remote) matches ``key``; ``False`` on timeout.

        Zenoh keeps nothing for late subscribers: publish after this returns ``True`` when the
        first messages must not be lost.
        """
        self._require_open()
        publisher = self._publisher(key, block=True)
        return _poll(lambda: publisher.matching_status.matching, timeout_s)

    def wait_for_queryable(self, key: str, timeout_s: float = 5.0) -> bool:
        """Wait until some queryable matches ``key``; ``False`` on timeout."""
        self._require_open()
        querier = self._session.declare_querier(key)
        try:
            return _poll(lambda: querier.matching_status.matching, timeout_s)
        finally:
            querier.undeclare()

    # sending -------------------------------------------------------------------------------
    def _publisher(self, key: str, block: bool) -> Any:
        with self._lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                publisher = self._session.declare_publisher(key, congestion_control=congestion)
                self._publishers[key] = publisher
            return publisher

    def publish(self, message: Message, key: str | None = None) -> int:
        """Encode and put ``message`` on its key (:meth:`KeyScheme.for_message`, or ``key``).

        Data messages block when Zenoh's queues are full (congestion control BLOCK) rather than
        being dropped; heartbeats, map requests and team statuses (all repeated while they
        matter) are dropped instead. Returns the bytes sent.
        """
        self._require_open()
        key = key if key is not None else self.keys.for_message(message)
        data = encode(message)
        self._publisher(key, block=not isinstance(message, (Heartbeat, MapRequest, TeamStatus))).put(data)
        self.traffic.record("sent", message.TYPE.label, message.robot, len(data))
        return len(data)

    def publish_bytes(self, key: str, data: bytes) -> int:
        """Put raw ``data`` on ``key`` (for tools and tests that inject arbitrary bytes).

        Counted as sent under the kind its header names when it decodes, else ``malformed``.
        """
        self._require_open()
        data = bytes(data)
        self._publisher(key, block=True).put(data)
        kind, robot = self._classify(key, data)
        self.traffic.record("sent", kind, robot, len(data))
        return len(data)

    def _classify(self, key: str, data: bytes) -> tuple[str, str]:
        try:
            message = decode(data, self.limits)
            return message.TYPE.label, message.robot
        except MessageError:
            return MALFORMED, self._robot_of_key(key)

    def _robot_of_key(self, key: str) -> str:
        try:
            return self.keys.parse(key).robot
        except MessageError:
            return UNKNOWN_ROBOT

    # receiving -----------------------------------------------------------------------------
    def _accept(self, key: str, data: bytes) -> Message | MessageError:
        """Decode and key-check one received payload and count it; the message, or why not."""
        try:
            message = decode(data, self.limits)
            if self.check_keys:
                self.keys.check(key, message)
        except MessageError as err:
            self.traffic.record("received", MALFORMED, self._robot_of_key(key), len(data))
            self.errors.record(key, err.reason, str(err))
            log.debug("rejected %d bytes on %s: %s", len(data), key, err)
            return err
        self.traffic.record("received", message.TYPE.label, message.robot, len(data))
        return message

    def subscribe(
        self, key_expr: str, callback: MessageCallback, *, on_error: Callable[[str, str], None] | None = None
    ) -> Subscription:
        """Call ``callback(message, key)`` for every valid message on ``key_expr`` (wildcards allowed).

        Invalid payloads are counted in :attr:`errors` (and passed to ``on_error(key, reason)``
        when given) and never reach ``callback``. Runs on a Zenoh thread (see the module notes).
        """
        self._require_open()
        subscription: Subscription

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            message = self._accept(key, sample.payload.to_bytes())
            if isinstance(message, MessageError):
                subscription.rejected += 1
                if on_error is not None:
                    self._call_safely(on_error, key, message.reason)
                return
            subscription.delivered += 1
            self._call_safely(callback, message, key)

        subscription = Subscription(self._session.declare_subscriber(key_expr, on_sample), key_expr)
        with self._lock:
            self._subscriptions.append(subscription)
        return subscription

    def inbox(self, key_expr: str, maxsize: int = 10_000) -> Inbox:
        """Subscribe ``key_expr`` into a bounded :class:`Inbox` (messages beyond ``maxsize``
        queued are dropped and counted as ``inbox_full``)."""
        box = Inbox(maxsize)

        def put(message: Message, key: str) -> None:
            try:
                box.queue.put_nowait((message, key))
            except queue.Full:
                box.dropped += 1
                self.errors.record(key, "inbox_full", f"{type(message).__name__} seq {message.seq} dropped")

        box.subscription = self.subscribe(key_expr, put)
        return box

    def _call_safely(self, function: Callable[..., Any], *args: Any) -> Any:
        try:
            return function(*args)
        except Exception as err:  # noqa: BLE001 - a failing callback must not stop Zenoh's thread
            key = args[1] if len(args) > 1 and isinstance(args[1], str) else str(args[0])
            self.errors.record(key, "handler_error", f"{type(err).__name__}: {err}")
            log.exception("dslam.comm callback %s failed", getattr(function, "__name__", function))
            return None

    # queries -------------------------------------------------------------------------------
    def serve(self, key_expr: str, handler: QueryHandler) -> Subscription:
        """Answer queries on ``key_expr``: ``handler(request, key)`` returns the reply message.

        A request that does not decode, a handler that raises or returns ``None`` gets an error
        reply (its text names the reason) instead of silence, so the asker does not wait for
        its timeout. The reply travels on the reply message's own key.
        """
        self._require_open()
        subscription: Subscription

        def on_query(query: zenoh.Query) -> None:
            key = str(query.key_expr)
            try:
                self._answer(query, key, handler, subscription)
            except Exception as err:  # noqa: BLE001 - never let a query kill Zenoh's thread
                self.errors.record(key, "handler_error", f"{type(err).__name__}: {err}")
                log.exception("dslam.comm queryable on %s failed", key)
            finally:
                query.drop()

        subscription = Subscription(self._session.declare_queryable(key_expr, on_query), key_expr)
        with self._lock:
            self._subscriptions.append(subscription)
        return subscription

    def _answer(self, query: zenoh.Query, key: str, handler: QueryHandler, subscription: Subscription) -> None:
        payload = query.payload
        request = self._accept(key, payload.to_bytes() if payload is not None else b"")
        if isinstance(request, MessageError):
            subscription.rejected += 1
            self._reply_error(query, key, f"{request.reason}: {request}")
            return
        subscription.delivered += 1
        try:
            reply = handler(request, key)
        except Exception as err:  # noqa: BLE001 - the asker gets an error reply instead
            self.errors.record(key, "handler_error", f"{type(err).__name__}: {err}")
            log.exception("dslam.comm query handler for %s failed", key)
            self._reply_error(query, key, f"handler_error: {type(err).__name__}")
            return
        if reply is None:
            self._reply_error(query, key, f"unavailable: no reply to {type(request).__name__}")
            return
        data = encode(reply)
        query.reply(self.keys.for_message(reply), data)
        self.traffic.record("sent", reply.TYPE.label, reply.robot, len(data))

    def _reply_error(self, query: zenoh.Query, key: str, text: str) -> None:
        data = text.encode("utf-8", "replace")[:1024]
        query.reply_err(data)
        self.traffic.record("sent", "error_reply", self._robot_of_key(key), len(data))

    def request(
        self, key: str, message: Message, *, timeout_s: float = 2.0, expect: type[Message] | None = None,
        error_replies: list[str] | None = None,
    ) -> Message | None:
        """Send ``message`` as a query to ``key`` and return the first valid reply (of type
        ``expect`` when given), or ``None`` when none came within ``timeout_s`` seconds or the
        queryable answered with an error (counted in :attr:`errors` as ``error_reply``; its text,
        which starts with the reason, e.g. ``unsupported_version: ...``, is appended to
        ``error_replies`` when given)."""
        self._require_open()
        data = encode(message)
        self.traffic.record("sent", message.TYPE.label, message.robot, len(data))
        result: Message | None = None
        for reply in self._session.get(key, payload=data, timeout=timeout_s):
            if reply.ok is None:
                text = reply.err.payload.to_bytes() if reply.err is not None else b""
                self.traffic.record("received", "error_reply", self._robot_of_key(key), len(text))
                self.errors.record(key, "error_reply", text.decode("utf-8", "replace"))
                if error_replies is not None:
                    error_replies.append(text.decode("utf-8", "replace"))
                continue
            sample = reply.ok
            answer = self._accept(str(sample.key_expr), sample.payload.to_bytes())
            if isinstance(answer, MessageError):
                continue
            if expect is not None and not isinstance(answer, expect):
                self.errors.record(key, "unexpected_reply", f"{type(answer).__name__}, expected {expect.__name__}")
                continue
            if result is None:
                result = answer
        return result


def _poll(condition: Callable[[], bool], timeout_s: float, period_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if condition():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(period_s)
