"""Fixtures of the security suite: the integration fixtures (time limit, reaper, ports) and a world.

Tests here start real processes on 127.0.0.1 like ``tests/integration``; see that directory's
``conftest.py`` for ``reaper`` (cleanup by process group id) and the ``time_limit`` marker.
"""

from __future__ import annotations

import pytest

from tests.integration.conftest import _time_limit, free_ports, reaper, router_endpoint  # noqa: F401
from tests.integration.test_services import world  # noqa: F401


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "time_limit(seconds): fail the test after this many seconds (SIGALRM)")
