"""Shared helpers for the console tests: servers on free loopback ports, polling."""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import viser

from console.server import ConsoleOptions, ConsoleServer
from console.session import Session
from console.view import Audience, SessionView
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
        audience = Audience(list, server.atomic)
        view = SessionView(Session(preset(scenario)), server.scene, server.gui, audience, now=0.0)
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


def ws_client_module():
    """bench/viser_ws_client.py, the raw websocket viser client."""
    bench = Path(__file__).resolve().parent.parent / "bench"
    if str(bench) not in sys.path:
        sys.path.insert(0, str(bench))
    return importlib.import_module("viser_ws_client")


def ws_url(server: ConsoleServer) -> str:
    return f"ws://127.0.0.1:{server.port}"


async def wait_for_label(client, label: str, timeout_s: float = TIMEOUT_S) -> str:
    """The uuid of the GUI element with this label, once the client has received it."""
    ok = await client.wait_for(lambda c: _has_label(c, label), timeout=timeout_s)
    assert ok, f"no GUI element {label!r} arrived"
    return client.gui_uuid(label)


def _has_label(client, label: str) -> bool:
    return any(element.label == label for element in client.gui.values())


async def poll(predicate: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    """Async `wait_until`: poll without blocking the event loop."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return predicate()
        await asyncio.sleep(0.02)
    return True


async def only_session(server: ConsoleServer) -> tuple[int, Session]:
    """(client id, session) once the server runs exactly one session."""
    assert await poll(lambda: len(server.sessions()) == 1)
    return next(iter(server.sessions().items()))


def blow_up(session: Session) -> bool:
    """Make the vehicle state explode so that the next step faults; True once it has.
    (Racing the loop thread, one write may be overwritten: poll it until it sticks.)"""
    if session.fault is None:
        x = session.state.x.copy()
        x[7:13] = 1e6
        session.state = session.state._replace(x=x)
    return session.fault is not None


async def connect(server: ConsoleServer):
    """A raw websocket client of the console that closes within 1 s even when it left
    frames unread (the server may be blocked sending to it)."""
    client = await ws_client_module().connect(ws_url(server))
    client.ws.close_timeout = 1.0
    return client
