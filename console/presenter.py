"""Presenter mode (`--shared --presenter-token T`): the presenter's tab controls the one
simulation; every other tab is a viewer that sees it all, moves its own camera, may
download the run (its own copy), and whose other controls are shown disabled and ignored
by the server.

The front (console/front.py) tells a worker each tab's role in the `X-Auv-Role` header of
its websocket handshake; a tab that reached the worker some other way counts as a viewer.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import viser
from viser import _messages as viser_messages

from console.access import ROLE_HEADER, Role

# The viewer's disabled flags are sent again after these delays: viser's client drops an
# update for a control it has not been sent yet, and the shared GUI replays separately.
RESEND_AFTER_S = (1.0, 4.0)


def request_header(client: viser.ClientHandle, name: str) -> str | None:
    """A header of the websocket handshake that opened `client` (None if unknown).
    Private viser state: the server keeps each client's websockets connection."""
    live = getattr(client._viser_server._websock_server, "_live_connections", {})
    connection = live.get(client.client_id)
    request = getattr(connection, "request", None)
    return None if request is None else request.headers.get(name)


class Presenter:
    """Who controls the shared session; guards every control message of `server`."""

    def __init__(
        self, server: viser.ViserServer, open_to_viewers: Callable[[], set[str]] = set
    ) -> None:
        """`open_to_viewers()`: the uuids of the controls a viewer may use too."""
        self.viser = server
        self.open_to_viewers = open_to_viewers
        self._lock = threading.Lock()
        self._presenters: set[int] = set()
        self.ignored = 0  # control messages from viewers dropped
        handlers = server._websock_server._incoming_handlers
        for message_type, callbacks in list(handlers.items()):
            handlers[message_type] = [self._presenter_only(cb) for cb in callbacks]

    def admit(self, client: viser.ClientHandle) -> Role:
        """Note `client`'s role; show a viewer its controls disabled."""
        if request_header(client, ROLE_HEADER) == Role.PRESENTER.value:
            with self._lock:
                self._presenters.add(client.client_id)
            return Role.PRESENTER
        self._disable_controls(client)
        for delay in RESEND_AFTER_S:
            timer = threading.Timer(delay, self._disable_controls, (client,))
            timer.daemon = True
            timer.start()
        return Role.VIEWER

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._presenters.discard(client_id)

    def is_presenter(self, client_id: int) -> bool:
        with self._lock:
            return client_id in self._presenters

    def _presenter_only(self, handler):
        async def guarded(client_id, message):
            if self.is_presenter(client_id) or self._open(message):
                await handler(client_id, message)
                return
            self.ignored += 1
            client = self.viser.get_clients().get(client_id)
            if client is not None and isinstance(message, viser_messages.GuiUpdateMessage):
                self._restore(client, message.uuid)

        return guarded

    def _open(self, message: object) -> bool:
        return (
            isinstance(message, viser_messages.GuiUpdateMessage)
            and message.uuid in self.open_to_viewers()
        )

    def _inputs(self) -> dict[str, Any]:
        return dict(self.viser.gui._gui_input_handle_from_uuid)

    def _disable_controls(self, client: viser.ClientHandle) -> None:
        if self.is_presenter(client.client_id):
            return
        for uuid in self._inputs().keys() - self.open_to_viewers():
            self._send(client, uuid, {"disabled": True})

    def _restore(self, client: viser.ClientHandle, uuid: str) -> None:
        """A viewer changed a control anyway: put its true value back, disabled."""
        handle = self._inputs().get(uuid)
        if handle is not None:
            self._send(client, uuid, {"disabled": True, "value": handle.value})

    @staticmethod
    def _send(client: viser.ClientHandle, uuid: str, updates: dict[str, Any]) -> None:
        message = viser_messages.GuiUpdateMessage(uuid, updates)
        client._websock_connection.queue_message(message)
