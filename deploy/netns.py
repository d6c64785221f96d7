"""A network namespace joined to the host by a veth pair: the most faithful partition available here.

``NetnsLink(name, subnet_index)`` builds the ``ip`` commands (as :class:`deploy.faults.Action`
``("run", (argv,))``) for: a namespace ``<name>``, a veth pair ``<name>-h`` (host side,
``10.<a>.<b>.1/30``) and ``<name>-n`` (inside, ``.2``), both up, plus ``lo`` inside. A service started
with :meth:`NetnsLink.wrap` (``ip netns exec <name> ...``) reaches a router that listens on the host
address; ``ip link set <name>-h down`` partitions it (:class:`deploy.faults.NetnsInjector`) and ``up``
heals. Needs root (CAP_NET_ADMIN); :func:`available` says whether it works here, and why not.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from deploy.faults import Action, _run_action

__all__ = ["MESH_BASE", "MeshLink", "NetnsLink", "NetnsMesh", "available", "main", "mesh_of", "spec_problems", "veth_name"]


class NetnsLink:
    def __init__(self, name: str, subnet_index: int = 0, executor: Callable[[Action], Any] | None = None) -> None:
        if not name.isalnum() or len(name) > 12:
            raise ValueError(f"namespace name must be alphanumeric and at most 12 characters, got {name!r}")
        self.name = name
        a, b = 231, subnet_index * 4
        if not 0 <= b <= 252:
            raise ValueError(f"subnet_index must be 0..63, got {subnet_index}")
        self.host_ip = f"10.{a}.{b // 256}.{b + 1}"
        self.ns_ip = f"10.{a}.{b // 256}.{b + 2}"
        self.host_veth = f"{name}-h"
        self.ns_veth = f"{name}-n"
        self.executor = executor or _run_action

    def setup_actions(self) -> list[Action]:
        n, h, i = self.name, self.host_veth, self.ns_veth
        cmds = [
            ["ip", "netns", "add", n],
            ["ip", "link", "add", h, "type", "veth", "peer", "name", i],
            ["ip", "link", "set", i, "netns", n],
            ["ip", "addr", "add", f"{self.host_ip}/30", "dev", h],
            ["ip", "link", "set", h, "up"],
            ["ip", "netns", "exec", n, "ip", "addr", "add", f"{self.ns_ip}/30", "dev", i],
            ["ip", "netns", "exec", n, "ip", "link", "set", i, "up"],
            ["ip", "netns", "exec", n, "ip", "link", "set", "lo", "up"],
        ]
        return [Action("run", (c,)) for c in cmds]

    def teardown_actions(self) -> list[Action]:
        return [Action("run", (["ip", "link", "del", self.host_veth],)),
                Action("run", (["ip", "netns", "del", self.name],))]

    def setup(self) -> None:
        self.teardown(quiet=True)
        for a in self.setup_actions():
            self.executor(a)

    def teardown(self, quiet: bool = False) -> None:
        for a in self.teardown_actions():
            try:
                self.executor(a)
            except subprocess.CalledProcessError:
                if not quiet:
                    raise

    def wrap(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace."""
        return ["ip", "netns", "exec", self.name, *argv]


def available() -> tuple[bool, str]:
    """Whether a namespace and a veth pair can be created here; the reason if not."""
    probe = NetnsLink("mtdprobe", 63)
    try:
        probe.setup()
    except FileNotFoundError:
        return False, "the ip command (iproute2) is not installed"
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        err = getattr(exc, "stderr", "") or str(exc)
        return False, f"cannot create a network namespace and veth pair here: {err.strip()[:200]}"
    finally:
        try:
            probe.teardown(quiet=True)
        except FileNotFoundError:
            pass
    return True, ""


# ==================================================================================================
# Several hosts: one namespace each, a veth pair between every two of them (a full mesh of links)
# ==================================================================================================

MESH_BASE = "10.232"  # link L between two namespaces is 10.232.L.0/30 (.1 on the first host, .2 on the second)
_MAX_LINKS = 64


@dataclass(frozen=True)
class MeshLink:
    """The point-to-point link between hosts ``a`` and ``b`` (``a`` first in the file): veth ``dev_a`` in
    namespace ``ns_a`` with address ``ip_a``, its peer ``dev_b`` in ``ns_b`` with ``ip_b``."""

    index: int
    a: str
    b: str
    ns_a: str
    ns_b: str
    ip_a: str
    ip_b: str

    @property
    def dev_a(self) -> str:
        return veth_name(self.b)

    @property
    def dev_b(self) -> str:
        return veth_name(self.a)

    @property
    def label(self) -> str:
        return f"{self.a}-{self.b}"


def veth_name(peer_host: str) -> str:
    """Name of the veth end that leads to ``peer_host`` (names are per namespace, so each namespace can
    have its ``v-<peer>``)."""
    return f"v-{peer_host}"


class NetnsMesh:
    """Namespaces for the hosts of a deployment, joined pairwise by veth pairs (no bridge, no address in
    the root namespace, no forwarding): ``hosts`` maps a host name to its namespace name, in file order.

    Host ``h`` reaches host ``g`` at :meth:`address` ``(g, h)``, the address of ``g`` on their link;
    :meth:`partition_actions` takes that one link down (both ends), :meth:`heal_actions` brings it up.
    Every command is an :class:`deploy.faults.Action` handed to ``executor`` (``ip`` run as a subprocess
    by default), so a unit test can read the exact commands.
    """

    def __init__(self, hosts: Mapping[str, str], executor: Callable[[Action], Any] | None = None) -> None:
        if len(hosts) < 2:
            raise ValueError(f"a mesh needs at least two hosts, got {list(hosts)}")
        for host, ns in hosts.items():
            if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,12}", host):
                raise ValueError(f"host name {host!r}: letters, digits, '-', '_', at most 13 characters "
                                 "(its veth is named v-<host>, and interface names have at most 15)")
            if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}", ns):
                raise ValueError(f"namespace name {ns!r} of host {host!r}: letters, digits, '-', '_'")
        if len(set(hosts.values())) != len(hosts):
            raise ValueError(f"every host needs its own namespace, got {dict(hosts)}")
        names = list(hosts)
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        if len(pairs) > _MAX_LINKS:
            raise ValueError(f"at most {_MAX_LINKS} links ({len(pairs)} for {len(names)} hosts)")
        self.hosts = dict(hosts)
        self.links = tuple(
            MeshLink(index=k, a=a, b=b, ns_a=hosts[a], ns_b=hosts[b], ip_a=f"{MESH_BASE}.{k}.1",
                     ip_b=f"{MESH_BASE}.{k}.2")
            for k, (a, b) in enumerate(pairs)
        )
        self.executor = executor or _run_action

    def link(self, a: str, b: str) -> MeshLink:
        for ln in self.links:
            if {ln.a, ln.b} == {a, b}:
                return ln
        raise KeyError(f"no link between {a!r} and {b!r} (hosts: {', '.join(self.hosts)})")

    def address(self, host: str, seen_from: str) -> str:
        """The address of ``host`` on its link to ``seen_from``."""
        ln = self.link(host, seen_from)
        return ln.ip_a if host == ln.a else ln.ip_b

    def addresses(self, host: str) -> list[str]:
        """Every address of ``host`` (one per link), in link order."""
        return [ln.ip_a if ln.a == host else ln.ip_b for ln in self.links if host in (ln.a, ln.b)]

    def setup_actions(self) -> list[Action]:
        cmds: list[list[str]] = []
        for ns in self.hosts.values():
            cmds += [["ip", "netns", "add", ns], ["ip", "-n", ns, "link", "set", "lo", "up"]]
        for ln in self.links:
            cmds.append(["ip", "link", "add", ln.dev_a, "netns", ln.ns_a, "type", "veth",
                         "peer", "name", ln.dev_b, "netns", ln.ns_b])
            for ns, dev, ip in ((ln.ns_a, ln.dev_a, ln.ip_a), (ln.ns_b, ln.dev_b, ln.ip_b)):
                cmds += [["ip", "-n", ns, "addr", "add", f"{ip}/30", "dev", dev],
                         ["ip", "-n", ns, "link", "set", dev, "up"]]
        return [Action("run", (c,)) for c in cmds]

    def teardown_actions(self) -> list[Action]:
        """Deleting a namespace deletes the veth ends in it, and with them their peers."""
        return [Action("run", (["ip", "netns", "del", ns],)) for ns in self.hosts.values()]

    def partition_actions(self, a: str, b: str) -> list[Action]:
        ln = self.link(a, b)
        return [Action("run", (["ip", "-n", ln.ns_a, "link", "set", ln.dev_a, "down"],)),
                Action("run", (["ip", "-n", ln.ns_b, "link", "set", ln.dev_b, "down"],))]

    def heal_actions(self, a: str, b: str) -> list[Action]:
        ln = self.link(a, b)
        return [Action("run", (["ip", "-n", ln.ns_a, "link", "set", ln.dev_a, "up"],)),
                Action("run", (["ip", "-n", ln.ns_b, "link", "set", ln.dev_b, "up"],))]

    def setup(self) -> None:
        """Create everything (after removing what a previous run left)."""
        self.teardown(quiet=True)
        for action in self.setup_actions():
            self.executor(action)

    def teardown(self, quiet: bool = False) -> None:
        for action in self.teardown_actions():
            try:
                self.executor(action)
            except subprocess.CalledProcessError:
                if not quiet:
                    raise

    def exists(self) -> dict[str, bool]:
        """Which of the namespaces exist now (``ip netns list``)."""
        out = subprocess.run(["ip", "netns", "list"], check=True, capture_output=True, text=True, timeout=10)
        present = {line.split()[0] for line in out.stdout.splitlines() if line.strip()}
        return {ns: ns in present for ns in self.hosts.values()}

    def wrap(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace of ``host``."""
        return ["ip", "netns", "exec", self.hosts[host], *argv]

    def describe(self) -> str:
        lines = [f"host {h}: namespace {ns}, addresses {', '.join(self.addresses(h))}" for h, ns in self.hosts.items()]
        lines += [f"link {ln.label}: {ln.ns_a}/{ln.dev_a} {ln.ip_a}/30 <-> {ln.ns_b}/{ln.dev_b} {ln.ip_b}/30"
                  for ln in self.links]
        return "\n".join(lines)


# ==================================================================================================
# The namespaces of a deploy file, and the command line
# ==================================================================================================


def mesh_of(spec: Any, executor: Callable[[Action], Any] | None = None) -> NetnsMesh:
    """The :class:`NetnsMesh` of a deploy file's ``[hosts]`` (``deploy.launcher.DeploySpec``): one
    namespace per host, from its ``netns`` field, in file order. ``ValueError`` if a host has none."""
    without = [name for name, host in spec.hosts.items() if not host.netns]
    if not spec.hosts or without:
        raise ValueError(f"{spec.source}: every host needs a netns to be laid out as namespaces; "
                         f"{'no [hosts] tables' if not spec.hosts else 'none for ' + ', '.join(without)}")
    return NetnsMesh({name: host.netns for name, host in spec.hosts.items()}, executor=executor)


def _endpoint_ip(endpoint: str) -> str | None:
    match = re.fullmatch(r"[a-z]+/(\d+\.\d+\.\d+\.\d+):\d+", endpoint)
    return match.group(1) if match else None


def spec_problems(spec: Any, mesh: NetnsMesh) -> list[str]:
    """Where the file's router endpoints disagree with the addresses ``mesh`` gives: a ``listen``
    address that is not loopback nor one of the host's own, a ``peers`` address that belongs to no
    other host on a link with this one, and pairs of hosts that no router connects (the mesh would
    then route only through the others)."""
    problems: list[str] = []
    connected: set[frozenset[str]] = set()
    owner = {ip: host for host in mesh.hosts for ip in mesh.addresses(host)}
    for name, host in spec.hosts.items():
        mine = set(mesh.addresses(name))
        for endpoint in host.listen:
            ip = _endpoint_ip(endpoint)
            if ip is not None and not ip.startswith("127.") and ip not in mine:
                problems.append(f"hosts.{name}.listen: {endpoint} is not an address of {name} "
                                f"(its addresses: {', '.join(sorted(mine))})")
        for endpoint in host.peers:
            ip = _endpoint_ip(endpoint)
            peer = owner.get(ip or "")
            if peer is None or peer == name or mesh.address(peer, name) != ip:
                problems.append(f"hosts.{name}.peers: {endpoint} is no other host's address on a link with {name}")
                continue
            connected.add(frozenset((name, peer)))
    for ln in mesh.links:
        if frozenset((ln.a, ln.b)) not in connected:
            problems.append(f"no router connects {ln.a} and {ln.b} (add tcp/{ln.ip_b}:PORT to hosts.{ln.a}.peers)")
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    from deploy.launcher.errors import DeployFileError
    from deploy.launcher.spec import load_spec

    parser = argparse.ArgumentParser(
        prog="python -m deploy.netns",
        description=("Lay out the hosts of a deploy file ([hosts.<name>] tables with netns = ...) as network "
                     "namespaces on this machine: one namespace per host, one veth pair between every two hosts "
                     "(link k is 10.232.k.0/30, .1 on the host listed first), loopback up in each. Nothing is "
                     "added to the root namespace. Needs root (CAP_NET_ADMIN)."),
        epilog=("Examples:\n  python -m deploy.netns up deploy/mesh.toml     create (after removing leftovers)\n"
                "  python -m deploy.netns show deploy/mesh.toml   the layout, whether it exists, and whether the "
                "file's\n                                                 listen/peers endpoints agree with it\n"
                "  python -m deploy.netns down deploy/mesh.toml   delete the namespaces (and their veths)\n"
                "Take the deployment down first: a namespace lives on while a process runs in it."),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("verb", choices=("up", "down", "show"), help="create, delete, or describe the namespaces")
    parser.add_argument("file", metavar="FILE", help="deploy file with [hosts.<name>] tables that name a netns")
    args = parser.parse_args(argv)
    try:
        spec = load_spec(args.file)
        mesh = mesh_of(spec)
    except (DeployFileError, ValueError) as exc:
        print(f"deploy.netns: {exc}", file=sys.stderr)
        return 2
    problems = spec_problems(spec, mesh)
    for problem in problems:
        print(f"deploy.netns: warning: {args.file}: {problem}", file=sys.stderr)
    try:
        if args.verb == "up":
            mesh.setup()
            print(mesh.describe())
        elif args.verb == "down":
            mesh.teardown(quiet=True)
            left = [ns for ns, present in mesh.exists().items() if present]
            if left:
                print(f"deploy.netns: still present: {', '.join(left)}", file=sys.stderr)
                return 1
            print(f"deleted namespaces {', '.join(mesh.hosts.values())}")
        else:
            print(mesh.describe())
            state = mesh.exists()
            print("exists: " + ", ".join(f"{ns} {'yes' if present else 'no'}" for ns, present in state.items()))
    except FileNotFoundError:
        print("deploy.netns: the ip command (iproute2) is not installed", file=sys.stderr)
        return 1
    except subprocess.CalledProcessError as exc:
        print(f"deploy.netns: {shlex.join(exc.cmd)} failed: {(exc.stderr or '').strip()}", file=sys.stderr)
        return 1
    return 1 if problems and args.verb == "show" else 0


if __name__ == "__main__":
    sys.exit(main())
