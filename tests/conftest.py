"""Fixtures shared by the test modules (their helpers are in tests/fakes.py and
tests/handplaced.py; no test module imports another)."""

import pytest
from fakes import Serve


@pytest.fixture
def start_serve():
    """Start real ``mavroute serve`` subprocesses: ``start_serve(*args)`` gives a started
    :class:`fakes.Serve`. Every one still running when the test ends is stopped (SIGTERM,
    then SIGKILL), so a failing test leaves no service behind."""
    started: list[Serve] = []

    def start(*args: str) -> Serve:
        started.append(Serve(*args))
        return started[-1]

    yield start
    for process in started:
        if process.proc.poll() is None:
            try:
                process.stop()
            except Exception:  # noqa: BLE001 - stop() killed it; the test's own result stands
                pass
