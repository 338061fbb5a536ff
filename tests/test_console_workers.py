"""`auv-console --workers N --token T`, run as the command: the front checks the token
before anything of the console is sent, spreads tabs over the workers, keeps one cap and
one waiting line over all of them, and replaces a worker that dies, losing only its tabs."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import websockets
from console_testing import wait_for_label, ws_client_module
from test_console_sessions import K_P, _full_message, sees_the_auv_move, wait_for_notification

from console.access import COOKIE, Access, resolve_token
from console.app import access_from, open_network_warning, parser
from console.app import main as app_main
from console.server import ConsoleOptions
from console.workers import Admission, WorkerPool
from sim.config import preset

TOKEN = "workshop-token-1"
START_TIMEOUT_S = 120.0


class Console:
    def __init__(self, *args: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "console.app", "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        assert self.process.stdout is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        for line in self.process.stdout:
            self.lines.append(line)
            found = re.search(r"serving (http://127\.0\.0\.1:(\d+)/\S*)", line)
            if found:
                self.url, self.port = found.group(1), int(found.group(2))
                threading.Thread(target=self._drain, daemon=True).start()
                return
            assert time.monotonic() < deadline, "the console did not start"
        raise AssertionError(f"no URL printed: {''.join(self.lines)}")

    def _drain(self) -> None:
        """Keep reading its output (a full pipe would block the console)."""
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line)

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def health(self) -> dict:
        with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=10) as r:
            return json.loads(r.read())

    def worker_pids(self) -> list[int]:
        return [int(pid) for pid in _children(self.process.pid) if b"spawn_main" in _cmdline(pid)]

    def stop(self) -> None:
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def _cmdline(pid: str) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # gone
        return b""


@pytest.fixture(scope="module")
def console() -> Iterator[Console]:
    running = Console("--workers", "2", "--max-sessions", "2", "--token", TOKEN)
    try:
        yield running
    finally:
        running.stop()


def wait_until(predicate, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


async def join(console, token: str | None = TOKEN):
    """A raw client that brings the token in the cookie, as a browser does."""
    headers = {"Cookie": f"{COOKIE}={token}"} if token else {}
    client = await ws_client_module().connect(console.ws, headers=headers)
    client.ws.close_timeout = 1.0
    return client


def get(url: str) -> tuple[int, dict, str]:
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args, **kwargs):
            return None

    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(url, timeout=10) as r:
            return r.status, dict(r.headers), r.read().decode()
    except urllib.error.HTTPError as error:
        return error.code, dict(error.headers), error.read().decode()


def test_the_printed_url_carries_the_token(console: Console) -> None:
    assert console.url.endswith(f"/?token={TOKEN}")


def test_without_the_token_a_tab_gets_the_token_page_and_nothing_else(console: Console) -> None:
    base = f"http://127.0.0.1:{console.port}"
    for url, reason in [
        (f"{base}/", "carries no token"),
        (f"{base}/?token=wrong-token", "not the right one"),
    ]:
        status, _, page = get(url)
        assert status == 401 and "Access token required" in page and reason in page

    async def raw_clients() -> None:
        for token in (None, "wrong-token"):
            with pytest.raises(websockets.InvalidStatus) as refused:
                await join(console, token)
            assert refused.value.response.status_code == 401

    asyncio.run(raw_clients())
    assert console.health()["sessions"] == 0


def test_the_right_token_sets_a_cookie_and_leaves_the_address_bar(console: Console) -> None:
    status, headers, _ = get(f"http://127.0.0.1:{console.port}/?token={TOKEN}&x=1")
    assert status == 303 and headers["Location"] == "/?x=1"
    assert f"{COOKIE}={TOKEN}" in headers["Set-Cookie"] and "HttpOnly" in headers["Set-Cookie"]


def test_tabs_spread_over_workers_and_share_one_cap_and_one_line(console: Console) -> None:
    async def scenario() -> None:
        a = await join(console)  # to worker 0 (all idle: the first)
        assert await a.wait_for(sees_the_auv_move, 60)
        b = await join(console)  # to worker 1, the least loaded
        assert await b.wait_for(sees_the_auv_move, 60)
        assert console.health()["sessions_per_worker"] == [1, 1]
        c = await join(console)  # the cap of 2 is over both workers: c waits, on worker 0
        assert await c.wait_for(_full_message, 60)
        assert console.health()["waiting"] == 1
        await b.close()  # a slot frees on worker 1: c, waiting on worker 0, gets it
        assert await c.wait_for(lambda cl: not _full_message(cl) and sees_the_auv_move(cl), 60)
        assert console.health()["sessions_per_worker"] == [2, 0]
        await a.close()
        await c.close()

    asyncio.run(scenario())
    assert wait_until(lambda: console.health()["sessions"] == 0)


def test_a_dead_worker_loses_only_its_tabs_and_is_replaced(console: Console) -> None:
    async def scenario() -> None:
        a = await join(console)
        assert await a.wait_for(sees_the_auv_move, 60)
        b = await join(console)
        assert await b.wait_for(sees_the_auv_move, 60)
        assert console.health()["sessions_per_worker"] == [1, 1]
        victim = console.worker_pids()[0]
        os.kill(victim, signal.SIGKILL)
        await asyncio.sleep(2.0)
        alive = []
        for client in (a, b):
            try:
                await client.receive_for(1.0)
                alive.append(client)
            except websockets.ConnectionClosed:
                pass
        assert len(alive) == 1, f"not one tab lost: {len(alive)} alive, {console.lines[-5:]}"
        assert await asyncio.to_thread(
            wait_until, lambda: console.health()["workers_alive"] == 2, 120
        )
        assert victim not in console.worker_pids()
        again = await join(console)  # the lost tab reconnects (viser's client does by itself)
        assert "new session" in await wait_for_notification(again, "Your session was lost")
        assert await again.wait_for(sees_the_auv_move, 60)
        for client in (again, *alive):
            await client.close()

    asyncio.run(scenario())


def test_the_tuning_tabs_evaluation_runs_in_a_worker_which_then_stops_with_it() -> None:
    """A worker starts the evaluation's own process (a daemonic worker may not: Python's
    multiprocessing refuses it children, which broke Evaluate under --workers), and stops
    it when the console stops (multiprocessing waited for it for ever: the front killed the
    worker after 10 s and the evaluation process and its forkserver lived on)."""
    console = Console("--workers", "1", "--token", TOKEN)

    def says(fragment: str):
        return lambda c: any(fragment in str(e.props.get("content", "")) for e in c.gui.values())

    async def scenario() -> None:
        client = await join(console)
        assert await client.wait_for(lambda c: _has_label(c, "Evaluate over 50 seeds"), 60)
        evaluate = client.gui_uuid("Evaluate over 50 seeds")
        await client.send_gui_value(client.gui_uuid("Seeds"), 5)
        await client.send_gui_value(client.gui_uuid("Duration [s]"), 10.0)
        assert await client.wait_for(
            lambda c: c.gui[evaluate].props.get("label") == "Evaluate over 5 seeds", 30
        )
        await client.send_gui_value(evaluate, True)
        assert await client.wait_for(says("Done"), 120), [
            e.props.get("content") for e in client.gui.values() if e.type == "GuiHtmlMessage"
        ][-6:]
        await client.close()

    try:
        (worker,) = console.worker_pids()
        asyncio.run(scenario())
        evaluation = [p for p in _children(worker) if b"forkserver" in _cmdline(p)]
        assert evaluation, "no evaluation process under the worker"
    finally:
        began = time.monotonic()
        console.stop()
    assert time.monotonic() - began < 8.0  # the front gives a worker 10 s, then kills it
    assert wait_until(lambda: not any(Path(f"/proc/{p}").exists() for p in evaluation), 5)


def _children(pid: int) -> list[str]:
    tasks = Path(f"/proc/{pid}/task")
    return " ".join((t / "children").read_text() for t in tasks.iterdir()).split()


def _has_label(client, label: str) -> bool:
    return any(e.label == label for e in client.gui.values())


PRESENTER = "presenter-token-9"


def test_presenter_mode_viewers_see_disabled_controls_that_the_server_ignores() -> None:
    console = Console("--shared", "--token", TOKEN, "--presenter-token", PRESENTER)
    try:
        presenter_url = f"presenter: http://127.0.0.1:{console.port}/?token={PRESENTER}"
        assert wait_until(lambda: any(presenter_url in line for line in console.lines), 10)
        asyncio.run(_presenter_and_viewer(console))
    finally:
        console.stop()


async def _presenter_and_viewer(console: Console) -> None:
    presenter = await join(console, PRESENTER)
    # a raw viewer that also claims the presenter's role: the front strips its header
    viewer = await ws_client_module().connect(
        console.ws, headers={"Cookie": f"{COOKIE}={TOKEN}", "X-Auv-Role": "presenter"}
    )
    viewer.ws.close_timeout = 1.0
    told = await wait_for_notification(viewer, "You are watching the presenter's simulation")
    assert "presenter controls it" in told and "download" in told
    k_p = await wait_for_label(viewer, K_P)
    await wait_for_label(presenter, K_P)
    start = viewer.gui[k_p].value
    assert await viewer.wait_for(lambda c: c.gui[k_p].props.get("disabled") is True, 30)
    assert presenter.gui[k_p].props.get("disabled") is not True
    await viewer.send_gui_value(k_p, start + 0.5)  # ignored, and put back for the viewer
    await presenter.receive_for(1.5)
    assert presenter.gui[k_p].value == start
    assert await viewer.wait_for(lambda c: c.gui[k_p].value == start, 10)
    await presenter.send_gui_value(k_p, start + 0.25)  # the presenter's change reaches all
    assert await viewer.wait_for(lambda c: abs(c.gui[k_p].value - (start + 0.25)) < 1e-9, 30)
    csv = viewer.gui_uuid("Download log (CSV)")  # a viewer may download its own copy
    assert viewer.gui[csv].props.get("disabled") is not True
    await viewer.send_gui_value(csv, True)
    assert await viewer.wait_for(lambda c: c.message_counts["FileTransferStartDownload"] > 0, 30)
    assert presenter.message_counts["FileTransferStartDownload"] == 0
    await viewer.close()
    await presenter.close()


def test_the_shared_line_serves_the_longest_waiter_of_any_worker() -> None:
    line = Admission(max_sessions=1, workers=2, max_waiting=2)
    assert line.arrive(0) is None  # the one slot, on worker 0
    first, second = line.arrive(1), line.arrive(0)
    assert first and second and line.arrive(1) == 0  # a third waiter finds the line full
    assert [line.place(first), line.place(second)] == [1, 2]
    assert not line.admit(second, 0)  # no slot yet
    line.release(0)
    assert not line.admit(second, 0)  # the slot is the longest waiter's, on worker 1
    assert line.admit(first, 1) and list(line.sessions) == [0, 1]
    assert line.place(second) == 1
    line.forget_worker(1)  # worker 1 died: its slot comes back
    assert line.admit(second, 0) and list(line.sessions) == [1, 0] and line.waiting() == 0


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--host", ""], ["--host is empty", "127.0.0.1", "0.0.0.0"]),
        (["--host", "  "], ["--host is empty"]),
        (["--token", "short"], ["--token", "8..256 characters"]),
        (["--token", "bad token!"], ["--token", "letters, digits"]),
        (["--presenter-token", "presenter-1"], ["--presenter-token needs --shared"]),
        (["--shared", "--workers", "2"], ["--shared runs one simulation", "--workers"]),
        (["--workers", "0"], ["--workers", "outside 1..64"]),
    ],
)
def test_bad_access_and_worker_flags_are_one_clear_message(args, words, capsys) -> None:
    try:
        status = app_main(args)
    except SystemExit as exit_:  # argparse's own errors
        status = exit_.code
    err = capsys.readouterr().err
    assert status == 2 and all(word in err for word in words), err


def test_open_network_binding_warns_unless_a_token_is_set() -> None:
    assert "anyone who can reach" in open_network_warning("0.0.0.0", Access())
    assert open_network_warning("0.0.0.0", Access(token="a-token-123")) is None
    assert open_network_warning("127.0.0.1", Access()) is None
    assert open_network_warning("::1", Access()) is None


def test_tokens_compare_whole_and_auto_makes_a_fresh_one() -> None:
    access = Access(token="a-token-123")
    assert access.role("a-token-123") is not None
    assert access.role("a-token-12") is None and access.role(None) is None
    assert access.role("a-token-1234") is None
    auto = {resolve_token("auto", {}) for _ in range(3)}
    assert len(auto) == 3 and all(len(t) >= 16 for t in auto)
    assert resolve_token(None, {"AUV_CONSOLE_TOKEN": "from-the-env"}) == "from-the-env"


def test_a_worker_refuses_a_tab_that_bypassed_the_front() -> None:
    pool = WorkerPool(ConsoleOptions(preset("paper")), 1)
    try:

        async def straight_to_the_worker() -> None:
            url = f"ws://127.0.0.1:{pool.workers[0].port}"
            with pytest.raises(websockets.ConnectionClosed) as closed:  # maybe at its hello
                client = await ws_client_module().connect(url)
                await client.receive_for(10.0)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008

        asyncio.run(straight_to_the_worker())
        time.sleep(1.5)  # the reaper's period: a slot reserved meanwhile is freed
        assert pool.stats()[0]["sim_t"] == {} and list(pool.admission.sessions) == [0]
    finally:
        pool.stop()


def test_the_lecture_command_makes_both_tokens() -> None:
    """README and docs/workshop.md: `--shared --token auto --presenter-token auto`."""
    args = parser().parse_args(["--shared", "--token", "auto", "--presenter-token", "auto"])
    access = access_from(args)
    assert access.token and access.presenter_token and access.token != access.presenter_token
    assert access.role(access.presenter_token) is not access.role(access.token)
