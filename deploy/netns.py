"""A network namespace joined to the host by a veth pair: the most faithful partition available here.

``NetnsLink(name, subnet_index)`` builds the ``ip`` commands (as :class:`deploy.faults.Action`
``("run", (argv,))``) for: a namespace ``<name>``, a veth pair ``<name>-h`` (host side,
``10.<a>.<b>.1/30``) and ``<name>-n`` (inside, ``.2``), both up, plus ``lo`` inside. A service started
with :meth:`NetnsLink.wrap` (``ip netns exec <name> ...``) reaches a router that listens on the host
address; ``ip link set <name>-h down`` partitions it (:class:`deploy.faults.NetnsInjector`) and ``up``
heals. Needs root (CAP_NET_ADMIN); :func:`available` says whether it works here, and why not.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable, Sequence
from typing import Any

from deploy.faults import Action, _run_action

__all__ = ["NetnsLink", "available"]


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
