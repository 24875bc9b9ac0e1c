"""A thin, faster backend for python-can's ``virtual`` in-process bus.

python-can's :class:`can.interfaces.virtual.VirtualBus` deep-copies every frame once per
receiving handle and queues it through a lock-and-condition ``queue.Queue``. In a
lockstep run (controller + simulator + can.log handle on one channel, ~9 frames a cycle)
that was a third of the wall time (cProfile of ``ballbot-rt run --sim --lockstep``:
``copy.deepcopy`` 2.3 s of 6.9 s). This subclass keeps the same channel registry and the
same isolation guarantee — every receiver gets its own :class:`can.Message` with its own
copy of the payload — but builds that copy with the constructor, and gives its own
handle a C-implemented ``queue.SimpleQueue``. It interoperates with plain python-can
``virtual`` handles on the same channel in both directions (tests/protocol/test_inproc.py).
"""

from __future__ import annotations

import queue
import time
from typing import Any

import can
from can.interfaces import virtual as _virtual


class InProcessBus(_virtual.VirtualBus):
    """python-can ``virtual`` bus with a cheap per-receiver copy and a lock-free queue."""

    def __init__(self, channel: Any = None, receive_own_messages: bool = False, **kwargs: Any):
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        # Swap our rx queue for a SimpleQueue (same put/get signature, no Condition).
        with _virtual.channels_lock:
            fast: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
            idx = next(i for i, q in enumerate(self.channel) if q is self.queue)
            self.channel[idx] = fast
            self.queue = fast  # type: ignore[assignment]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """python-can ``send``: a copy of ``msg`` per receiver; ``timeout`` [s] on a full queue."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own = self.queue
        data = bytes(msg.data)  # one immutable snapshot; each receiver gets a bytearray of it
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=data,
                is_fd=msg.is_fd,
                is_rx=bus_queue is not own,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
                check=False,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                raise can.CanOperationError("a receiver's queue on this channel is full") from None
