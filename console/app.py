"""`auv-console`: serve the mission console until Ctrl-C or SIGTERM.

    auv-console [--host 127.0.0.1] [--port 8080] [--scenario console|PRESET|FILE] [--shared]
                [--max-sessions N] [--workers N] [--token TOKEN|auto]
                [--presenter-token TOKEN|auto]

This process is the front (console/front.py): it listens on --host:--port, checks the
access token, and splices every tab to one of --workers worker processes
(console/workers.py), each a viser server on a loopback port. Bad flags or scenario files
give one clear message and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable

from console.access import TOKEN_ENV, Access, chosen_token, resolve_token
from console.front import Front
from console.server import DEFAULT_MAX_SESSIONS, ConsoleOptions
from console.workers import WorkerPool
from sim.config import PRESETS, ConfigError, Scenario, load

DEFAULT_SCENARIO = "console"  # the paper scenario with R matched to the USBL noise

MAX_SESSIONS_LIMIT = 256
MAX_WORKERS = 64
SUPERVISE_S = 0.25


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
        default=DEFAULT_SCENARIO,
        help=f"a preset ({', '.join(PRESETS)}) or a .toml/.json/.yaml file (default console: "
        "the paper scenario with R matched to the USBL noise)",
    )
    p.add_argument(
        "--shared", action="store_true", help="one simulation that every viewer sees and controls"
    )
    p.add_argument(
        "--max-sessions",
        type=_bounded_int(1, MAX_SESSIONS_LIMIT),
        default=DEFAULT_MAX_SESSIONS,
        help=f"most concurrent per-tab sessions over all workers (default {DEFAULT_MAX_SESSIONS})",
    )
    p.add_argument(
        "--workers",
        type=_bounded_int(1, MAX_WORKERS),
        default=None,
        help="worker processes the sessions are spread over (default: the cores this "
        "process may use; --shared: 1)",
    )
    p.add_argument(
        "--token",
        default=None,
        help=f"access token every tab must bring (?token=...; 'auto' makes one; default "
        f"${TOKEN_ENV} if set, else none)",
    )
    p.add_argument(
        "--presenter-token",
        default=None,
        help="with --shared: the token of the presenter, who alone controls the simulation "
        "('auto' makes one)",
    )
    return p


def default_workers() -> int:
    return len(os.sched_getaffinity(0))


def choose_workers(args: argparse.Namespace) -> int:
    if args.shared:
        if args.workers not in (None, 1):
            raise StartupError("--shared runs one simulation in one worker: drop --workers")
        return 1
    return args.workers or default_workers()


def access_from(args: argparse.Namespace) -> Access:
    try:
        token = resolve_token(args.token, dict(os.environ))
        presenter = args.presenter_token
        if presenter is not None:
            if not args.shared:
                raise StartupError("--presenter-token needs --shared (one simulation to present)")
            presenter = chosen_token(presenter, "--presenter-token")
            if presenter == token:
                raise StartupError("--presenter-token must differ from --token")
    except ValueError as error:
        raise StartupError(str(error)) from None
    return Access(token, presenter)


def check_host(host: str) -> None:
    if not host.strip():
        raise StartupError(
            "--host is empty; give 127.0.0.1 (this machine only) or 0.0.0.0 (every "
            "network interface)"
        )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def open_network_warning(host: str, access: Access) -> str | None:
    if is_loopback(host) or access.token is not None:
        return None
    return (
        f"auv-console: warning: --host {host} without --token: anyone who can reach this "
        "machine on the network can join (use --token auto)"
    )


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


def display_url(host: str, port: int, token: str | None) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/" + (f"?token={token}" if token else "")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        check_host(args.host)
        scenario = load_scenario(args.scenario)
        check_bindable(args.host)
        workers = choose_workers(args)
        access = access_from(args)
    except StartupError as error:
        print(f"auv-console: error: {error}", file=sys.stderr)
        return 2
    if warning := open_network_warning(args.host, access):
        print(warning, file=sys.stderr, flush=True)
    stop = stop_on_signals()
    options = ConsoleOptions(
        scenario,
        args.host,
        args.port,
        args.shared,
        args.max_sessions,
        presenter=bool(access.presenter_token),
    )
    pool = WorkerPool(options, workers)
    try:
        if not stop.is_set():
            asyncio.run(serve(Front(pool, access, args.host, args.port), stop, args, scenario))
    finally:
        pool.stop()
    print("auv-console: stopped", flush=True)
    return 0


async def serve(front: Front, stop: threading.Event, args, scenario: Scenario) -> None:
    """Listen, announce the URL, and replace dead workers until stopped."""
    port = await front.start()
    mode = "one shared session" if args.shared else f"up to {args.max_sessions} sessions"
    workers = len(front.pool.workers)
    print(
        f"auv-console: serving {display_url(args.host, port, front.access.url_token())} "
        f"({mode}, {workers} worker{'s' * (workers > 1)}, scenario {scenario.name})",
        flush=True,
    )
    if front.access.presenter_token:
        presenter = display_url(args.host, port, front.access.presenter_token)
        print(f"auv-console: presenter: {presenter}", flush=True)
    loop = asyncio.get_running_loop()
    try:
        while not stop.is_set():
            await asyncio.sleep(SUPERVISE_S)
            for worker in front.pool.dead():
                print(
                    f"auv-console: worker {worker.index} stopped (exit "
                    f"{worker.process.exitcode}); its sessions are lost, starting a new one",
                    file=sys.stderr,
                    flush=True,
                )
                front.worker_lost(worker.index)
                with contextlib.suppress(RuntimeError):
                    await loop.run_in_executor(None, front.pool.replace, worker)
    finally:
        await front.close()


if __name__ == "__main__":
    sys.exit(main())
