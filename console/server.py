"""The viser server: a session per browser tab (a workshop) or one shared session (a
presenter), the session cap, the theme, and the share tunnel turned off.

Per-tab sessions are built on `on_client_connect` with the client's own scene and GUI and
freed on `on_client_disconnect`; a reload is a new client and gets a new session. Past the
cap a newcomer waits in line, is told so, and gets a session as soon as one frees. With
`shared`, one session draws on the server's scene and GUI, which every viewer sees and
controls.
"""

from __future__ import annotations

import logging
import random
import threading
import time
import traceback
import warnings
from dataclasses import dataclass, replace
from typing import Any

import viser
from viser import _messages as viser_messages
from viser.theme import TitlebarConfig, TitlebarImage

from console.assets import logo_data_url
from console.scheduler import Scheduler, Ticking
from console.session import Session
from console.view import Audience, SessionView, aim_camera, initial_camera
from sim.config import Scenario

TITLE = "AUV · Diver Mission Console"
PANEL_LABEL = "Mission control"
DEFAULT_MAX_SESSIONS = 16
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


def _accept_only_gui_values(websock: Any) -> None:
    """viser applies every key of a client's GuiUpdateMessage to the control's server-side
    state (a raw client can send {"update_cb": []} and cut a control off); a browser only
    ever sends "value", so drop anything else before viser sees it. `websock` is the
    server's `_websock_server` (the shared GUI) or a client's `_websock_connection` (its
    own GUI): private, viser has no public hook."""
    handlers = websock._incoming_handlers
    message_type = viser_messages.GuiUpdateMessage

    def values_only(handler):
        async def guarded(client_id, message):
            updates = {k: v for k, v in message.updates.items() if k == "value"}
            if updates:  # a copy: each connection's handlers are guarded by their own wrap
                await handler(client_id, replace(message, updates=updates))

        return guarded

    handlers[message_type] = [values_only(h) for h in handlers.get(message_type, [])]


class ConsoleServer:
    def __init__(self, options: ConsoleOptions) -> None:
        self.options = options
        self.share_requests_refused = 0
        self.viser = viser.ViserServer(host=options.host, port=options.port, verbose=False)
        self.viser.request_share_url = self._refuse_share  # type: ignore[method-assign]
        _accept_only_gui_values(self.viser._websock_server)
        self._configure()
        self.scheduler = Scheduler(on_error=self._on_view_error)
        self._lock = threading.Lock()
        self._views: dict[int, SessionView | None] = {}  # None while being built
        # Turned-away clients in arrival order, with the notices that told them so.
        self._waiting: dict[int, tuple[viser.ClientHandle, list[Any]]] = {}
        self.shared_view: SessionView | None = None
        if options.shared:
            audience = Audience(self._all_clients, self.viser.atomic)
            self.shared_view = self._build(self.viser.scene, self.viser.gui, audience)
            self.scheduler.add(self.shared_view)
        self.viser.on_client_connect(self._on_connect)
        self.viser.on_client_disconnect(self._on_disconnect)
        self.scheduler.start()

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
            return {-1: self.shared_view.session}
        with self._lock:
            return {cid: view.session for cid, view in self._views.items() if view is not None}

    def stop(self) -> None:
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

    def _build(self, scene: viser.SceneApi, gui: viser.GuiApi, audience: Audience) -> SessionView:
        session = Session(self.options.scenario)
        return SessionView(session, scene, gui, audience, time.monotonic(), random.random())

    def _on_connect(self, client: viser.ClientHandle) -> None:
        _accept_only_gui_values(client._websock_connection)
        aim_camera(client.camera, self.options.scenario)
        if self.options.shared:
            return
        with self._lock:
            admitted = len(self._views) < self.options.max_sessions
            if admitted:
                self._views[client.client_id] = None
            else:  # told under the lock, so that an admission cannot overtake the notices
                self._waiting[client.client_id] = (client, self._tell_full(client))
        if admitted:
            self._start_session(client)

    def _start_session(self, client: viser.ClientHandle) -> None:
        """Build the session of a client whose slot is reserved (a None entry)."""
        try:
            view = self._build(client.scene, client.gui, Audience(lambda: [client], client.atomic))
        except Exception:
            traceback.print_exc()
            with self._lock:
                self._views.pop(client.client_id, None)
            return
        with self._lock:
            if client.client_id in self._views:  # not gone while we were building
                self._views[client.client_id] = view
                self.scheduler.add(view)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._waiting.pop(client.client_id, None)
            view = self._views.pop(client.client_id, None)
            if view is not None:
                view.close()
                self.scheduler.remove(view)
        self._admit_waiting()

    def _admit_waiting(self) -> None:
        """Give freed slots to the clients waiting longest; tell the rest their place."""
        while True:
            with self._lock:
                if not self._waiting or len(self._views) >= self.options.max_sessions:
                    break
                client_id = next(iter(self._waiting))
                client, notices = self._waiting.pop(client_id)
                self._views[client_id] = None
            for notice in notices:
                notice.remove()
            self._start_session(client)
        self._show_places_in_line()

    def _on_view_error(self, view: Ticking, error: Exception) -> None:
        """A view failed in `tick` (the scheduler logged it and dropped it): tell its
        viewers and free its slot."""
        with self._lock:
            ids = [cid for cid, v in self._views.items() if v is view]
            for cid in ids:
                self._views.pop(cid)
        self._admit_waiting()
        if not isinstance(view, SessionView):
            return
        view.close()
        text = f"{type(error).__name__}: {error}. Reload the page to start a new session."
        for client in view.audience.clients():
            try:
                client.add_notification("This session stopped", text, color="red")
            except Exception:  # the client may be gone too
                LOGGER.exception("could not tell a client its session stopped")

    def _tell_full(self, client: viser.ClientHandle) -> list[Any]:
        """Tell a turned-away client it waits in line; return the notices to remove (the
        first, the panel's message, also shows the place in line)."""
        return [
            client.gui.add_markdown(self._full_message(len(self._waiting) + 1)),
            client.add_notification("The console is full", self._full_text(), color="yellow"),
        ]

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
            for place, (_, notices) in enumerate(self._waiting.values(), start=1):
                notices[0].content = self._full_message(place)
