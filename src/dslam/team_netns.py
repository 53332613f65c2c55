"""A lab network for tests and benchmarks: each host (robots, a base station) in its own Linux
network namespace, linked by a veth pair to a *core* namespace where the Zenoh routers run.

Host ``i`` gets the subnet ``10.77.<i>.0/24``: its end is ``.2``, the core's end ``.1``. A link can
be shaped (``tc netem``: rate, delay, loss; a token bucket where the kernel has no ``sch_netem``,
as in the reliability tests) and cut (``ip link set ... down``). Needs root and iproute2 (``ip``,
``tc``); :class:`NetnsUnavailable` says why it cannot be made, so that a test can skip. Only
namespaces named with this topology's tag are made, and :meth:`NetnsTopology.delete` removes them
(which removes their veth pairs). Nothing leaves the namespaces made here.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass

__all__ = ["LinkShape", "NetnsTopology", "NetnsUnavailable", "sh"]


class NetnsUnavailable(RuntimeError):
    """The namespaces cannot be made here (not root, no iproute2, no capability)."""


def sh(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    """Run a command (inside namespace ``ns`` when given); ``CalledProcessError`` on failure when ``check``."""
    command = (["ip", "netns", "exec", ns] if ns else []) + list(args)
    return subprocess.run(command, check=check, capture_output=True, text=True, timeout=30)


@dataclass(frozen=True)
class LinkShape:
    """A constrained link, each way: ``rate_kbit``, ``delay_ms``, ``loss_percent`` (netem)."""

    rate_kbit: int = 1000
    delay_ms: int = 100
    loss_percent: float = 5.0


class NetnsTopology:
    """Hosts ``names`` (e.g. ``["base", "r0", "r1"]``), each in its namespace, linked to the core.

    Use as a context manager (made on entry, deleted on exit). ``shape``: shaping of every link of
    a host in ``shaped`` (default: all but ``"base"``); ``kinds`` says what was applied
    (``"netem"`` or ``"tbf"``, the latter a 1 Mbit/s-style token bucket with no delay or loss)."""

    def __init__(self, names: list[str], shape: LinkShape | None = LinkShape(), shaped: set[str] | None = None,
                 tag: str | None = None) -> None:
        if len(names) > 250:
            raise ValueError("NetnsTopology: at most 250 hosts (one /24 each)")
        self.names = list(names)
        self.shape = shape
        self.shaped = set(shaped) if shaped is not None else {n for n in names if n != "base"}
        self.tag = tag or f"{os.getpid() % 10000}"
        self.core = f"dsc{self.tag}"
        self.kinds: set[str] = set()
        self._made: list[str] = []

    # -- names and addresses ----------------------------------------------------------------

    def ns(self, name: str) -> str:
        return f"ds{self.names.index(name)}n{self.tag}"

    def core_ip(self, name: str) -> str:
        return f"10.77.{self.names.index(name)}.1"

    def far_ip(self, name: str) -> str:
        return f"10.77.{self.names.index(name)}.2"

    def interfaces(self, name: str) -> tuple[str, str]:
        """(core end, host end) of ``name``'s veth pair (interface names: at most 15 characters)."""
        index = self.names.index(name)
        return f"dsc{index}x{self.tag}", f"dsh{index}x{self.tag}"

    def exec_prefix(self, name: str | None) -> list[str]:
        """The command prefix that runs a program in ``name``'s namespace (None: the core's)."""
        return ["ip", "netns", "exec", self.core if name is None else self.ns(name)]

    # -- lifecycle --------------------------------------------------------------------------

    def create(self) -> "NetnsTopology":
        if os.geteuid() != 0:
            raise NetnsUnavailable("network namespaces need root")
        for tool in ("ip", "tc"):
            if shutil.which(tool) is None:
                raise NetnsUnavailable(f"'{tool}' not found (install the Debian package iproute2)")
        try:
            sh("ip", "netns", "add", self.core)
        except subprocess.CalledProcessError as err:
            raise NetnsUnavailable(f"cannot create a network namespace: {err.stderr.strip()}") from None
        self._made.append(self.core)
        try:
            sh("ip", "link", "set", "lo", "up", ns=self.core)
            for name in self.names:
                ns = self.ns(name)
                sh("ip", "netns", "add", ns)
                self._made.append(ns)
                sh("ip", "link", "set", "lo", "up", ns=ns)
                core_end, far_end = self.interfaces(name)
                sh("ip", "link", "add", core_end, "netns", self.core, "type", "veth", "peer", "name", far_end, "netns", ns)
                for namespace, interface, address in ((self.core, core_end, self.core_ip(name)),
                                                      (ns, far_end, self.far_ip(name))):
                    sh("ip", "addr", "add", f"{address}/24", "dev", interface, ns=namespace)
                    sh("ip", "link", "set", interface, "up", ns=namespace)
                if self.shape is not None and name in self.shaped:
                    self.kinds.add(self._shape(core_end, self.core))
                    self.kinds.add(self._shape(far_end, ns))
        except BaseException:
            self.delete()
            raise
        return self

    def _shape(self, interface: str, ns: str) -> str:
        shape = self.shape
        assert shape is not None
        try:
            sh("tc", "qdisc", "add", "dev", interface, "root", "netem", "delay", f"{shape.delay_ms}ms", "loss",
               f"{shape.loss_percent}%", "rate", f"{shape.rate_kbit}kbit", ns=ns)
            return "netem"
        except subprocess.CalledProcessError:
            sh("tc", "qdisc", "add", "dev", interface, "root", "tbf", "rate", f"{shape.rate_kbit}kbit", "burst", "4kb",
               "latency", "400ms", ns=ns)
            return "tbf"

    def description(self) -> str:
        shape = self.shape
        if shape is None or not self.kinds:
            return "unshaped veth links"
        if self.kinds == {"netem"}:
            return f"netem {shape.rate_kbit} kbit/s, {shape.delay_ms} ms, {shape.loss_percent:g} % loss each way"
        return f"tbf {shape.rate_kbit} kbit/s each way (no sch_netem in this kernel: no delay, no loss)"

    def cut(self, name: str) -> None:
        sh("ip", "link", "set", self.interfaces(name)[1], "down", ns=self.ns(name))

    def mend(self, name: str) -> None:
        sh("ip", "link", "set", self.interfaces(name)[1], "up", ns=self.ns(name))

    def delete(self) -> None:
        for ns in reversed(self._made):
            sh("ip", "netns", "del", ns, check=False)
        self._made.clear()

    def __enter__(self) -> "NetnsTopology":
        return self.create()

    def __exit__(self, *_exc: object) -> None:
        self.delete()
