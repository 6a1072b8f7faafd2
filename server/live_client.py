"""A client of Foxglove's WebSocket protocol, to read the live stream (``server.live``) from Python.

Written to the protocol, not to foxglove-sdk: subprotocol ``foxglove.sdk.v1`` (foxglove-sdk 0.30
refuses the older ``foxglove.websocket.v1`` that npm's ``@foxglove/ws-protocol`` offers). Text
messages are JSON objects with an ``op``: the server sends ``serverInfo`` on connecting, then
``advertise`` (channels: id, topic, encoding, schemaName, schemaEncoding, schema) and
``unadvertise`` as channels come and go; the client sends ``subscribe`` (``subscriptions``:
[{id, channelId}]) and ``unsubscribe`` (``subscriptionIds``). Binary messages start with an
opcode byte: 1 is message data (u32 subscription id, u64 log time in ns, then the payload, all
little-endian), 2 the server's time (u64 ns).

Payloads decode with the schema the server advertised: ``protobuf`` channels carry a base64
``FileDescriptorSet`` (read with ``google.protobuf``'s descriptor pool and message factory), ``json``
channels our JSON schemas (validated with ``jsonschema``, whose validator the JSON schema names).

The tests (``tests/test_live.py``) and ``bench/console_rate.py`` use it as the viewer would.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01
TIME = 0x02


@dataclass(frozen=True)
class Channel:
    """An advertised channel. ``schema``: as sent (base64 for protobuf, text for jsonschema)."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: str

    @staticmethod
    def of(d: dict[str, Any]) -> Channel:
        return Channel(
            id=int(d["id"]),
            topic=str(d["topic"]),
            encoding=str(d["encoding"]),
            schema_name=str(d.get("schemaName", "")),
            schema_encoding=str(d.get("schemaEncoding", "")),
            schema=str(d.get("schema", "")),
        )

    def schema_bytes(self) -> bytes:
        """The schema's bytes, as an MCAP file would hold them."""
        return base64.b64decode(self.schema) if self.schema_encoding == "protobuf" else self.schema.encode()


@dataclass(frozen=True)
class Message:
    """One message received: its channel, log time (ns) and payload bytes."""

    channel: Channel
    log_time: int
    data: bytes


@dataclass
class _Decoders:
    pool: descriptor_pool.DescriptorPool = field(default_factory=descriptor_pool.DescriptorPool)
    classes: dict[int, Any] = field(default_factory=dict)


class LiveClient:
    """One connection to a live server at ``url`` (``ws://127.0.0.1:8765``).

    ``server_info`` is the serverInfo message; ``channels`` the advertised channels by id;
    ``server_time`` the last time the server sent (ns, or None). :meth:`receive` reads the next
    message of a subscribed channel, handling the control messages meanwhile. subprotocol: the
    one offered (None: none).
    """

    def __init__(self, url: str, *, timeout: float = 10.0, subprotocol: str | None = SUBPROTOCOL):
        self.timeout = timeout
        self.ws: ClientConnection = connect(
            url,
            subprotocols=None if subprotocol is None else [subprotocol],
            max_size=None,
            open_timeout=timeout,
            compression=None,
        )
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, Channel] = {}
        self.server_time: int | None = None
        self._subscriptions: dict[int, Channel] = {}  # subscription id -> channel
        self._next_id = 1
        self._decoders = _Decoders()
        deadline = time.monotonic() + timeout
        while not self.server_info:
            self._handle(self.ws.recv(timeout=max(0.0, deadline - time.monotonic())))

    def __enter__(self) -> LiveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.ws.close()

    # ---- control

    def _handle(self, frame: str | bytes) -> Message | None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get("op")
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                for d in msg["channels"]:
                    ch = Channel.of(d)
                    self.channels[ch.id] = ch
            elif op == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(int(cid), None)
            return None
        if not frame:
            return None
        if frame[0] == MESSAGE_DATA:
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            ch = self._subscriptions.get(sub)
            return None if ch is None else Message(ch, log_time, bytes(frame[13:]))
        if frame[0] == TIME:
            (self.server_time,) = struct.unpack_from("<Q", frame, 1)
        return None

    def poll(self, timeout: float) -> Message | None:
        """Read one frame from the server (``TimeoutError`` when none comes in ``timeout``
        seconds): a message of a subscribed channel, or None for a control message."""
        return self._handle(self.ws.recv(timeout=timeout))

    def wait_for(self, topics: Iterable[str], timeout: float | None = None) -> dict[str, Channel]:
        """The channels of ``topics`` once all are advertised; ``TimeoutError`` otherwise."""
        wanted = set(topics)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            found = {c.topic: c for c in self.channels.values() if c.topic in wanted}
            if len(found) == len(wanted):
                return found
            left = deadline - time.monotonic()
            if left <= 0:
                missing = ", ".join(sorted(wanted - set(found)))
                raise TimeoutError(f"never advertised: {missing}")
            self._handle(self.ws.recv(timeout=left))

    def subscribe(self, channels: Iterable[Channel]) -> None:
        """Subscribe to ``channels`` (each once)."""
        subs = []
        for ch in channels:
            if ch in self._subscriptions.values():
                continue
            sid, self._next_id = self._next_id, self._next_id + 1
            self._subscriptions[sid] = ch
            subs.append({"id": sid, "channelId": ch.id})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def subscribe_all(self) -> None:
        """Subscribe to every channel advertised so far."""
        self.subscribe(list(self.channels.values()))

    def receive(self, timeout: float | None = None) -> Message:
        """The next message of a subscribed channel; ``TimeoutError`` when none comes in time."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no message")
            msg = self._handle(self.ws.recv(timeout=left))
            if msg is not None:
                return msg

    def receive_topic(self, topic: str, timeout: float | None = None) -> Message:
        """The next message on ``topic`` (messages of other topics are skipped)."""
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            msg = self.receive(max(1e-3, deadline - time.monotonic()))
            if msg.channel.topic == topic:
                return msg

    # ---- decoding

    def decode(self, msg: Message) -> Any:
        """The payload decoded with the schema its channel advertised: a protobuf message, or
        (JSON) a dict validated against the channel's JSON schema."""
        ch = msg.channel
        if ch.encoding == "json":
            payload = json.loads(msg.data)
            if ch.schema_encoding == "jsonschema" and ch.schema:
                import jsonschema

                jsonschema.validate(payload, json.loads(ch.schema))
            return payload
        if ch.encoding == "protobuf" and ch.schema_encoding == "protobuf":
            cls = self._decoders.classes.get(ch.id)
            if cls is None:
                cls = self._decoders.classes[ch.id] = self._protobuf_class(ch)
            return cls.FromString(msg.data)
        raise ValueError(
            f"cannot decode {ch.topic!r}: encoding {ch.encoding!r}, schema {ch.schema_encoding!r}"
        )

    def _protobuf_class(self, ch: Channel) -> Any:
        files = descriptor_pb2.FileDescriptorSet.FromString(ch.schema_bytes())
        pool = self._decoders.pool
        for fd in files.file:
            try:
                pool.FindFileByName(fd.name)
            except KeyError:
                pool.Add(fd)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(ch.schema_name))


def main(argv: list[str] | None = None) -> int:
    """``python -m server.live_client [URL] [--seconds S]``: subscribe to every topic of a live
    stream (and to topics advertised later), read for S seconds (or until interrupted) and print
    messages and megabytes per topic. Prints ``subscribed`` on its own line once subscribed."""
    import argparse
    import contextlib
    import sys
    from collections import Counter

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0] if main.__doc__ else None)
    ap.add_argument("url", nargs="?", default="ws://127.0.0.1:8765")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--wait", type=float, default=10.0, help="seconds to wait for channels to appear")
    args = ap.parse_args(argv)
    counts: Counter[str] = Counter()
    sizes: Counter[str] = Counter()
    with LiveClient(args.url) as client:
        deadline = time.monotonic() + args.wait
        while not client.channels and time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                client.poll(max(0.0, deadline - time.monotonic()))
        client.subscribe_all()
        print("subscribed", flush=True)
        t0 = time.monotonic()
        end = None if args.seconds is None else t0 + args.seconds
        try:
            while end is None or time.monotonic() < end:
                try:
                    msg = client.receive(1.0 if end is None else max(1e-3, min(1.0, end - time.monotonic())))
                except TimeoutError:
                    pass
                else:
                    counts[msg.channel.topic] += 1
                    sizes[msg.channel.topic] += len(msg.data)
                client.subscribe_all()  # topics advertised meanwhile
        except KeyboardInterrupt:
            pass
        except ConnectionClosed:
            print("the server closed the connection", flush=True)
        seconds = time.monotonic() - t0
    for topic in sorted(counts):
        print(f"{topic:<36} {counts[topic] / seconds:8.1f} msg/s {sizes[topic] / seconds / 1e6:8.2f} MB/s")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
