"""Following log files (foreground ``up``, ``logs -f``): new lines, prefixed with a padded, colored name."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO

__all__ = ["LogFollower"]

_COLORS = ("36", "33", "32", "35", "34", "31", "96", "93", "92", "95", "94", "91")


class LogFollower:
    """Print new lines of the instances' log files (``log_path(name)``), prefixed with the name."""

    def __init__(
        self, log_path: Callable[[str], Path], names: Sequence[str], out: IO[str], *, color: bool, from_start: bool
    ) -> None:
        self.log_path = log_path
        self.names = list(names)
        self.out = out
        self.color = color
        self.width = max((len(n) for n in self.names), default=0)
        self.positions: dict[str, int] = {}
        self.partial: dict[str, bytes] = {}
        for name in self.names:
            path = log_path(name)
            self.positions[name] = 0 if from_start or not path.exists() else path.stat().st_size
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _prefix(self, name: str) -> str:
        label = f"{name:<{self.width}} |"
        if not self.color:
            return label
        code = _COLORS[self.names.index(name) % len(_COLORS)]
        return f"\x1b[{code}m{label}\x1b[0m"

    def _read_new(self, name: str) -> bytes:
        path = self.log_path(name)
        try:
            size = path.stat().st_size
            if size < self.positions[name]:
                self.positions[name] = 0  # truncated
            if size == self.positions[name]:
                return b""
            with path.open("rb") as handle:
                handle.seek(self.positions[name])
                data = handle.read()
        except FileNotFoundError:
            return b""
        self.positions[name] += len(data)
        return data

    def poll(self) -> None:
        for name in self.names:
            data = self._read_new(name)
            if not data:
                continue
            data = self.partial.pop(name, b"") + data
            *lines, rest = data.split(b"\n")
            if rest:
                self.partial[name] = rest
            for line in lines:
                self.out.write(f"{self._prefix(name)} {line.decode('utf-8', 'replace')}\n")
        self.out.flush()

    def start(self) -> None:
        def loop() -> None:
            while not self._stop.wait(0.1):
                self.poll()

        self._thread = threading.Thread(target=loop, name="log-follower", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.poll()
