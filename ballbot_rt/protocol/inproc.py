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

import collections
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
            self.channel[idx] = fast  # type: ignore[call-overload]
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


# --- lockstep: one shared, immutable frame per send ------------------------------------------


class Frame(can.Message):
    """A received classic data frame, one object shared by every lockstep receiver.

    A :class:`can.Message` (isinstance holds, every attribute reads as usual): a standard
    11-bit id, not remote, not an error frame, not FD, received (``is_rx`` True), built
    without python-can's constructor and its checks. Its ``data`` is ``bytes``, so no
    receiver can change what another one reads; receivers must not assign its attributes
    (none does: the controller, the simulator and the CAN logger only read frames). The
    flags are set per frame, not class constants: a slot reads ≈ 5× faster than a class
    attribute that shadows one, and each frame's flags are read by three receivers.
    """

    __slots__ = ()

    def __init__(self, timestamp: float, arbitration_id: int, data: bytes, channel: Any) -> None:
        self.timestamp = timestamp
        self.arbitration_id = arbitration_id
        self.data = data  # type: ignore[assignment]  # immutable on purpose
        self.dlc = len(data)
        self.channel = channel
        self.is_extended_id = False
        self.is_remote_frame = False
        self.is_error_frame = False
        self.is_fd = False
        self.is_rx = True
        self.bitrate_switch = False
        self.error_state_indicator = False


class _FrameQueue(collections.deque):  # type: ignore[type-arg]
    """A lockstep handle's receive queue (one consumer: the handle's owner thread).

    ``deque.append``/``popleft`` are atomic in CPython; ``put`` lets a plain python-can
    ``virtual`` handle on the same channel deliver to it (it never blocks: unbounded).
    """

    __slots__ = ()

    def put(self, item: can.Message, block: bool = True, timeout: float | None = None) -> None:
        """python-can's queue interface: append ``item``."""
        self.append(item)


class LockstepBus(_virtual.VirtualBus):
    """The in-process bus of a lockstep run (docs/DESIGN.md §5.8): frames are not copied.

    Same channel registry as python-can's ``virtual`` bus (it interoperates with plain and
    :class:`InProcessBus` handles on the channel, which still get their own
    :class:`can.Message` copies), but a classic data frame reaches every lockstep handle as
    one shared :class:`Frame` (immutable ``bytes`` data), through a deque; ``recv`` skips python-can's
    generic receive loop (and its per-frame debug logging call). A lockstep run's handles
    are all read without waiting — the simulator answers inside ``poll``; a ``recv`` with
    a timeout on an empty queue sleeps in short slices until a frame or the timeout.
    """

    WAIT_SLICE_S = 0.0002

    def __init__(self, channel: Any = None, receive_own_messages: bool = False, **kwargs: Any):
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)
        with _virtual.channels_lock:
            fast = _FrameQueue()
            idx = next(i for i, q in enumerate(self.channel) if q is self.queue)
            self.channel[idx] = fast  # type: ignore[call-overload]
            self.queue = fast  # type: ignore[assignment]
        self._popleft = fast.popleft
        # Own messages back, or the sender's timestamps kept: python-can's per-receiver copies.
        self._copies_only = bool(self.receive_own_messages or self.preserve_timestamps)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """python-can ``send``: one shared :class:`Frame` (other handles: a copy each)."""
        if (
            msg.is_extended_id
            or msg.is_remote_frame
            or msg.is_error_frame
            or msg.is_fd
            or self._copies_only
            or not self._open
        ):
            InProcessBus.send(self, msg, timeout)  # type: ignore[arg-type]  # raises if closed
            return
        frame = Frame(time.time(), msg.arbitration_id, bytes(msg.data), self.channel_id)
        own = self.queue
        for bus_queue in self.channel:
            if bus_queue is own:
                continue
            if type(bus_queue) is _FrameQueue:
                bus_queue.append(frame)
            else:  # a python-can or InProcessBus handle: its own mutable copy
                bus_queue.put(
                    can.Message(
                        timestamp=frame.timestamp,
                        arbitration_id=frame.arbitration_id,
                        is_extended_id=False,
                        channel=frame.channel,
                        dlc=frame.dlc,
                        data=frame.data,
                        is_rx=True,
                        check=False,
                    ),
                    block=True,
                    timeout=timeout,
                )

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame (None after ``timeout`` [s]; None waits indefinitely)."""
        if self._filters is None and self._open:  # the common case: no filters
            if self.queue:
                return self._popleft()
            if timeout == 0.0:
                return None
        return self._recv_slow(timeout)

    def _recv_slow(self, timeout: float | None) -> can.Message | None:
        q = self.queue
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            self._check_if_open()  # also when the handle is shut down while waiting
            while q:
                msg = self._popleft()
                if self._filters is None or self._matches_filters(msg):
                    return msg
            if end is not None:
                left = end - time.monotonic()
                if left <= 0.0:
                    return None
                time.sleep(min(left, self.WAIT_SLICE_S))
            else:
                time.sleep(self.WAIT_SLICE_S)
