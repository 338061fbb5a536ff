"""Per-tab sessions over real websocket connections: independent sims, freed on
disconnect, capped; and one shared session with --shared."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from console_testing import (
    blow_up,
    connect,
    console_server,
    poll,
    wait_for_label,
    wait_until,
)

from console.server import TRY_AGAIN_LATER, TURNED_AWAY_CLOSE_S, LoopSafeEvent
from sim.params import PositionMode

STAY = "Stay here · R2"
K_P = "k_p [1/s]"


def new_id(server, known: set[int]) -> int:
    ids = set(server.sessions()) - known
    assert len(ids) == 1
    return ids.pop()


def test_two_clients_get_independent_sessions() -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as a:
                assert await poll(lambda: len(server.sessions()) == 1)
                id_a = new_id(server, set())
                async with await connect(server) as b:
                    assert await poll(lambda: len(server.sessions()) == 2)
                    id_b = new_id(server, {id_a})
                    await a.send_gui_value(await wait_for_label(a, STAY), True)
                    await b.send_gui_value(await wait_for_label(b, K_P), 0.9)
                    sessions = server.sessions()
                    sa, sb = sessions[id_a], sessions[id_b]
                    assert await poll(lambda: sb.params.gains.k_p == 0.9)
                    assert await poll(lambda: sa.state.guidance.position_mode is PositionMode.HOLD)
                    assert sb.state.guidance.position_mode is PositionMode.FOLLOW
                    assert sa.params.gains.k_p != 0.9
                    assert await poll(lambda: sa.state.t > 1.0 and sb.state.t > 1.0)
                    assert await b.wait_for(sees_the_auv_move, timeout=30)

    asyncio.run(scenario())


def test_disconnect_frees_the_session() -> None:
    async def scenario() -> None:
        with console_server() as server:
            client = await connect(server)
            assert await poll(lambda: len(server.sessions()) == 1 and len(server.scheduler) == 1)
            await client.close()
            assert await poll(lambda: len(server.sessions()) == 0 and len(server.scheduler) == 0)

    asyncio.run(scenario())


def test_the_cap_is_enforced_and_a_freed_slot_goes_to_the_one_waiting_longest() -> None:
    async def scenario() -> None:
        with console_server(max_sessions=2) as server:
            a, b = await connect(server), await connect(server)
            assert await poll(lambda: len(server.sessions()) == 2)
            c = await connect(server)
            assert await c.wait_for(_full_message, timeout=30), "the newcomer was not told"
            d = await connect(server)
            assert await d.wait_for(lambda cl: _full_message(cl, "number 2 in line"), timeout=30)
            assert len(server.sessions()) == 2 and len(server.scheduler) == 2
            await a.close()  # c waited longest: its tab gets the slot, no reload
            assert await c.wait_for(lambda cl: not _full_message(cl), timeout=30)
            assert await c.wait_for(sees_the_auv_move, timeout=30)
            assert await d.wait_for(lambda cl: _full_message(cl, "number 1 in line"), timeout=30)
            assert len(server.sessions()) == 2
            await d.close()  # a waiting client leaving frees nothing and breaks nothing
            await b.close()
            assert await poll(lambda: len(server.sessions()) == 1)
            await c.close()
            assert await poll(lambda: len(server.sessions()) == 0)

    asyncio.run(scenario())


def test_a_tab_beyond_the_waiting_line_is_told_then_disconnected() -> None:
    async def scenario() -> None:
        with console_server(max_sessions=1, max_waiting=1) as server:
            a = await connect(server)
            assert await poll(lambda: len(server.sessions()) == 1)
            b = await connect(server)
            assert await b.wait_for(_full_message, timeout=30)
            c = await connect(server)
            assert await c.wait_for(lambda cl: _full_message(cl, "Reload this page later"), 30)
            assert len(server.waiting()) == 1  # b only
            assert server.turned_away == 1 and server.clients_held() == 2
            assert await c.read_until_closed(TURNED_AWAY_CLOSE_S + 5) == TRY_AGAIN_LATER
            assert await poll(lambda: len(server.viser.get_clients()) == 2)  # a and b only
            await a.close()
            assert await b.wait_for(sees_the_auv_move, timeout=30)  # b, not c, got the slot
            assert server.waiting() == [] and server.clients_held() == 1
            await c.close()
            await b.close()
            assert await poll(lambda: server.clients_held() == 0)

    asyncio.run(scenario())


def test_sessions_are_built_on_the_builder_thread_never_the_schedulers() -> None:
    """Admitting a waiting tab after a view failed used to build on the scheduler thread,
    stalling every session for the build (0.25 s warm, 3.5 s cold)."""

    async def scenario() -> None:
        with console_server(max_sessions=1) as server:
            threads: list[str] = []
            build = server._build
            server._build = lambda *a: (threads.append(threading.current_thread().name), build(*a))[
                1
            ]
            first = await connect(server)
            assert await poll(lambda: len(server.sessions()) == 1)
            second = await connect(server)
            assert await poll(lambda: len(server.waiting()) == 1)
            view = next(iter(server._views.values()))
            view.tick = lambda now, dt: 1 / 0  # type: ignore[method-assign]  # fails in the scheduler
            assert await poll(lambda: len(threads) == 2)  # its rebuild
            await first.close()  # and the waiting tab's session
            assert await poll(lambda: len(threads) == 3 and len(server.sessions()) == 1)
            assert all(name.startswith("console-builder") for name in threads), threads
            await second.close()

    asyncio.run(scenario())


def sees_the_auv_move(client) -> bool:
    pose = client.poses.get("/auv")
    return pose is not None and pose.position != (0.0, 0.0, 0.0)


def _full_message(client, words: str = "console is full") -> bool:
    return any(words in str(e.props.get("_markdown", "")) for e in client.gui.values())


def test_shared_mode_runs_one_session_for_every_viewer() -> None:
    async def scenario() -> None:
        with console_server(shared=True) as server:
            async with await connect(server) as a, await connect(server) as b:
                assert list(server.sessions()) == [-1]
                session = server.sessions()[-1]
                await a.send_gui_value(await wait_for_label(a, STAY), True)
                assert await poll(lambda: session.state.guidance.position_mode is PositionMode.HOLD)
                await b.send_gui_value(await wait_for_label(b, K_P), 1.5)
                assert await poll(lambda: session.params.gains.k_p == 1.5)
                k_p = await wait_for_label(a, K_P)  # a may not have read that far yet
                assert await a.wait_for(lambda cl: cl.gui[k_p].value == 1.5, 30)

    asyncio.run(scenario())


def test_a_fault_in_one_session_leaves_the_others_and_the_server_running() -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as a:
                assert await poll(lambda: len(server.sessions()) == 1)
                sa = server.sessions()[new_id(server, set())]
                b = await connect(server)
                assert await poll(lambda: len(server.sessions()) == 2)
                sb = next(s for s in server.sessions().values() if s is not sa)
                assert await poll(lambda: blow_up(sa))
                t = sb.state.t
                await b.receive_for(1.0)
                assert sb.fault is None and sb.state.t > t + 0.5
                restart = await wait_for_label(a, "Simulation")
                await a.send_gui_value(restart, "Restart")
                assert await poll(lambda: sa.fault is None and sa.state.t > 0.5)
                async with await connect(server) as c:
                    assert await wait_for_label(c, K_P)
                await b.close()

    asyncio.run(scenario())


@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per-tab"])
def test_a_view_that_fails_is_rebuilt_and_its_viewers_told(shared: bool) -> None:
    async def scenario() -> None:
        with console_server(shared=shared) as server:
            async with await connect(server) as client:
                assert await poll(lambda: len(server.sessions()) == 1)
                ((key, failing),) = server.sessions().items()
                view = server.shared_view if shared else server._views[key]

                def broken(now: float, wall_dt: float) -> None:
                    raise RuntimeError("injected")

                view.tick = broken  # type: ignore[method-assign]
                told = await wait_for_notification(client, "The simulation was restarted")
                assert "RuntimeError: injected" in told
                assert await poll(lambda: list(server.sessions()) == [key])
                rebuilt = server.sessions()[key]
                assert rebuilt is not failing and len(server.scheduler) == 1
                assert await poll(lambda: rebuilt.state.t > 0.5)  # it runs
                k_p = await wait_for_label(client, K_P)  # and its new controls work
                await client.send_gui_value(k_p, 0.8)
                assert await poll(lambda: rebuilt.params.gains.k_p == 0.8)

    asyncio.run(scenario())


async def wait_for_notification(client, title: str, timeout_s: float = 30.0) -> str:
    """The body of the first notification with this title ("" if none came in time)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for message in await client.receive_one(0.2):
            props = message.get("props", {})
            if message.get("type") == "NotificationShowMessage" and props["title"] == title:
                return str(props["body"])
    return ""


def test_a_message_queued_off_the_loop_never_touches_the_loops_waiters() -> None:
    """viser sets its buffers' asyncio.Event from the scheduler thread; a plain Event
    then resolves the loop's waiter futures from that thread (and raised "deque mutated
    during iteration" when the loop changed them meanwhile, stopping a session)."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        event = LoopSafeEvent(thread)
        waiting = asyncio.run_coroutine_threadsafe(event.wait(), loop)
        assert wait_until(lambda: bool(event._waiters))
        event.set()  # off the loop, as viser's push does
        assert event.is_set() and not any(w.done() for w in event._waiters)
        loop.call_soon_threadsafe(event.set)  # viser's own wake-up, on the loop
        assert waiting.result(timeout=5) is True  # woken, though the flag was already set
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
