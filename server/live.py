"""The live stream to Foxglove: foxglove-sdk's WebSocket server carrying the session topics.

``ropecpd serve --foxglove`` and ``ropecpd console --foxglove`` run a :class:`LiveStream` beside
the service: the same topics, schemas and encodings as a session recording (``server.session``),
through the same code (:class:`~server.session.SessionStream`), so a layout made on a recording
works live and the other way round. Open ``ws://127.0.0.1:8765`` in Foxglove (Open connection,
Foxglove WebSocket) with ``docs/foxglove-layout.json``.

Foxglove's WebSocket protocol has no authentication of its own: the server listens on
127.0.0.1 and nowhere else, whatever the service's own ``--host`` (there is no parameter to say
otherwise). To watch from another machine, forward the port over SSH (``ssh -L 8765:127.0.0.1:8765
cell-host``), which authenticates and encrypts.

A client that stops reading costs at most ``backlog`` messages (:data:`BACKLOG`): the SDK drops the
oldest data message of a full queue instead of waiting, so the cell never waits for a viewer.
"""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

import foxglove
from foxglove.websocket import Capability, ChannelView, Client, ServerListener

from .session import SessionStream
from .topics import WORLD, Clock, Publisher, now_ns

HOST = "127.0.0.1"
"""The only address the live server binds (see the module docstring)."""
DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""
CONSOLE_TRACKER = "console"
"""The tracker id under which the console streams its own frames (``/trackers/console/...``), so
that a layout can name its topics (``docs/foxglove-layout.json``)."""
BACKLOG = 64
"""Messages queued per client before the oldest is dropped. The largest messages are the camera
image (a 340 x 255 RGB image, 260 kB) and the cloud (5,000 points, 80 kB), so a client that stops
reading holds at most about 64 x 260 kB = 17 MB; at the console's 4 to 6 messages a frame this is
about ten frames of slack for a viewer that falls behind for a moment."""


class _Subscriptions(ServerListener):
    """Counts the subscriptions each topic has had (the SDK calls this on its own thread)."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self.counts[channel.topic] += 1


class LiveServer(Publisher):
    """A :class:`~server.topics.Publisher` whose context's sink is foxglove-sdk's WebSocket server
    on ``127.0.0.1:port`` (port 0: any free one; :attr:`port` says which).

    frame: the world frame's name; clock: the stream's clock, also sent to clients as the
    server's time (``Capability.Time``). backlog: see :data:`BACKLOG`. Raises ``RuntimeError``
    when the port is taken.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        *,
        frame: str = WORLD,
        clock: Clock = now_ns,
        backlog: int = BACKLOG,
        name: str = "RopeCPD",
    ):
        super().__init__(frame=frame, clock=clock)
        self._listener = _Subscriptions()
        self.server = foxglove.start_server(
            name=name,
            host=HOST,
            port=port,
            context=self.context,
            capabilities=[Capability.Time],
            server_listener=self._listener,
            message_backlog_size=backlog,
        )
        self.host = HOST
        self._closed = False

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        """The address to open in Foxglove."""
        return f"ws://{HOST}:{self.port}"

    def subscriptions(self, topic: str) -> int:
        """How many times a client subscribed to ``topic`` so far (a new viewer of the arms'
        meshes needs them sent again: a live stream keeps nothing for latecomers)."""
        return self._listener.counts[topic]

    def broadcast_time(self, t_ns: int) -> None:
        """Tell the clients the stream's time (ns on its clock)."""
        if not self._closed:
            self.server.broadcast_time(t_ns)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.close_channels()
            self.server.stop()


class LiveStream(SessionStream):
    """The session topics (``server.session``) streamed live by a :class:`LiveServer` on
    ``port``; ``options`` are the server's (frame, clock, backlog, name). ``server`` is that
    server."""

    def __init__(self, port: int = DEFAULT_PORT, **options: Any):
        self.server = LiveServer(port, **options)
        super().__init__(self.server, id="live")

    @property
    def url(self) -> str:
        return self.server.url

    def _written(self, t: int, *, urgent: bool) -> None:
        self.server.broadcast_time(t)

    def close(self) -> None:
        super().close()
        self.server.close()
