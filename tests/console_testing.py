"""Shared helpers for the console tests: servers on free loopback ports, polling."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import viser

from console.server import ConsoleOptions, ConsoleServer
from console.session import Session
from console.view import SessionView
from sim.config import preset

TIMEOUT_S = 30.0  # generous: CI is a loaded 2-core machine


def wait_until(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    """Poll `predicate` until it is true or the deadline passes; return its last value."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        time.sleep(0.02)
    return True


@contextlib.contextmanager
def console_server(**options: object) -> Iterator[ConsoleServer]:
    """A console on a free loopback port, stopped on exit."""
    server = ConsoleServer(ConsoleOptions(preset("paper"), port=0, **options))  # type: ignore[arg-type]
    try:
        yield server
    finally:
        server.stop()


@contextlib.contextmanager
def offline_view(scenario: str = "paper") -> Iterator[SessionView]:
    """A session view on a bare viser server, ticked by the test itself (no scheduler)."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SessionView(Session(preset(scenario)), server.scene, server.gui, list, now=0.0)
        yield view
    finally:
        server.stop()


@dataclass
class VirtualClock:
    """Wall time for views ticked by a test, so rates and pacing are deterministic."""

    now: float = 0.0

    def run(self, view: SessionView, seconds: float, wall_dt: float = 0.01) -> None:
        for _ in range(round(seconds / wall_dt)):
            self.now += wall_dt
            view.tick(self.now, wall_dt)
