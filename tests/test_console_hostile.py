"""A raw websocket client that ignores the browser's checks: out-of-range, wrong-typed,
unknown and malformed messages change nothing beyond the bounds and break nothing."""

from __future__ import annotations

import asyncio
import gzip
import logging
import math
import re
import threading
import time
import urllib.error
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest
from console_testing import connect, console_server, only_session, poll, wait_for_label
from viser import _messages as viser_messages

from console.export import EXPORTS, backlog_bytes
from console.inbound import (
    LOG_BURST,
    MAX_UPLOAD_BYTES,
    UPLOAD_PART_BYTES,
    InvalidMessageError,
    Uploads,
    _field_tests,
    accept_uploads,
    check_value,
)
from console.scene import HANDLE_OFFSET_M
from console.server import MAX_MESSAGE_BYTES, TITLE, _bound_requests
from console.session import Pause
from console.tuning import AREA_HALF_WIDTH_M, SEABED_DEPTH_M
from sim.log import Log

K_P = "k_p [1/s]"


def drag_message(name: str, position: object, owner: str) -> dict:
    return {
        "type": "TransformControlsUpdateMessage",
        "name": name,
        "wxyz": (1.0, 0.0, 0.0, 0.0),
        "position": position,
        "owner": owner,
    }


async def send_killers(client, owner: str) -> None:
    """The messages that stopped a shared view for everyone (issue 10 §2): a camera at
    infinity, and site drags with 2 and 4 numbers."""
    await client.send_camera(position=(math.inf, 0.0, -2.0))
    await client.send_camera(position=(1e300, -1e300, 0.0), look_at=(math.nan, 0.0, 0.0))
    for position in ((1.0, 2.0), (1.0, 2.0, 3.0, 4.0)):
        await client.send(drag_message("/handles/site", position, owner))
        await client.send(drag_message("/handles/diver", position, owner))


@pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")  # sent on purpose
@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per-tab"])
def test_a_hostile_camera_or_drag_stops_nothing(shared: bool) -> None:
    async def scenario() -> None:
        with console_server(shared=shared) as server:
            async with await connect(server) as viewer, await connect(server) as hostile:
                assert await wait_for_label(hostile, K_P)
                sessions = server.sessions()
                assert await poll(lambda: len(server.sessions()) == (1 if shared else 2))
                sessions = server.sessions()
                hostile_id = -1 if shared else max(sessions)
                await send_killers(hostile, "" if shared else str(hostile_id))
                assert await poll(lambda: sum(server.guard.dropped.values()) >= 6)
                times = {cid: s.state.t for cid, s in sessions.items()}
                await viewer.receive_for(1.5)
                assert server.sessions() == sessions  # no view failed, none was rebuilt
                for cid, session in sessions.items():
                    assert session.fault is None and session.state.t > times[cid] + 0.5
                assert np.all(np.isfinite(sessions[hostile_id].params.guidance.site_n))
                await hostile.send_camera()  # a good camera still counts
                k_p = await wait_for_label(hostile, K_P)
                await hostile.send_gui_value(k_p, 0.7)
                assert await poll(lambda: sessions[hostile_id].params.gains.k_p == 0.7)

    asyncio.run(scenario())


def test_bad_gui_values_are_clamped_or_ignored() -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as client:
                k_p = await wait_for_label(client, K_P)
                _, session = await only_session(server)
                await client.send_gui_value(k_p, 1e9)
                assert await poll(lambda: session.params.gains.k_p == 5.0)
                assert await client.wait_for(lambda c: c.gui[k_p].value == 5.0, 30)  # shown back
                for bad in ("abc", None, [1, 2], {"x": 1}, math.nan, -math.inf, True):
                    await client.send_gui_value(k_p, bad)
                await client.send_gui_updates(k_p, {"max": 1e9, "disabled": False})
                await client.send_gui_updates(k_p, {"no_such_prop": 1})
                await client.send_gui_value("no-such-uuid", 3.0)
                await client.send_gui_value(await wait_for_label(client, "Speed ×1"), "1000")
                await client.send_gui_value(await wait_for_label(client, "Preset"), "../etc")
                await client.send_gui_value(k_p, 7.5)  # past the max the client was "given"
                await client.receive_for(1.0)
                assert session.params.gains.k_p == 5.0
                assert session.speed == 1.0 and session.scenario.name == "paper"
                assert session.fault is None and session.state.t > 0.5

    asyncio.run(scenario())


@pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")  # sent on purpose
def test_dragged_positions_are_clamped_to_the_work_area() -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as client:
                client_id, session = await only_session(server)
                # Paused, the diver stays where the drag put it: running, it swims on (and a
                # loaded machine's catch-up steps moved it past any tolerance, 1 run in 8).
                session.submit(Pause())
                assert await poll(lambda: session.paused)

                async def drag(name: str, position: object) -> None:
                    await client.send(drag_message(name, position, str(client_id)))

                await drag("/handles/diver", (1e9, -1e9, 1e9))
                deepest = min(SEABED_DEPTH_M, session.params.diver.depth_max)  # the diver's own
                limit = [AREA_HALF_WIDTH_M, -AREA_HALF_WIDTH_M, deepest]
                assert await poll(lambda: session.state.diver.p_n.tolist() == limit)
                await drag("/handles/site", (-1e8, 20.0, -50.0))
                # the site (clamped to the area) is where the gizmo is, less its offset
                site = (-AREA_HALF_WIDTH_M, 20.0 - HANDLE_OFFSET_M["site"][1], 0.0)
                assert await poll(lambda: session.params.guidance.site_n == site)
                for position in ((1.0, 2.0), (math.nan, 2.0, 3.0), (-1e12, 0.0, 0.0)):
                    await drag("/handles/site", position)  # dropped before viser sees them
                await client.receive_for(1.0)
                assert session.params.guidance.site_n == site
                assert server.guard.dropped["TransformControlsUpdateMessage"] == 3
                assert session.fault is None

    asyncio.run(scenario())


def test_share_requests_are_refused_and_garbage_only_drops_that_connection() -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as good:
                _, session = await only_session(server)
                bad = await connect(server)
                await bad.send({"type": "ShareUrlRequest"})
                assert await poll(lambda: server.share_requests_refused == 1)
                assert server.viser._share_tunnel is None
                for garbage in (
                    {"type": "NoSuchMessage", "x": 1},
                    {
                        "type": "TransformControlsUpdateMessage",
                        "name": "/handles/site",
                        "wxyz": (1, 0, 0, 0),
                        "position": ("a", "b", "c"),
                        "owner": "",
                    },
                ):
                    await bad.send(garbage)
                await bad.ws.send(b"\xc1 definitely not msgpack")
                await asyncio.sleep(1.0)  # viser drops a connection that sends garbage
                await bad.close()
                t = session.state.t
                await good.receive_for(1.0)
                assert session.state.t > t + 0.5  # the good session kept running
                async with await connect(server) as late:  # and the server still serves
                    assert await wait_for_label(late, K_P)

    asyncio.run(scenario())


def test_a_client_cannot_rewrite_a_shared_controls_internals() -> None:
    """Only "value" updates reach viser: {"update_cb": []} or {"removed": True} from one raw
    client must not cut the shared k_p slider off for everyone."""

    async def scenario() -> None:
        with console_server(shared=True) as server:
            async with await connect(server) as client:
                k_p = await wait_for_label(client, K_P)
                session = server.sessions()[-1]
                await client.send_gui_updates(k_p, {"update_cb": [], "removed": True})
                await client.receive_for(0.5)
                await client.send_gui_value(k_p, 0.4)
                assert await poll(lambda: session.params.gains.k_p == 0.4)

    asyncio.run(scenario())


def test_a_client_cannot_rewrite_its_own_controls_internals() -> None:
    """The same for a per-tab session: its GUI lives on the client's own connection."""

    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as client:
                k_p = await wait_for_label(client, K_P)
                _, session = await only_session(server)
                await client.send_gui_updates(k_p, {"update_cb": [], "removed": True})
                await client.receive_for(0.5)
                await client.send_gui_value(k_p, 0.4)
                assert await poll(lambda: session.params.gains.k_p == 0.4)

    asyncio.run(scenario())


def upload_messages(button: str, transfer: str, content: bytes, declared: int | None = None):
    """A browser's upload: its start, then parts of at most 512 KiB."""
    size = len(content) if declared is None else declared
    parts = [content[i : i + UPLOAD_PART_BYTES] for i in range(0, len(content), UPLOAD_PART_BYTES)]
    start = {
        "type": "FileTransferStartUpload",
        "source_component_uuid": button,
        "transfer_uuid": transfer,
        "filename": "scenario.toml",
        "mime_type": "text/plain",
        "part_count": math.ceil(size / UPLOAD_PART_BYTES),
        "size_bytes": size,
    }
    return [start] + [
        {
            "type": "FileTransferPart",
            "source_component_uuid": button,
            "transfer_uuid": transfer,
            "part_index": i,
            "content": part,
        }
        for i, part in enumerate(parts)
    ]


async def refused_uploads(client, n: int, within_s: float = 10.0) -> list[str]:
    """The bodies of the first `n` "Upload refused" notifications the client receives."""
    bodies: list[str] = []
    deadline = time.monotonic() + within_s
    while len(bodies) < n and time.monotonic() < deadline:
        bodies += [m["props"]["body"] for m in await client.receive_one(0.5)
                   if m["type"] == "NotificationShowMessage"
                   and m["props"]["title"] == "Upload refused"]  # fmt: skip
    return bodies


def test_uploads_go_only_to_registered_controls_within_their_cap() -> None:
    async def scenario() -> None:
        with console_server(shared=True) as server:
            button = server.viser.gui.add_upload_button("Load scenario")
            accept_uploads(button, max_bytes=1000)
            received: list[bytes] = []
            button.on_upload(lambda event: received.append(event.target.value.content))
            async with await connect(server) as client:
                k_p = await wait_for_label(client, K_P)
                for message in (
                    *upload_messages(k_p, "to-a-slider", b"x" * 100),
                    *upload_messages(button._impl.uuid, "too-big", b"x" * 2000),
                    *upload_messages(button._impl.uuid, "lies", b"x" * 3000, declared=900),
                ):
                    await client.send(message)
                assert await refused_uploads(client, 2) == [
                    "upload to a control that takes none: nothing changed.",
                    "a file of 2.0 KiB (at most 1000 bytes): nothing changed.",
                ]
                for message in upload_messages(button._impl.uuid, "fine", b"[scenario]"):
                    await client.send(message)
                assert await poll(lambda: received == [b"[scenario]"])
                await client.receive_for(0.5)
                assert received == [b"[scenario]"]
                assert server.guard.dropped["FileTransferStartUpload"] == 2
                assert server.guard.dropped["FileTransferPart"] == 3  # 2 with no start, 1 past 900
                assert len(server.guard.uploads) == 1  # "lies" waits for parts that never fit
            assert await poll(lambda: len(server.guard.uploads) == 0)  # dropped with its client
            assert server.viser.gui._current_file_upload_states == {}

    asyncio.run(scenario())


def test_uploads_in_flight_over_all_clients_are_bounded(monkeypatch) -> None:
    """Two recordings of the largest size may arrive at once; a third, from any client, is
    refused until one of them is done (or its client gone)."""
    monkeypatch.setattr("console.inbound.upload_cap", lambda uuid: MAX_UPLOAD_BYTES)
    uploads = Uploads()

    def start(client_id: int, transfer: str) -> None:
        message = upload_messages("button", transfer, b"", declared=MAX_UPLOAD_BYTES)[0]
        del message["type"]
        uploads.start(client_id, viser_messages.FileTransferStartUpload(**message))

    start(1, "a")
    start(2, "b")
    with pytest.raises(InvalidMessageError, match=r"receiving 128\.0 MiB of other uploads"):
        start(3, "c")
    uploads.forget(1)
    start(3, "c")


def test_a_message_over_the_cap_drops_only_its_connection() -> None:
    """viser admitted 50 MiB messages; one over MAX_MESSAGE_BYTES now closes its own
    connection (1009), an upload part of a full 512 KiB does not."""

    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as good, await connect(server) as hostile:
                k_p = await wait_for_label(hostile, K_P)
                assert await poll(lambda: len(server.sessions()) == 2)
                full_part = upload_messages(k_p, "part", b"x" * UPLOAD_PART_BYTES)[1]
                await hostile.send(full_part)  # read and judged (no upload of it in flight)
                assert await poll(lambda: server.guard.dropped["FileTransferPart"] == 1)
                assert hostile.ws.close_code is None  # and the connection stays open
                await hostile.send({**full_part, "content": b"x" * (MAX_MESSAGE_BYTES + 1)})
                assert await hostile.read_until_closed(10) == 1009  # message too big
                t = {cid: s.state.t for cid, s in server.sessions().items()}
                await good.receive_for(1.0)
                assert await poll(lambda: len(server.sessions()) == 1)
                assert all(s.state.t > t[cid] + 0.5 for cid, s in server.sessions().items())
                async with await connect(server) as late:  # and the server still serves
                    assert await wait_for_label(late, K_P)

    asyncio.run(scenario())


def test_a_bad_value_is_logged_as_one_short_line_rate_limited(caplog) -> None:
    async def scenario() -> None:
        with console_server() as server:
            async with await connect(server) as client:
                k_p = await wait_for_label(client, K_P)
                with caplog.at_level(logging.WARNING):
                    for _ in range(50):
                        await client.send_gui_value(k_p, "9" * 1_000_000)
                    assert await poll(lambda: server.guard.dropped["GuiUpdateMessage"] == 50)
                lines = [r.getMessage() for r in caplog.records]
                assert 1 <= len(lines) <= LOG_BURST
                assert all(len(line) < 300 and "\n" not in line for line in lines)
                assert "text of 1000000 characters" in lines[0]

    asyncio.run(scenario())


@pytest.mark.slow
def test_a_client_that_never_reads_gets_one_export_and_slows_no_one() -> None:
    """60 presses of "Download log (CSV)" from a tab that never reads: one export in flight
    at a time, none while the last has not gone out, and the other tab's controls answer."""

    async def scenario() -> None:
        with console_server() as server:
            slow, other = await connect(server), await connect(server)
            button = await wait_for_label(slow, "Download log (CSV)")
            k_p = await wait_for_label(other, K_P)
            assert await poll(lambda: len(server.sessions()) == 2)
            slow_id = min(server.sessions())
            session = server.sessions()[slow_id]
            rows = np.random.default_rng(0).uniform(1, 2, size=(20_000, session.log.data.shape[1]))
            session.log = Log(rows, session.log.max_rows, len(rows))  # a long run: ~13 MB
            sent, refused = EXPORTS.sent, EXPORTS.refused
            for _ in range(60):  # and `slow` never reads again
                await slow.send_gui_value(button, True)
            other_session = server.sessions()[max(server.sessions())]
            for value in (0.6, 0.9, 1.2):
                await other.send_gui_value(k_p, value)
                assert await poll(lambda v=value: other_session.params.gains.k_p == v, 3.0)
                await other.receive_for(1.0)
            assert await poll(lambda: EXPORTS.sent + EXPORTS.refused - sent - refused == 60)
            assert EXPORTS.sent - sent <= 2  # one in the socket, at most one in its buffer
            held = backlog_bytes(server.viser.get_clients()[slow_id])
            assert held < 3 * 13_000_000
            await slow.close()
            assert await poll(EXPORTS.idle)
            await other.close()

    asyncio.run(scenario())


def test_long_or_impossible_http_paths_get_a_clean_answer() -> None:
    def status(server, path: str) -> int:
        try:
            return urllib.request.urlopen(
                f"http://127.0.0.1:{server.port}{path}", timeout=10
            ).status
        except urllib.error.HTTPError as error:
            return error.code

    with console_server() as server:
        assert status(server, "/" + "a" * 8000) == 414  # was a 500
        assert status(server, "/" + "a" * 300) == 404  # a name the file system refuses
        assert status(server, "/") == 200  # and the console still serves


def test_the_page_has_the_console_title_in_both_encodings() -> None:
    """viser's page says "Viser" in the browser's tab; the console's says what it is."""
    with console_server() as server:
        for encoding in ("gzip", "identity"):
            url = f"http://127.0.0.1:{server.port}/?scenario=paper"
            request = urllib.request.Request(url, headers={"Accept-Encoding": encoding})
            with urllib.request.urlopen(request, timeout=10) as answer:
                body = answer.read()
                assert int(answer.headers["Content-Length"]) == len(body)
                assert answer.headers["Content-Encoding"] == encoding
            page = gzip.decompress(body) if encoding == "gzip" else body
            assert re.findall(rb"<title>(.*?)</title>", page) == [TITLE.encode()]


def test_the_http_path_bound_raises_if_it_finds_no_server_to_patch() -> None:
    """It looked for viser's websockets server among all live objects and, finding none
    (say after a viser upgrade), silently left every HTTP path unbounded."""
    loop = asyncio.new_event_loop()  # an event loop that serves nothing
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        not_serving = SimpleNamespace(_websock_server=SimpleNamespace(_background_event_loop=loop))
        with pytest.raises(RuntimeError, match="websocket messages cannot be bounded"):
            _bound_requests(not_serving)  # type: ignore[arg-type]
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
        loop.close()


HOSTILE_VALUES = (
    *(math.nan, math.inf, -math.inf, 1e300, -1e10, 1e9, 0.5, 3, 10**20, True, False, None),
    *("", "x" * 4096, "x" * 4097, b"x", (), [], (1.0, 2.0), [1.0, 2.0, 3.0], (1, 2.0, 3)),
    *((1.0, math.nan, 3.0), (1.0, 2.0, 3.0, 4.0), (1.0, "2", 3.0), ("a", "b"), {"a": 1}),
)


def test_the_fast_field_tests_pass_nothing_the_full_check_refuses() -> None:
    """Camera and drag messages are tested field by field without building paths; a value
    those tests pass must be one `check_value` accepts, for every message type viser has."""
    classes = [c for c in vars(viser_messages).values() if isinstance(c, type)]
    tested = 0
    for cls in (c for c in classes if issubclass(c, viser_messages.Message)):
        for name, hint, passes in _field_tests(cls):
            for value in HOSTILE_VALUES if passes is not None else ():
                if passes(value):
                    check_value(value, hint, name)  # raises if the fast test was too lax
                tested += 1
    assert tested > 1000
