"""The viser server: a session per browser tab (a workshop) or one shared session (a
presenter), the session cap, the theme, and the share tunnel turned off.

Per-tab sessions are built for each client with its own scene and GUI and freed when it
leaves; a reload is a new client and gets a new session. Past the cap a newcomer waits in
line, is told so, and gets a session as soon as one frees. With `shared`, one session draws
on the server's scene and GUI, which every viewer sees and controls.

Sessions and places in line exist only for connected clients, whatever the order in which
viser runs its callbacks: the connect and disconnect callbacks run on viser's event loop
(in order for each client) and only do bookkeeping; a reaper frees within REAP_PERIOD_S
anything held for a connection that closed without a disconnect reaching us; and sessions
are built on one builder thread, never on the event loop or the scheduler thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import gzip
import logging
import math
import random
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any

import viser
import websockets.asyncio.server
from viser.theme import TitlebarConfig, TitlebarImage
from websockets.server import ServerProtocol

from console import url_scenario
from console.access import LOST_NOTICE, NOTICE_HEADER
from console.assets import logo_data_url, retitled
from console.camera import aim_camera, initial_camera
from console.inbound import UPLOAD_PART_BYTES, MessageGuard, bounded_line
from console.presenter import Presenter, request_header
from console.scene import serialize_fast
from console.scheduler import Scheduler, Ticking
from console.session import Session
from console.view import Audience, SessionView
from console.wakeups import Wakeups
from console.workers import Admission, Place, SharedLine, WorkerSeat
from sim.config import Scenario

TITLE = "AUV · Diver Mission Console"
PANEL_LABEL = "Mission control"
DEFAULT_MAX_SESSIONS = 16
DEFAULT_MAX_WAITING = 32  # tabs in the waiting line; one beyond it is told to come back
SHARED_ID = -1  # the shared session's key, where a tab's is its client id
# Each view's drawing phase: its own generator, not the random module's shared state
# (which a test drawing examples while the server builds a view would see move).
_PHASES = random.Random()
MAX_RESTARTS = 3  # rebuilds of a failing view before its viewers are told to reload
RESTART_WINDOW_S = 60.0  # a view failing longer than this after a rebuild starts a new count
MAX_PATH_CHARS = 2048  # of an HTTP request's path; longer ones get 414
# Of one incoming websocket message (viser's own limit is 50 MiB). The largest a browser
# sends is an upload part: viser's client cuts every file into parts of UPLOAD_PART_BYTES
# (a 64 MB recording too), one message each. A bigger message closes its connection (1009).
MAX_MESSAGE_BYTES = 2 * UPLOAD_PART_BYTES
LOST_TEXT = (
    "The worker process that ran your previous session stopped. This is a new session; "
    "the console went on for everyone else."
)
VIEWER_TITLE = "You are watching the presenter's simulation"
VIEWER_TEXT = (
    "The presenter controls it: the controls here are greyed out. You can move your own "
    "camera and download the run (Data tab)."
)
REAP_PERIOD_S = 1.0  # how often sessions and places in line are checked for a gone client
TURNED_AWAY_CLOSE_S = 5.0  # a tab beyond the waiting line is disconnected this long after
TRY_AGAIN_LATER = 1013  # the websocket close code it gets (its page keeps the notice, dimmed)
BRAND = (43, 179, 192)
LOGGER = logging.getLogger(__name__)
# A tab that closes while its view's frame is being drawn: the rest of that frame goes to a
# closed connection. Expected and harmless (the view stops at its next tick); not news.
warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection")


@dataclass(frozen=True)
class ConsoleOptions:
    scenario: Scenario
    host: str = "127.0.0.1"
    port: int = 8080
    shared: bool = False
    max_sessions: int = DEFAULT_MAX_SESSIONS
    max_waiting: int = DEFAULT_MAX_WAITING
    presenter: bool = False  # with shared: only the presenter's tab controls (console/access.py)
    seat: Any = None  # a console.workers.WorkerSeat when this server is one of several workers


def is_connected(client: viser.ClientHandle) -> bool:
    """Whether `client`'s websocket is still open. viser marks the connection's outgoing
    buffer done first thing when it closes, before any disconnect callback (private:
    viser's client list keeps a client that registered after its own disconnect ran)."""
    return not client._websock_connection._state.message_buffer.done


class ConsoleServer:
    def __init__(self, options: ConsoleOptions) -> None:
        self.options = options
        from sim.loop import load_kernels  # numba: here, not in the front, which never steps

        load_kernels()  # before serving: the first tab's build would wait for it
        self.share_requests_refused = 0
        self.ghosts_freed = 0  # sessions or places in line found with their client gone
        self.turned_away = 0  # tabs that found the sessions and the waiting line full
        self.viser = viser.ViserServer(host=options.host, port=options.port, verbose=False)
        self.viser.request_share_url = self._refuse_share  # type: ignore[method-assign]
        self.guard = MessageGuard(self.viser)
        self.guard.install()
        if options.seat is not None:  # a worker: only connections the front hands over
            self.viser._websock_server.on_client_connect(self._refuse_bypass)
        _bound_requests(self.viser)
        if not serialize_fast():
            LOGGER.warning("viser's pose or update messages changed: serialized by viser (slower)")
        websock = self.viser._websock_server
        _wake_safely(websock._broadcast_buffer, websock._server_thread)
        websock.on_client_connect(self._wake_connection_safely)
        self._restarts: dict[int, tuple[int, float]] = {}  # client: (failures in a row, last)
        self._configure()
        self._wakeups = Wakeups()  # one wake-up of viser per tick for every session's frame
        self.scheduler = Scheduler(on_error=self._on_view_error, after_tick=self._wakeups.flush)
        # One thread builds sessions and talks to arriving and waiting tabs, in the order
        # the tabs came: never viser's event loop nor the scheduler thread, which would
        # stall every client or every session for the 0.25-3.5 s a build takes.
        self._builder = ThreadPoolExecutor(1, thread_name_prefix="console-builder")
        self._lock = threading.Lock()
        # The session cap and waiting line, shared with the other workers if there are any.
        self._line = SharedLine(options.seat or WorkerSeat(Admission.for_options(options), 0))
        # Per-tab bookkeeping, changed only under _lock. Every client here is connected or
        # about to be released: _clients holds each one with a session, a reserved slot or
        # a place in line.
        self._clients: dict[int, viser.ClientHandle] = {}
        self._views: dict[int, SessionView | None] = {}  # None while being built
        # Clients waiting for a slot in arrival order, with the notices that told them so.
        self._waiting: dict[int, list[Any]] = {}
        self._to_disconnect: dict[int, float] = {}  # turned-away clients: when to disconnect
        self.shared_view: SessionView | None = None
        if options.shared:
            audience = self._audience(self._all_clients, self.viser._websock_server)
            self.shared_view = self._build(self.viser.scene, self.viser.gui, audience)
            self.scheduler.add(self.shared_view)
        self.presenter = None
        if options.shared and options.presenter:
            self.presenter = Presenter(self.viser, self._open_to_viewers)
        self.viser.on_client_connect(self._on_connect)
        self.viser.on_client_disconnect(self._on_disconnect)
        self._stopping = threading.Event()
        self._reaper = threading.Thread(target=self._reap, name="console-reaper", daemon=True)
        self.scheduler.start()
        self._reaper.start()

    async def _refuse_bypass(self, connection: Any) -> None:
        live = self.viser._websock_server._live_connections.get(connection.client_id)
        await self.options.seat.refuse_bypass(live)

    @property
    def port(self) -> int:
        return self.viser.get_port()

    @property
    def url(self) -> str:
        host = self.options.host
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{self.port}"

    def sessions(self) -> dict[int, Session]:
        """Running sessions by client id (one entry, id -1, in shared mode)."""
        if self.shared_view is not None:
            return {SHARED_ID: self.shared_view.session}
        with self._lock:
            return {cid: view.session for cid, view in self._views.items() if view is not None}

    def waiting(self) -> list[int]:
        """Client ids in the waiting line, longest-waiting first."""
        with self._lock:
            return list(self._waiting)

    def clients_held(self) -> int:
        """Clients holding a session, a slot whose session is being built, or a place in
        line (in per-tab mode)."""
        with self._lock:
            return len(self._clients)

    def stop(self) -> None:
        self._stopping.set()
        self._builder.shutdown(wait=False, cancel_futures=True)
        self.scheduler.stop()
        self.viser.stop()

    def _refuse_share(self, verbose: bool = True) -> None:
        """Replaces `ViserServer.request_share_url`: this console never opens a tunnel."""
        self.share_requests_refused += 1
        if verbose:
            print("auv-console: refused a share-URL request (public tunnels are disabled)")

    def _configure(self) -> None:
        gui = self.viser.gui
        logo = logo_data_url()
        image = TitlebarImage(image_url_light=logo, image_url_dark=logo, image_alt=TITLE, href=None)
        gui.configure_theme(
            titlebar_content=TitlebarConfig(buttons=(), image=image),
            control_width="medium",
            dark_mode=True,
            show_logo=False,
            show_share_button=False,
            brand_color=BRAND,
        )
        gui.set_panel_label(PANEL_LABEL)
        self.viser.scene.set_up_direction("-z")
        position, look_at = initial_camera(self.options.scenario)
        camera = self.viser.initial_camera
        camera.position, camera.look_at, camera.up = position, look_at, (0.0, 0.0, -1.0)

    def _all_clients(self) -> list[viser.ClientHandle]:
        return list(self.viser.get_clients().values())

    def _audience(self, clients: Callable[[], list[viser.ClientHandle]], handler: Any) -> Audience:
        """Who watches, and their messages batched per frame (`handler`: a client's
        connection or the server's broadcast), viser woken once per scheduler tick."""
        return Audience(clients, lambda: self._wakeups.atomic(handler))

    def _build(
        self, scene: viser.SceneApi, gui: viser.GuiApi, audience: Audience, scenario=None
    ) -> SessionView:
        """A session of `scenario` (the console's own by default) and its view."""
        session = Session(scenario or self.options.scenario)
        return SessionView(session, scene, gui, audience, time.monotonic(), _PHASES.random())

    def _later(self, job: Callable[..., None], *args: Any) -> None:
        """Run `job(*args)` on the builder thread, after every job queued before it."""
        with contextlib.suppress(RuntimeError):  # shut down: the server is stopping
            self._builder.submit(_logged(job), *args)

    # -- connection lifecycle: viser's event loop, so in order for each client ------------

    async def _wake_connection_safely(self, connection: Any) -> None:
        _wake_safely(connection._state.message_buffer, self.viser._websock_server._server_thread)

    async def _on_connect(self, client: viser.ClientHandle) -> None:
        """Bookkeeping only (on the event loop it cannot race this client's disconnect):
        a slot, a place in line or neither; what the tab sees is sent by the builder."""
        if not is_connected(client):  # closed before viser registered it: nothing to free
            return
        if self.options.shared:
            if self.presenter is not None:
                self.presenter.admit(client)
            self._later(self._greet, client)
            return
        cid = client.client_id
        with self._lock:
            place = self._line.arrive(cid)
            if place is Place.SESSION:
                self._clients[cid], self._views[cid] = client, None
                job = self._start_session
            elif place is Place.LINE:
                self._clients[cid], self._waiting[cid] = client, []
                job = self._tell_waiting
            else:
                self.turned_away += 1
                job = self._tell_line_full
        self._later(job, client)

    async def _on_disconnect(self, client: viser.ClientHandle) -> None:
        self.guard.forget(client.client_id)
        if self.presenter is not None:
            self.presenter.forget(client.client_id)
        self._release(client.client_id)

    def _reap(self) -> None:
        """Free, within REAP_PERIOD_S, what is held for a client whose connection closed
        without a disconnect callback reaching us (viser runs callbacks as separate jobs)."""
        while not self._stopping.wait(REAP_PERIOD_S):
            with self._lock:
                gone = [cid for cid, client in self._clients.items() if not is_connected(client)]
            for cid in gone:
                self._release(cid, ghost=True)
            self._disconnect_turned_away()
            if self._waiting and self.options.seat is not None:  # a slot freed elsewhere?
                self._admit_waiting()

    def _disconnect_turned_away(self) -> None:
        """Close the connections of tabs turned away TURNED_AWAY_CLOSE_S ago: they hold no
        session nor place, and must not hold a websocket and viser's state of them either."""
        now = time.monotonic()
        with self._lock:
            due = [cid for cid, at in self._to_disconnect.items() if at <= now]
            for cid in due:
                del self._to_disconnect[cid]
        websock = self.viser._websock_server
        for cid in due:
            live = websock._live_connections.get(cid)
            if live is not None:
                with contextlib.suppress(RuntimeError):  # a closed loop: the server stops
                    closing = live.close(TRY_AGAIN_LATER, "the console is full")
                    asyncio.run_coroutine_threadsafe(closing, websock._background_event_loop)

    def _release(self, cid: int, ghost: bool = False) -> None:
        """Free the session, slot or place in line of client `cid` (a `ghost` is counted)."""
        with self._lock:
            held = self._clients.pop(cid, None) is not None
            self.ghosts_freed += held and ghost
            self._restarts.pop(cid, None)
            self._line.release(cid)
            self._waiting.pop(cid, None)
            view = self._views.pop(cid, None)
        if view is not None:
            view.close()
            self.scheduler.remove(view)
        if held:
            self._admit_waiting()

    def _admit_waiting(self) -> None:
        """Give freed slots to the clients waiting longest; tell the rest their place."""
        admitted = []
        with self._lock:
            while self._waiting and self._line.admit(next(iter(self._waiting))):
                cid, notices = next(iter(self._waiting.items()))
                del self._waiting[cid]
                self._views[cid] = None
                admitted.append((self._clients[cid], notices))
        for client, notices in admitted:
            self._later(self._start_session, client, notices)
        self._later(self._show_places_in_line)

    # -- what tabs see: the builder thread ------------------------------------------------

    def _open_to_viewers(self) -> set[str]:
        """The shared view's controls a presenter's viewers may use: the downloads."""
        view = self.shared_view
        return set() if view is None else {b._impl.uuid for b in view.panel.data.download_buttons}

    def _greet(self, client: viser.ClientHandle) -> None:
        aim_camera(client.camera, self.options.scenario)
        if self.presenter is not None and not self.presenter.is_presenter(client.client_id):
            client.add_notification(VIEWER_TITLE, VIEWER_TEXT, auto_close_seconds=None)
        if request_header(client, NOTICE_HEADER) == LOST_NOTICE:
            client.add_notification("Your session was lost", LOST_TEXT, color="orange")
        asked = request_header(client, url_scenario.HEADER)
        notice = url_scenario.shared_notice(asked, self.options.scenario)
        if self.options.shared and notice is not None:
            client.add_notification("Scenario in the address ignored", notice, color="yellow")

    def _start_session(self, client: viser.ClientHandle, notices: Sequence[Any] = ()) -> None:
        """Build the session of a client whose slot is reserved (a None entry), unless
        it left while waiting for its turn."""
        cid = client.client_id
        for notice in notices:
            notice.remove()
        with self._lock:
            if self._views.get(cid, False) is not None or not is_connected(client):
                return
        self._greet(client)
        asked = request_header(client, url_scenario.HEADER)
        scenario, notice = url_scenario.tab_scenario(asked, self.options.scenario)
        if notice is not None:
            client.add_notification("Unknown scenario in the address", notice, color="yellow")
        try:
            audience = self._audience(lambda: [client], client._websock_connection)
            view = self._build(client.scene, client.gui, audience, scenario)
        except Exception:
            LOGGER.exception("could not build a session")
            self._release(cid)
            return
        with self._lock:
            if self._views.get(cid, False) is None and is_connected(client):
                self._views[cid] = view
                self.scheduler.add(view)
                return
        view.close()  # gone while we were building
        self._release(cid)

    def _tell_waiting(self, client: viser.ClientHandle) -> None:
        """Tell a turned-away client it waits in line (the panel's message also shows its
        place in line); keep the notices to remove once it is admitted."""
        with self._lock:
            notices = self._waiting.get(client.client_id)
            if notices is None:  # admitted or gone before its turn
                return
            place = self._line.place(client.client_id)
        self._greet(client)
        notices += [
            client.gui.add_markdown(self._full_message(place)),
            client.add_notification("The console is full", self._full_text(), color="yellow"),
        ]

    def _tell_line_full(self, client: viser.ClientHandle) -> None:
        """Tell a tab beyond the waiting line that it has no place; it is disconnected
        TURNED_AWAY_CLOSE_S later (then it holds nothing)."""
        text = (
            f"All {self.options.max_sessions} simulation sessions are in use and "
            f"{self.options.max_waiting} tabs are already waiting for one. Reload this page "
            "later to try again."
        )
        self._greet(client)
        client.gui.add_markdown(f"### The console is full\n\n{text}")
        client.add_notification("The console is full", text, color="red")
        with self._lock:
            self._to_disconnect[client.client_id] = time.monotonic() + TURNED_AWAY_CLOSE_S

    def _on_view_error(self, view: Ticking, error: Exception) -> None:
        """A view failed in `tick` (the scheduler logged it and dropped it): rebuild it
        on the builder thread, keeping its slot (on the scheduler thread: bookkeeping
        only). A tab's view that keeps failing is given up after MAX_RESTARTS."""
        if not isinstance(view, SessionView):
            return
        view.close()
        with self._lock:
            cids = [cid for cid, v in self._views.items() if v is view]
            if view is self.shared_view:
                cids = [SHARED_ID]
            given_up = [cid for cid in cids if self._count_failure(cid) > MAX_RESTARTS]
            for cid in cids:
                if cid in self._views:
                    self._views[cid] = None  # reserved for the rebuilt view
        for cid in cids:
            self._later(self._restart, cid, view, error, cid in given_up)

    def _count_failure(self, cid: int) -> int:
        """Failures of `cid`'s view in a row (each within RESTART_WINDOW_S of the last)."""
        now = time.monotonic()
        count, last = self._restarts.get(cid, (0, -math.inf))
        count = count + 1 if now - last < RESTART_WINDOW_S else 1
        self._restarts[cid] = (count, now)
        return count

    def _restart(self, cid: int, view: SessionView, error: Exception, give_up: bool) -> None:
        """Clear a failed view's scene and controls, build a new session in its place and
        tell its viewers."""
        reason = bounded_line(f"{type(error).__name__}: {error}")
        if give_up:
            self._tell(view, "This session stopped", f"{reason}. Reload the page to try again.")
            if cid != SHARED_ID:
                self._release(cid)
            return
        if cid == SHARED_ID:
            self.viser.gui.reset()
            self.viser.scene.reset()
            self.shared_view = self._build(self.viser.scene, self.viser.gui, view.audience)
            self.scheduler.add(self.shared_view)
        else:
            client = view.audience.clients()[0]
            client.gui.reset()
            client.scene.reset()
            self._start_session(client)
        self._tell(
            view, "The simulation was restarted", f"It failed ({reason}); it runs again from t = 0."
        )

    def _tell(self, view: SessionView, title: str, text: str) -> None:
        for client in view.audience.clients():
            if is_connected(client):
                client.add_notification(title, text, color="red")

    def _full_text(self) -> str:
        return (
            f"Every simulation session of this console is in use ({self.options.max_sessions} "
            "at most). Keep this tab open: your own session starts here as soon as one frees."
        )

    def _full_message(self, place: int) -> str:
        return (
            f"### The console is full\n\n{self._full_text()}\n\n**You are number {place} in line.**"
        )

    def _show_places_in_line(self) -> None:
        with self._lock:
            for cid, notices in self._waiting.items():
                if notices:
                    notices[0].content = self._full_message(self._line.place(cid))


class LoopSafeEvent(asyncio.Event):
    """An event that threads other than its loop's may `set` (asyncio.Event may not).

    viser's message buffers set their event from whatever thread queues a message: when
    the loop thread added or removed a waiter meanwhile, the scheduler's tick raised
    "deque mutated during iteration" and its session view failed. Off the loop only the
    flag is set; viser wakes the waiters itself with `call_soon_threadsafe(event.set)`
    after every message or atomic batch."""

    def __init__(self, loop_thread: threading.Thread) -> None:
        super().__init__()
        self._loop_thread = loop_thread

    def set(self) -> None:
        if threading.current_thread() is self._loop_thread:
            self._value = False  # else Event.set skips the waiters of a flag set off the loop
            super().set()
        else:
            self._value = True


def _wake_safely(buffer: Any, loop_thread: threading.Thread | None) -> None:
    """Give a viser message buffer a LoopSafeEvent (before anything waits on its own)."""
    assert loop_thread is not None and not buffer.message_event._waiters
    buffer.message_event = LoopSafeEvent(loop_thread)


def _bound_requests(server: viser.ViserServer) -> None:
    """Answer an over-long HTTP path with 414 and a path the file system refuses with 404
    (viser's file server raised on them: a 500), and cap each incoming websocket message
    at MAX_MESSAGE_BYTES. viser keeps its websockets server in a local of the coroutine
    that serves it (`serve_future` in viser 1.1.1's start_server), and fixes max_size in
    it, so it is patched there, on viser's event loop; raises if it is not found (the
    console must not run with those unbounded after a viser or websockets upgrade)."""
    loop = server._websock_server._background_event_loop
    patched = asyncio.run_coroutine_threadsafe(_patch_http_server(), loop).result(timeout=10)
    _titled_pages()  # built once, before a first tab waits for it
    if not patched or not hasattr(ServerProtocol(), "max_message_size"):
        raise RuntimeError(
            "viser's websockets server was not found: HTTP paths and websocket messages "
            "cannot be bounded (viser's internals changed; pinned viser==1.1.1)"
        )


async def _patch_http_server() -> bool:
    """Wrap the process_request of the websockets server served on this event loop."""
    for task in asyncio.all_tasks():
        frame = task.get_coro().cr_frame
        serving = None if frame is None else frame.f_locals.get("serve_future")
        if isinstance(serving, websockets.asyncio.server.Server):
            serving.process_request = _bounded(serving.process_request)
            return True
    return False


def _bounded(serve: Callable[..., Any] | None) -> Callable[..., Any]:
    """`serve` (viser's process_request), run on every request's head before the
    handshake: it bounds the path, and the messages of the connection that follows."""

    def process_request(connection: Any, request: Any) -> Any:
        connection.protocol.max_message_size = MAX_MESSAGE_BYTES  # read per frame
        if len(request.path) > MAX_PATH_CHARS:
            return connection.respond(HTTPStatus.REQUEST_URI_TOO_LONG, "URI too long\n")
        try:
            response = None if serve is None else serve(connection, request)
        except OSError:  # e.g. a path segment over the file system's name limit
            return connection.respond(HTTPStatus.NOT_FOUND, "NOT FOUND\n")
        return _with_title(request, response)

    return process_request


def _with_title(request: Any, response: Any) -> Any:
    """viser's page under the console's title in the browser's tab (viser's is "Viser",
    and it has no setting for it): the same page, its <title> replaced."""
    if response is None or response.status_code != HTTPStatus.OK:
        return response
    if request.path.partition("?")[0] not in ("/", "/index.html"):
        return response
    body = _titled_pages()[response.headers.get("Content-Encoding") == "gzip"]
    del response.headers["Content-Length"]
    response.headers["Content-Length"] = str(len(body))
    return dataclasses.replace(response, body=body)


@functools.cache
def _titled_pages() -> tuple[bytes, bytes]:
    """(plain, gzipped) viser's index.html under TITLE."""
    page = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_text("utf-8")
    titled = retitled(page, TITLE).encode()
    return titled, gzip.compress(titled)


def _logged(job: Callable[..., None]) -> Callable[..., None]:
    """`job`, logging what it raises (a builder job's failure must not go unseen)."""

    def run(*args: Any) -> None:
        try:
            job(*args)
        except Exception:
            LOGGER.exception("console job %s failed", getattr(job, "__name__", job))

    return run
