"""Session set-up shared by every test module.

`make test` runs the suite on two pytest-xdist workers (see the Makefile). Two things here
make that pay: the compiled core is warmed once per worker before any test starts processes
that load it, and under xdist the modules with live (`slow`) tests are handed out first, so
the long ones do not end up alone at the tail while the other worker sits idle.
"""

from __future__ import annotations

import os

import pytest

from cap_companion.warmup import warm_compiled_core


@pytest.fixture(scope="session", autouse=True)
def _warm_compiled_core() -> None:
    """numba compiles into a cache beside the sources. A fresh checkout (as in CI) has none,
    and then each companion a live test starts compiles the same loops at once, five at a
    time in the five-companion test; compiling them here first leaves them only to load.
    Well under a second when the cache is warm."""
    warm_compiled_core()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist: the modules that hold a `slow` test first (the longest jobs first keeps
    two workers busy to the end), each module kept whole (a module-scoped fixture such as
    test_replay_tools' live run is then set up once), the order otherwise as collected.
    A plain `pytest` run keeps the collected order."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    def module(item: pytest.Item) -> str:
        return item.nodeid.split("::", 1)[0]

    slow_modules = {module(item) for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: module(item) not in slow_modules)
