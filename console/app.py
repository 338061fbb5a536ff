"""`auv-console`: serve the mission console until Ctrl-C or SIGTERM.

    auv-console [--host 127.0.0.1] [--port 8080] [--scenario paper|FILE] [--shared]
                [--max-sessions N]

Bad flags or scenario files give one clear message and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
import threading
from collections.abc import Callable

from console.server import DEFAULT_MAX_SESSIONS, ConsoleOptions, ConsoleServer
from sim.config import PRESETS, ConfigError, Scenario, load

MAX_SESSIONS_LIMIT = 256


class StartupError(Exception):
    """A bad flag value or scenario: reported in one message, exit status 2."""


def _bounded_int(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value} is outside {lo}..{hi}")
        return value

    return parse


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="auv-console",
        description="Real-time mission console for diver-AUV cooperation (a viser server).",
    )
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1, loopback only)"
    )
    p.add_argument(
        "--port",
        type=_bounded_int(0, 65535),
        default=8080,
        help="port (default 8080; the next free one is used if busy, 0 = any)",
    )
    p.add_argument(
        "--scenario",
        default="paper",
        help=f"a preset ({', '.join(PRESETS)}) or a .toml/.json/.yaml file",
    )
    p.add_argument(
        "--shared", action="store_true", help="one simulation that every viewer sees and controls"
    )
    p.add_argument(
        "--max-sessions",
        type=_bounded_int(1, MAX_SESSIONS_LIMIT),
        default=DEFAULT_MAX_SESSIONS,
        help=f"most concurrent per-tab sessions (default {DEFAULT_MAX_SESSIONS})",
    )
    return p


def load_scenario(name_or_path: str) -> Scenario:
    try:
        return load(name_or_path)
    except ConfigError as error:
        raise StartupError(f"--scenario {name_or_path!r}: {error}") from None


def check_bindable(host: str) -> None:
    """Exit with a message if `host` cannot be bound (viser would retry forever)."""
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.bind((host, 0))
    except (OSError, UnicodeError) as error:
        raise StartupError(f"cannot bind --host {host!r}: {error}") from None


def stop_on_signals() -> threading.Event:
    """An event set by Ctrl-C or SIGTERM, armed before the server starts.

    Armed first so that a signal arriving while viser starts up (a health check
    can already pass by then) still gives a clean stop rather than the default kill.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
        check_bindable(args.host)
    except StartupError as error:
        print(f"auv-console: error: {error}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    options = ConsoleOptions(scenario, args.host, args.port, args.shared, args.max_sessions)
    server = ConsoleServer(options)
    mode = "one shared session" if args.shared else f"up to {args.max_sessions} sessions"
    print(f"auv-console: serving {server.url} ({mode}, scenario {scenario.name})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        server.stop()
    print("auv-console: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
