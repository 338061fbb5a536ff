"""Minimal raw websocket client for viser 1.1.1, for load benchmarks and hostile-client tests.

It speaks the same protocol as viser's web client, without a browser:

- Handshake: websocket subprotocol ``viser-v<version>`` (``viser-v1.1.1``); any other version
  is closed by the server with code 1002.
- Client -> server: one binary frame per message, ``msgpack({"type": <MessageClass>, ...})``.
- Server -> client: binary frames of batched messages::

      [8 B] msgpack size (uint64 LE) [8 B] zstd size (uint64 LE) [zstd(msgpack payload)]
      [padding to 8 B + raw numpy buffers]

  where the payload is ``{"messages": [...], "timestampSec": float,
  "binaryBufferLengths": [...]}`` and numpy arrays inside messages are replaced by
  ``{"__binary_index": i, "dtype": "<f4"}`` placeholders (kept as-is here).
- The server registers a client (runs ``on_client_connect``) only after its first
  ``ViewerCameraMessage``; :func:`connect` sends one straight away.

API (all coroutines run on the caller's asyncio loop)::

    client = await connect("ws://127.0.0.1:8080")   # also: async with await connect(...)
    await client.receive_for(1.0)                   # read batches for 1 s, decode, count
    client.message_counts["SetPositionMessage"]     # Counter of message types received
    client.poses["/auv"]                            # NodePose(position, wxyz) per node name
    uuid = client.gui_uuid("Speed")                 # GUI element id from its label
    client.gui[uuid].value                          # GuiElement(type, label, value, props)
    await client.send_gui_value(uuid, 1e9)          # any value: out of range, wrong type...
    await client.send_camera(position=(0, -5, -2))  # optional later camera moves
    await client.wait_for(lambda c: "/auv" in c.poses, timeout=5.0)  # -> bool
    await client.read_until_closed(timeout=5.0)     # -> the server's close code, or None
    client.frames, client.bytes_received           # raw traffic counters
    await client.close()

Messages decoded into state: ``SetPositionMessage``/``SetOrientationMessage`` (``name``,
``position`` xyz / ``wxyz``, in the parent frame), ``RemoveSceneNodeMessage``, GUI creation
messages (``Gui*Message`` with ``uuid``, ``value``, ``props.label``...), ``GuiUpdateMessage``
(``uuid``, ``updates``) and ``GuiRemoveMessage``; every message is counted by type. Scene nodes
are keyed by name only (per-client and shared variants share a slot). A closed connection
raises ``websockets.ConnectionClosed`` from the receive methods.

What the server does with hostile updates (viser 1.1.1): a ``value`` is cast with the type of
the current value (``float(v)`` for a slider), so range limits are NOT enforced and disabled
inputs can be set; an uncastable one raises inside the server's handler task and is dropped.
Any other key of ``updates`` that names an attribute of the server's handle state is set as
is (e.g. ``{"update_cb": []}`` wipes a control's callbacks, ``{"removed": True}`` kills it).
A client that never sends a camera message still gets the whole scene and GUI and can still
change GUI values, but no ``on_update`` callback runs for it.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import msgspec.msgpack
import viser
import websockets
import zstandard
from websockets.asyncio.client import ClientConnection
from websockets.typing import Subprotocol

HEADER_BYTES = 16
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass
class NodePose:
    """Latest pose of a scene node, in its parent frame (viser's T_parent_local)."""

    position: Vec3 = (0.0, 0.0, 0.0)
    wxyz: Quat = (1.0, 0.0, 0.0, 0.0)


@dataclass
class GuiElement:
    """A GUI element as last described by the server."""

    type: str
    label: str
    value: Any
    props: dict[str, Any] = field(default_factory=dict)


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """Decode one server -> client frame into its list of message dicts."""
    raw_size = int.from_bytes(frame[0:8], "little")
    zstd_size = int.from_bytes(frame[8:16], "little")
    compressed = frame[HEADER_BYTES : HEADER_BYTES + zstd_size]
    inner = zstandard.ZstdDecompressor().decompress(compressed, max_output_size=raw_size)
    payload = msgspec.msgpack.decode(inner)
    return list(payload["messages"])


def camera_message(position: Vec3, look_at: Vec3, up: Vec3) -> dict[str, Any]:
    """A ``ViewerCameraMessage`` as the web client sends it (pose in world, OpenCV camera)."""
    return {
        "type": "ViewerCameraMessage",
        "wxyz": (1.0, 0.0, 0.0, 0.0),
        "position": position,
        "fov": 1.0,
        "near": 0.01,
        "far": 1000.0,
        "image_height": 720,
        "image_width": 1280,
        "look_at": look_at,
        "up_direction": up,
    }


class ViserWsClient:
    """One raw viser connection; build it with :func:`connect`."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.message_counts: Counter[str] = Counter()
        self.frames = 0
        self.bytes_received = 0
        self.poses: dict[str, NodePose] = {}
        self.gui: dict[str, GuiElement] = {}

    async def __aenter__(self) -> ViserWsClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def send(self, message: dict[str, Any]) -> None:
        """Send one raw client -> server message (a dict with a ``type`` key)."""
        await self.ws.send(msgspec.msgpack.encode(message))

    async def send_camera(
        self,
        position: Vec3 = (-5.0, 0.0, -2.0),
        look_at: Vec3 = (0.0, 0.0, 0.0),
        up: Vec3 = (0.0, 0.0, -1.0),
    ) -> None:
        """Report a viewer camera; the first one makes the server register this client."""
        await self.send(camera_message(position, look_at, up))

    async def send_gui_value(self, uuid: str, value: Any) -> None:
        """Set a GUI element's value as a browser would, without any client-side checks."""
        await self.send_gui_updates(uuid, {"value": value})

    async def send_gui_updates(self, uuid: str, updates: dict[str, Any]) -> None:
        """Send a ``GuiUpdateMessage`` with arbitrary property updates."""
        await self.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": updates})

    async def receive_one(self, timeout: float) -> list[dict[str, Any]]:
        """Wait up to ``timeout`` s for one frame; return its decoded messages ([] on timeout)."""
        try:
            frame = await asyncio.wait_for(self.ws.recv(), timeout)
        except TimeoutError:
            return []
        assert isinstance(frame, bytes)
        self.frames += 1
        self.bytes_received += len(frame)
        messages = decode_frame(frame)
        for message in messages:
            self._apply(message)
        return messages

    async def receive_for(self, seconds: float) -> int:
        """Receive and decode frames for ``seconds``; return how many messages arrived."""
        deadline = time.monotonic() + seconds
        count = 0
        while (left := deadline - time.monotonic()) > 0:
            count += len(await self.receive_one(left))
        return count

    async def wait_for(
        self, predicate: Callable[[ViserWsClient], bool], timeout: float = 10.0
    ) -> bool:
        """Receive until ``predicate(self)`` is true or ``timeout`` s pass; return the result."""
        deadline = time.monotonic() + timeout
        while not predicate(self):
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            await self.receive_one(min(left, 0.2))
        return True

    async def read_until_closed(self, timeout: float) -> int | None:
        """Read (and drop) frames until the server closes the connection or ``timeout`` s
        pass; return the close code the server sent (None if it did not close in time).

        Waiting on ``ws.wait_closed()`` alone is not enough: with 16 frames unread,
        websockets stops reading the socket, never sees the server's close frame and waits
        for the server's close timeout instead."""
        try:
            async with asyncio.timeout(timeout):
                while True:
                    await self.ws.recv()
        except websockets.ConnectionClosed:
            return self.ws.close_code
        except TimeoutError:
            return None

    def gui_uuid(self, label: str) -> str:
        """The uuid of the (first) GUI element with this label; KeyError if none."""
        for uuid, element in self.gui.items():
            if element.label == label:
                return uuid
        raise KeyError(label)

    async def close(self) -> None:
        """Close the websocket (idempotent)."""
        await self.ws.close()

    def _apply(self, message: dict[str, Any]) -> None:
        kind = str(message.get("type"))
        self.message_counts[kind] += 1
        if kind == "SetPositionMessage":
            self._pose(message["name"]).position = tuple(message["position"])
        elif kind == "SetOrientationMessage":
            self._pose(message["name"]).wxyz = tuple(message["wxyz"])
        elif kind == "RemoveSceneNodeMessage":
            self.poses.pop(message["name"], None)
        elif kind == "GuiUpdateMessage":
            self._apply_gui_update(message["uuid"], message["updates"])
        elif kind == "GuiRemoveMessage":
            self.gui.pop(message["uuid"], None)
        elif kind.startswith("Gui") and "uuid" in message and "props" in message:
            self._add_gui(kind, message)

    def _pose(self, name: str) -> NodePose:
        return self.poses.setdefault(name, NodePose())

    def _add_gui(self, kind: str, message: dict[str, Any]) -> None:
        props = dict(message["props"])
        label = str(props.get("label", ""))
        self.gui[message["uuid"]] = GuiElement(kind, label, message.get("value"), props)

    def _apply_gui_update(self, uuid: str, updates: dict[str, Any]) -> None:
        element = self.gui.get(uuid)
        if element is None:
            return
        for key, value in updates.items():
            if key == "value":
                element.value = value
            else:
                element.props[key] = value


async def connect(
    url: str,
    *,
    send_camera: bool = True,
    version: str | None = None,
    headers: dict[str, str] | None = None,
) -> ViserWsClient:
    """Open a raw viser connection to ``url`` (``ws://host:port``) and say hello.

    ``version`` overrides the subprotocol version (e.g. to test the mismatch path);
    ``send_camera=False`` leaves the client unregistered on the server; ``headers`` are
    added to the handshake (e.g. the console's token cookie).
    """
    protocol = Subprotocol(f"viser-v{version or viser.__version__}")
    ws = await websockets.connect(
        url,
        subprotocols=[protocol],
        max_size=None,
        compression=None,
        additional_headers=headers,
        ping_interval=None,  # a busy benchmark client must not drop itself for a late pong
    )
    client = ViserWsClient(ws)
    if send_camera:
        await client.send_camera()
    return client
