"""The suite runs on every core (pytest-xdist's workers, see tools/test.sh). A test marked
`solo` runs while no other test does: one that measures the wall clock (real-time pacing,
sessions at real time). A test that runs its runs on every core (tests/parallel_runs.py)
is not solo: the other worker's test shares the cores with it, where as a solo test it
would wait, idle, for that test to end (about 20 s of one core's time in a suite run).

Two file locks shared by the workers: every test holds the room shared while it runs, and
a solo test holds it exclusively. To enter, a test first takes the turnstile, which a solo
test keeps while it waits for the room to empty, so the other workers' next tests queue
behind it instead of keeping the room busy for ever. Without xdist nothing ever waits.

numba's kernels are compiled (or loaded from the cache) once, before the workers start: in a
fresh clone each worker, and each console a test starts, would compile them at the same
time (9 s of CPU each)."""

from __future__ import annotations

import fcntl
from collections.abc import Iterator
from pathlib import Path

import pytest


def pytest_configure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        from sim.loop import load_kernels

        load_kernels()


@pytest.fixture(scope="session")
def _lock_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.getbasetemp().parent  # the same for every xdist worker


@pytest.fixture(autouse=True)
def _solo_or_shared(request: pytest.FixtureRequest, _lock_dir: Path) -> Iterator[None]:
    solo = request.node.get_closest_marker("solo") is not None
    with (
        open(_lock_dir / "turnstile.lock", "a") as turnstile,
        open(_lock_dir / "room.lock", "a") as room,
    ):
        fcntl.flock(turnstile, fcntl.LOCK_EX)
        fcntl.flock(room, fcntl.LOCK_EX if solo else fcntl.LOCK_SH)
        if not solo:
            fcntl.flock(turnstile, fcntl.LOCK_UN)
        yield  # closing the files releases what is still held
