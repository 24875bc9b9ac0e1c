"""``--live``: the run's channels served to the Foxglove app while it runs (docs/DESIGN.md §6.7).

A read-only server of the Foxglove WebSocket protocol (subprotocol
``foxglove.websocket.v1``) on its own non-RT thread (an asyncio loop, the ``websockets``
package). It advertises no capability — no client publish, parameters, services,
connection graph or assets — and a client can only subscribe to and unsubscribe from
the advertised channels; every other client message is answered with a status error,
counted (``refused``) and otherwise ignored: nothing a client sends reaches the
controller, the plan or the configuration (the server holds no reference to them).

Data path: the run recorder (:class:`~ballbot_rt.runtime.recorder.McapRecorder`) hands
each batch of encoded messages to :meth:`LiveServer.publish` (never blocks: a bounded
queue, full → the batch is dropped and counted). Per channel at most ``rate_hz`` messages
per second go on (the per-cycle channels at 500 Hz would cost the GIL more than a viewer
needs; ``run.mcap`` has every message); events (``/log``, ``/plan``, ``/plan/path``) all
go on. Each client has its own bounded queue: a client that does not read fills its TCP
window, its sender waits, its queue fills and the oldest messages are dropped and
counted (``dropped``) — nobody else waits for it, least of all the loop.

The server listens on 127.0.0.1 unless an address is given explicitly.
"""

from __future__ import annotations

import asyncio
import base64
import collections
import contextlib
import json
import logging
import queue
import socket
import struct
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import UsageError

log = logging.getLogger(__name__)

SUBPROTOCOL = "foxglove.websocket.v1"
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
INBOX_BATCHES = 64  # recorder → server batches waiting
CLIENT_QUEUE_MESSAGES = 512  # per client
MAX_CLIENT_MESSAGE_BYTES = 64 * 1024  # a subscribe list of every channel is ~2 kB
MAX_CLIENTS = 16
SEND_BUFFER_BYTES = 64 * 1024  # per client socket (instead of autotuning up to megabytes)
MAX_SUBSCRIPTIONS = 1024
EVENT_TOPICS = frozenset({"/log", "/plan", "/plan/path"})  # never rate-limited
_STATUS_ERROR = 2


class _Client:
    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}  # subscription id → channel id
        self.by_channel: dict[int, int] = {}  # channel id → subscription id
        self.queue: collections.deque[bytes] = collections.deque()
        self.wake = asyncio.Event()


class LiveServer:
    """Foxglove WebSocket server of the run's channels, read-only, on its own thread."""

    def __init__(self, host: str, port: int, *, rate_hz: float = 50.0, name: str = "ballbot_rt"):
        self.host = host
        self.rate_hz = rate_hz
        self.name = name
        self.port = port
        self.dropped = 0  # messages dropped: slow client queues + a full inbox
        self.sent = 0
        self.refused = 0  # client messages refused (publish, parameters, services, …)
        self.clients_total = 0
        self._interval_ns = round(1e9 / rate_hz)
        self._channels: list[Any] = []
        self._limited: set[int] = set()
        self._last_bucket: dict[int, int] = {}
        self._inbox: queue.Queue[tuple[int, np.ndarray, np.ndarray]] = queue.Queue(INBOX_BATCHES)
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Future[Any]] = set()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None  # set when the inbox has batches
        self._thread = threading.Thread(target=self._main, name="ballbot-live", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            why = getattr(self._error, "strerror", None) or str(self._error)
            raise UsageError(f"--live: cannot listen on {host}:{port}: {why}")

    @property
    def url(self) -> str:
        """``ws://HOST:PORT`` (IPv6 hosts in brackets)."""
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{h}:{self.port}"

    @property
    def native_id(self) -> int | None:
        """OS thread id of the server thread."""
        return self._thread.native_id

    # --- called from other threads ----------------------------------------------------------

    def set_channels(self, channels: Sequence[Any]) -> None:
        """The channels to advertise (the recorder's); clients already connected get them too."""
        self._channels = list(channels)
        self._limited = {c.id for c in channels if c.topic not in EVENT_TOPICS}
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._advertise_all)

    def publish(self, blocks: Sequence[Any]) -> None:
        """Hand over a batch of encoded messages (the recorder thread; never blocks)."""
        for b in blocks:
            data, t_ns = b.data, b.log_time_ns
            if b.channel_id in self._limited and len(t_ns):
                bucket = t_ns // self._interval_ns
                prev = np.empty_like(bucket)
                prev[0] = self._last_bucket.get(b.channel_id, -1)
                prev[1:] = bucket[:-1]
                keep = np.flatnonzero(bucket != prev)
                self._last_bucket[b.channel_id] = int(bucket[-1])
                data, t_ns = data[keep], t_ns[keep]
            if not len(t_ns):
                continue
            try:
                self._inbox.put_nowait((b.channel_id, data, t_ns))
            except queue.Full:
                self.dropped += len(t_ns)
        if self._loop is not None and self._wake is not None:
            with contextlib.suppress(RuntimeError):  # the server is already closed
                self._loop.call_soon_threadsafe(self._wake.set)

    def stop(self) -> None:
        """Close every connection and the server; join the thread."""
        if self._loop is not None and self._stop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)

    def stats(self) -> dict[str, Any]:
        """``summary.json`` ``live``."""
        return {
            "url": self.url,
            "rate_hz": self.rate_hz,
            "clients": self.clients_total,
            "sent": self.sent,
            "dropped": self.dropped,
            "refused": self.refused,
        }

    # --- the server thread --------------------------------------------------------------------

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._wake = asyncio.Event()
        async with serve(
            self._handler,
            self.host,
            self.port,
            subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
            max_size=MAX_CLIENT_MESSAGE_BYTES,
            compression=None,
        ) as server:
            sock = next(iter(server.sockets))
            self.port = sock.getsockname()[1]  # port 0: the one the OS chose
            self._ready.set()
            pump = asyncio.create_task(self._pump())
            await self._stop.wait()
            pump.cancel()
            server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 2.0)

    async def _pump(self) -> None:
        """Recorder batches → the subscribed clients' queues (oldest dropped when full)."""
        pack = struct.Struct("<BIQ").pack
        assert self._wake is not None
        while True:
            try:
                cid, data, t_ns = self._inbox.get_nowait()
            except queue.Empty:
                self._wake.clear()
                await self._wake.wait()
                continue
            for c in list(self._clients):
                sub = c.by_channel.get(cid)
                if sub is None:
                    continue
                q = c.queue
                for row, t in zip(data, t_ns.tolist(), strict=True):
                    if len(q) >= CLIENT_QUEUE_MESSAGES:
                        q.popleft()
                        self.dropped += 1
                    q.append(pack(1, sub, t) + row.tobytes())
                c.wake.set()

    async def _handler(self, ws: Any) -> None:
        if len(self._clients) >= MAX_CLIENTS:
            await ws.close(1013, "too many clients")
            return
        sock = ws.transport.get_extra_info("socket") if ws.transport is not None else None
        if sock is not None:  # bounded kernel buffering: a stalled client shows in seconds
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        c = _Client(ws)
        self._clients.add(c)
        self.clients_total += 1
        sender = asyncio.create_task(self._sender(c))
        try:
            await ws.send(
                json.dumps(
                    {
                        "op": "serverInfo",
                        "name": self.name,
                        "capabilities": [],
                        "supportedEncodings": [],
                        "metadata": {},
                        "sessionId": str(time.time_ns()),
                    }
                )
            )
            await ws.send(self._advertise_text())
            async for msg in ws:
                await self._on_message(c, msg)
        except Exception as exc:  # a client's connection failing is its own business
            log.debug("live client closed: %s", exc)
        finally:
            self._clients.discard(c)
            sender.cancel()

    async def _sender(self, c: _Client) -> None:
        while True:
            await c.wake.wait()
            c.wake.clear()
            while c.queue:
                frame = c.queue.popleft()
                await c.ws.send(frame)  # waits while the client's TCP window is full
                self.sent += 1

    def _advertise_text(self) -> str:
        return json.dumps(
            {
                "op": "advertise",
                "channels": [
                    {
                        "id": ch.id,
                        "topic": ch.topic,
                        "encoding": ch.message_encoding,
                        "schemaName": ch.schema_name,
                        "schema": base64.b64encode(ch.schema_data).decode("ascii"),
                        "schemaEncoding": ch.schema_encoding,
                    }
                    for ch in self._channels
                ],
            }
        )

    def _advertise_all(self) -> None:
        text = self._advertise_text()
        for c in list(self._clients):
            task = asyncio.ensure_future(c.ws.send(text))
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

    async def _refuse(self, c: _Client, what: str) -> None:
        self.refused += 1
        await c.ws.send(
            json.dumps(
                {
                    "op": "status",
                    "level": _STATUS_ERROR,
                    "message": f"{what} refused: this server is read-only "
                    "(no clientPublish, parameters or services)",
                }
            )
        )

    async def _on_message(self, c: _Client, msg: Any) -> None:
        if isinstance(msg, bytes):  # client message data (0x01), service call (0x02), …
            await self._refuse(c, f"binary message (opcode {msg[0] if msg else None})")
            return
        try:
            req = json.loads(msg)
            op = req["op"]
        except (ValueError, KeyError, TypeError):
            await self._refuse(c, "malformed message")
            return
        if op == "subscribe":
            valid = {ch.id for ch in self._channels}
            for s in req.get("subscriptions", [])[:MAX_SUBSCRIPTIONS]:
                try:
                    sid, cid = int(s["id"]), int(s["channelId"])
                except (KeyError, TypeError, ValueError):
                    continue
                if (
                    cid in valid
                    and sid not in c.subs
                    and cid not in c.by_channel
                    and len(c.subs) < MAX_SUBSCRIPTIONS
                ):
                    c.subs[sid] = cid
                    c.by_channel[cid] = sid
        elif op == "unsubscribe":
            for sid in req.get("subscriptionIds", [])[:MAX_SUBSCRIPTIONS]:
                cid = c.subs.pop(sid, None) if isinstance(sid, int) else None
                if cid is not None:
                    c.by_channel.pop(cid, None)
        else:
            await self._refuse(c, f"{str(op)[:40]!r}")
