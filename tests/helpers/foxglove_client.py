"""A minimal Foxglove WebSocket client for the live tests (protocol: JSON control messages,
binary message-data frames ``0x01 | u32 subscription | u64 log time | payload``), written from
the protocol's specification, not from handctl's server: it decodes each channel by what the
server advertised (JSON, or protobuf from the advertised ``FileDescriptorSet``)."""

from __future__ import annotations

import base64
import contextlib
import json
import struct
import time
from collections.abc import Iterator, Sequence
from typing import Any

from websockets.sync.client import ClientConnection, connect

WEBSOCKET_V1 = "foxglove.websocket.v1"
SDK_V1 = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01


@contextlib.contextmanager
def foxglove_client(url: str, subprotocols: Sequence[str]) -> Iterator[FoxgloveTestClient]:
    """A connected :class:`FoxgloveTestClient` offering ``subprotocols``, in that order (closed on
    exit); each test says which it offers, so that a name the server does not answer fails."""
    with connect(url, subprotocols=list(subprotocols), open_timeout=5) as ws:  # type: ignore[arg-type]
        yield FoxgloveTestClient(ws)


def decode(channel: dict[str, Any], payload: bytes) -> Any:
    """The message ``payload`` of an advertised ``channel``: a dict (JSON) or a protobuf
    message built from the channel's schema."""
    if channel["encoding"] == "json":
        return json.loads(payload)
    assert channel["encoding"] == "protobuf", channel["encoding"]
    return _protobuf_class(channel["schemaName"], channel["schema"]).FromString(payload)


_CLASSES: dict[tuple[str, str], Any] = {}


def _protobuf_class(name: str, schema_b64: str) -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    key = (name, schema_b64)
    if key not in _CLASSES:
        files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
        pool = descriptor_pool.DescriptorPool()
        for f in files.file:
            pool.Add(f)
        _CLASSES[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return _CLASSES[key]


class FoxgloveTestClient:
    """Collects advertised channels, subscribes and receives message data."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.channels: dict[str, dict[str, Any]] = {}
        self.server_info: dict[str, Any] | None = None
        self._subs: dict[int, str] = {}
        self._next_sub = 1

    @property
    def subprotocol(self) -> str | None:
        return self.ws.subprotocol

    def _handle_text(self, text: str) -> None:
        msg = json.loads(text)
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def wait_for_channels(self, topics: list[str], timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not all(t in self.channels for t in topics):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"channels not advertised: {topics}; have {list(self.channels)}")
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self._handle_text(frame)

    def subscribe(self, topic: str) -> int:
        sub = self._next_sub
        self._next_sub += 1
        channel_id = self.channels[topic]["id"]
        self.ws.send(
            json.dumps({"op": "subscribe", "subscriptions": [{"id": sub, "channelId": channel_id}]})
        )
        self._subs[sub] = topic
        return sub

    def receive(self, count: int, timeout_s: float = 10.0) -> list[tuple[str, int, bytes]]:
        """Up to ``count`` messages (topic, log time ns, payload) within ``timeout_s``."""
        out: list[tuple[str, int, bytes]] = []
        deadline = time.monotonic() + timeout_s
        while len(out) < count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                frame = self.ws.recv(timeout=remaining)
            except TimeoutError:
                break
            if isinstance(frame, str):
                self._handle_text(frame)
                continue
            if frame and frame[0] == _MESSAGE_DATA:
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                out.append((self._subs.get(sub, "?"), log_time, bytes(frame[13:])))
        return out
