"""Separate hosts on one machine: each service in its own network namespace, reaching the router over a veth pair.

For service number i the pair joins the launcher's namespace (10.77.i.1/30) to the service's (10.77.i.2/30, and
its own loopback). The only way out of a service's namespace is its veth, and the only thing listening at the
far end is the router: every message between two services crosses the router, as between two machines. Made
with ``ip netns`` and ``ip link`` (iproute2; root or CAP_NET_ADMIN), removed again with the namespaces.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass

SUBNET = "10.77"
MAX_HOSTS = 32  # namespaces per run: the router's certificate names its address in each


class NamespaceError(RuntimeError):
    """Namespaces cannot be made here; the text says why."""


@dataclass(frozen=True)
class Host:
    namespace: str
    router_address: str  # the launcher's end of the veth: where this host reaches the router

    def wrap(self, argv: list[str]) -> list[str]:
        """``argv`` run inside this host's namespace (``ip netns exec`` execs it: the pid is the service's)."""
        return ["ip", "netns", "exec", self.namespace, *argv]


def _ip(*args: str) -> None:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise NamespaceError(f"ip {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")


class Hosts:
    """A namespace per name, made on entry and removed on exit (also after a failure)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        if len(names) > MAX_HOSTS:
            raise NamespaceError(f"at most {MAX_HOSTS} hosts per run; {len(names)} asked for")
        tag = f"{os.getpid() % 100000}"
        self.hosts = {name: Host(f"adpd{tag}-{i}", f"{SUBNET}.{i + 1}.1") for i, name in enumerate(names)}
        self._made: list[str] = []

    def __enter__(self) -> dict[str, Host]:
        try:
            for i, host in enumerate(self.hosts.values()):
                ns, outside, inside = host.namespace, f"va{host.namespace}", f"vb{host.namespace}"
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("link", "add", outside[:15], "type", "veth", "peer", "name", inside[:15])
                _ip("link", "set", inside[:15], "netns", ns)
                _ip("addr", "add", f"{host.router_address}/30", "dev", outside[:15])
                _ip("link", "set", outside[:15], "up")
                _ip("-n", ns, "addr", "add", f"{SUBNET}.{i + 1}.2/30", "dev", inside[:15])
                _ip("-n", ns, "link", "set", inside[:15], "up")
                _ip("-n", ns, "link", "set", "lo", "up")
        except (NamespaceError, FileNotFoundError) as exc:
            self.__exit__()
            raise NamespaceError(f"network namespaces are not available here ({exc})") from None
        return self.hosts

    def __exit__(self, *exc: object) -> None:
        for ns in reversed(self._made):  # deleting a namespace deletes its end of the veth, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self._made.clear()
