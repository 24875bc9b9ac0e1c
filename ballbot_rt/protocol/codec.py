"""DBC → precompiled frame codec (the run-time side of hw_config/ballbot.dbc).

cantools parses the DBC once at start-up; from each message this module generates the
typed source of a class ``Msg_<name>`` whose ``encode``/``decode`` work around one
precompiled ``struct.Struct``: signals that are byte-aligned and 8/16/32/64 bits wide are
struct fields of their own (struct does the sign extension), the bytes between them are
unsigned fields taken apart with constant shifts and masks (header nibbles, bits, the
24-bit encoder position). The E2E CRC is filled in / checked with an unrolled table
lookup per payload byte (computed from the field values, not by indexing the frame).
Per frame there is no dict, no per-signal loop and no allocation beyond the frame
(encode) or the result tuple and its floats (decode). ``tools/bench_can.py`` measures it
against cantools and against the one-integer alternative (``int.from_bytes`` + shifts,
or ``struct '<Q'`` over a padded frame).

One generator, two ways to load it (docs/DESIGN.md §4.6): ``tools/gen_codec.py`` writes
the classes of hw_config/ballbot.dbc into the committed module ``_codec_gen.py`` (which
mypyc can compile), keyed by :func:`dbc_digest` of the DBC bytes; a codec whose DBC has
that digest (and whose generator still gives the same text) uses the module's classes,
any other DBC the same source ``exec``'d here at start-up.

Semantics (``tests/protocol/test_codec.py`` proves them equal to cantools):

* ``mc.encode(counter, sender, *values) -> bytes``: values in physical units, in the
  DBC order of the message's payload signals (``mc.signal_names``). Raw value =
  ``round((value − offset) / scale)`` (Python's round, like cantools). Out-of-range
  values **saturate** to the signal's range (the DBC's [min|max] intersected with what
  the bits can hold) — a sensor reports full scale, a current command cannot wrap to
  the opposite sign. NaN or a non-number raises :class:`ProtocolError`. ``counter``
  and ``sender`` are taken mod 16 (the alive counter wraps by design).
* ``mc.decode(data) -> (crc_ok, counter, sender, *values)``: physical values as plain
  ``int`` (scale 1, offset 0: enums, bits, counts) or ``float``, computed as
  ``raw * scale + offset``. A frame whose length is not the message's DLC (or that is
  not bytes-like) raises :class:`ProtocolError`; a bad CRC does not raise, it is
  reported as ``crc_ok = False`` for the E2E classification (:mod:`.e2e`).

Implicit sender (docs/DESIGN.md §4.5): a message whose DBC header has no ``Sender``
signal carries only CRC and Counter (bits 0..11; the payload may start at bit 12). Its
sender's 4-bit node id is folded into the CRC instead of sent — one more CRC byte after
the data ID (AUTOSAR E2E "implicit data ID"): ``encode(counter, sender, ...)`` keeps its
signature, and ``decode(data, sender)`` checks the CRC against ``sender`` (default: the
node id bound by :meth:`Codec.bind_nodes` for the message's one DBC sender) and returns it
in the ``sender`` slot. A frame from another node fails the CRC whatever its payload
(the register after the sender byte differs, and every later CRC step is a bijection);
:meth:`MessageCodec.sender_of` tells who did send it (off the hot path, diagnostics).
"""

from __future__ import annotations

import hashlib
import keyword
import logging
import math
import numbers
import struct
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from ..errors import ConfigError, ProtocolError
from . import crc as _crc
from .constants import HEADER_SIGNALS, MAX_DLC
from .schedule import YAW_DRIVE, Schedule

if TYPE_CHECKING:
    from ..config import HwConfig

# Header layout (docs/ARCHITECTURE.md): name → (start bit, length)
_HEADER_LAYOUT = {"CRC": (0, 8), "Counter": (8, 4), "Sender": (12, 4)}
_IMPLICIT_HEADER_BITS = 12  # CRC + Counter: where an implicit-sender payload may start
_log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One payload signal as the codec packs it (read from the DBC)."""

    name: str
    start_bit: int  # Intel (little-endian) LSB position
    length_bits: int
    signed: bool
    scale: float
    offset: float
    unit: str
    raw_min: int  # saturation limits of the raw value
    raw_max: int
    choices: Mapping[int, str] | None
    comment: str | None

    @property
    def is_integer(self) -> bool:
        """Decodes to int (scale 1, offset 0), else to float."""
        return self.scale == 1 and self.offset == 0

    @property
    def minimum(self) -> float:
        """Smallest physical value the signal carries (in its ``unit``)."""
        return self.raw_min * self.scale + self.offset

    @property
    def maximum(self) -> float:
        """Largest physical value the signal carries (in its ``unit``)."""
        return self.raw_max * self.scale + self.offset

    @property
    def resolution(self) -> float:
        """Physical value of one raw step (in its ``unit``; the scale)."""
        return self.scale


class MessageCodec:
    """Encoder/decoder of one message; ``encode``/``decode`` are generated methods."""

    def __init__(
        self,
        name: str,
        frame_id: int,
        dlc: int,
        data_id: int,
        signals: tuple[SignalSpec, ...],
        *,
        cycle_time_ms: int | None,
        send_type: str | None,
        senders: tuple[str, ...],
        receivers: tuple[str, ...],
        comment: str | None,
        implicit_sender: bool = False,
        impl: Callable[[MessageCodec], Any] | None = None,
    ) -> None:
        self.name = name
        self.frame_id = frame_id
        self.dlc = dlc
        self.data_id = data_id
        self.signals = signals
        self.signal_names = tuple(s.name for s in signals)
        self.cycle_time_ms = cycle_time_ms
        self.send_type = send_type  # "Cyclic" or "Event" (DBC GenMsgSendType)
        self.senders = senders
        self.receivers = receivers
        self.comment = comment
        self.crc_start = _crc.e2e_start(data_id)
        # True: no Sender nibble on the wire; the sender's node id is folded into the CRC
        self.implicit_sender = implicit_sender
        self.sender_id: int | None = None  # implicit: the bound default sender (bind_sender)
        self.source = _generate(self)
        self._load(impl)

    def _load(self, impl: Callable[[MessageCodec], Any] | None) -> None:
        """Use ``impl`` (``Msg_<name>`` of the generated module, maybe compiled), or the
        class exec'd from :attr:`source` if None."""
        self.generated = impl is not None
        self._impl = (impl or _exec_class(self))(self)
        self._impl.sender_id = self.sender_id
        self.encode: Callable[..., bytes] = self._impl.encode
        # decode(data) or, implicit sender, decode(data, sender)
        self.decode: Callable[..., tuple[Any, ...]] = self._impl.decode

    def bind_sender(self, node_id: int) -> None:
        """Implicit sender: ``decode`` checks against ``node_id`` unless told otherwise."""
        if not self.implicit_sender:
            return
        if not 0 <= node_id <= 15:
            raise ProtocolError(f"{self.name}: node id must be 0..15, got {node_id}")
        self.sender_id = node_id
        self._impl.sender_id = node_id  # the generated decode's default sender

    def _start(self, sender: int | None) -> int:
        """CRC register before payload byte 1 (the sender folded in when implicit)."""
        if not self.implicit_sender:
            return self.crc_start
        if sender is None:
            sender = self.sender_id
        if sender is None:
            raise ProtocolError(f"{self.name}: implicit sender: which node sent it?")
        return _crc.TABLE[self.crc_start ^ (sender & 0xF)]

    def sender_of(self, data: bytes | bytearray, candidates: Any) -> int | None:
        """The first node id of ``candidates`` whose CRC ``data`` carries (implicit sender),
        the Sender nibble if the CRC is valid (explicit), else None. Diagnostics only."""
        if len(data) != self.dlc:
            return None
        if not self.implicit_sender:
            if self.crc(data) != data[0]:
                return None
            return data[1] >> 4
        for node_id in candidates:
            if _crc.crc8_update(self._start(node_id), data[1 : self.dlc]) ^ _crc.XOROUT == data[0]:
                return int(node_id)
        return None

    def __repr__(self) -> str:
        return f"MessageCodec({self.name}, id=0x{self.frame_id:03X}, dlc={self.dlc})"

    # -- helpers off the hot path (fault injection, tools, tests) -------------------------

    def decode_array(self, frames: Any, sender: int | None = None) -> tuple[Any, ...]:
        """:meth:`decode` of many frames at once (off the loop thread: the run recorder).

        ``frames``: uint8 array (N, dlc). Returns arrays in ``decode``'s order —
        ``crc_ok`` (bool), ``counter``, ``sender``, then each payload signal (int64 for
        integer signals, float64 ``raw * scale + offset`` else): element i equals
        ``decode(frames[i])`` (tests/protocol/test_codec_array.py). ``sender``: the node
        an implicit-sender message is checked against (default: the bound one).
        """
        import numpy as np

        a = np.asarray(frames, dtype=np.uint8)
        if a.ndim != 2 or a.shape[1] != self.dlc:
            raise ProtocolError(f"{self.name}: expected frames of shape (N, {self.dlc})")
        table = _crc_table_array()
        reg = np.full(len(a), self._start(sender), dtype=np.uint8)
        for j in range(1, self.dlc):
            reg = table[reg ^ a[:, j]]
        crc_ok = (reg ^ np.uint8(_crc.XOROUT)) == a[:, 0]
        padded = np.zeros((len(a), MAX_DLC), dtype=np.uint8)
        padded[:, : self.dlc] = a
        word = padded.view("<u8").reshape(len(a))  # the frame as one little-endian word

        def field(start: int, length: int, signed: bool) -> Any:
            raw = ((word >> np.uint64(start)) & np.uint64((1 << length) - 1)).astype(np.int64)
            if signed:
                half = 1 << (length - 1)
                raw = (raw ^ half) - half
            return raw

        out: list[Any] = [crc_ok]
        start, length = _HEADER_LAYOUT["Counter"]
        out.append(field(start, length, False))
        if self.implicit_sender:
            who = self.sender_id if sender is None else sender
            out.append(np.full(len(a), who, dtype=np.int64))
        else:
            start, length = _HEADER_LAYOUT["Sender"]
            out.append(field(start, length, False))
        for s in self.signals:
            raw = field(s.start_bit, s.length_bits, s.signed)
            if s.is_integer:
                out.append(raw)
            elif s.offset == 0:
                out.append(raw * s.scale)
            else:
                out.append(raw * s.scale + s.offset)
        return tuple(out)

    def crc(self, data: bytes | bytearray, sender: int | None = None) -> int:
        """The E2E CRC that byte 0 of ``data`` should hold (implicit: from ``sender``,
        default the bound one)."""
        return _crc.crc8_update(self._start(sender), data[1 : self.dlc]) ^ _crc.XOROUT

    def with_crc(self, data: bytes | bytearray, sender: int | None = None) -> bytes:
        """``data`` with byte 0 set to its correct CRC (e.g. after tampering with it)."""
        if len(data) != self.dlc:
            raise ProtocolError(self._dlc_problem(data))
        return bytes((self.crc(data, sender),)) + bytes(data[1:])

    def encode_raw(self, counter: int, sender: int, *raw: int) -> bytes:
        """Pack raw integers (no scaling, no saturation; masked to the field) with a valid CRC.

        For fault injection: any bit pattern a broken node could send (out-of-range
        values, reserved enum values), still E2E-valid.
        """
        if len(raw) != len(self.signals):
            raise ProtocolError(
                f"{self.name}: expected {len(self.signals)} raw values, got {len(raw)}"
            )
        v = (counter & 0xF) << 8
        if not self.implicit_sender:
            v |= (sender & 0xF) << 12
        for s, r in zip(self.signals, raw, strict=True):
            v |= (int(r) & ((1 << s.length_bits) - 1)) << s.start_bit
        return self.with_crc(v.to_bytes(self.dlc, "little"), sender)

    def message(self, data: bytes | bytearray, timestamp: float = 0.0) -> can.Message:
        """A python-can frame of this message carrying ``data``."""
        return can.Message(
            arbitration_id=self.frame_id, is_extended_id=False, data=data, timestamp=timestamp
        )

    def _dlc_problem(self, data: Any) -> str:
        try:
            n = len(data)
        except TypeError:
            return f"{self.name}: expected a bytes-like frame, got {type(data).__name__}"
        return f"{self.name} (0x{self.frame_id:03X}): expected DLC {self.dlc}, got {n} bytes"

    def _encode_problem(self, values: tuple[Any, ...]) -> str:
        for s, v in zip(("counter", "sender", *self.signal_names), values, strict=False):
            if not isinstance(v, numbers.Real):  # int, float, bool, numpy scalars
                return f"{self.name}.{s}: expected a number, got {v!r}"
            if math.isnan(v):
                return f"{self.name}.{s}: cannot encode NaN"
        return f"{self.name}: cannot encode {values!r}"


class Codec:
    """All messages of the DBC, by name (``codec["SYNC"]``) and by CAN id (``by_id``)."""

    def __init__(self, messages: tuple[MessageCodec, ...], database: Any, dbc_path: Path) -> None:
        self.messages = messages
        self.by_name: dict[str, MessageCodec] = {m.name: m for m in messages}
        self.by_id: dict[int, MessageCodec] = {m.frame_id: m for m in messages}
        self.database = database  # the cantools Database, ids applied (tools, tests)
        self.dbc_path = dbc_path
        self._schedule: Schedule | None = None
        # optional nodes of the DBC that are configured (drive.yaw → the yaw drive)
        self.optional_nodes: frozenset[str] = frozenset()

    def __getitem__(self, name: str) -> MessageCodec:
        try:
            return self.by_name[name]
        except KeyError:
            raise ProtocolError(f"{self.dbc_path}: no message named {name!r}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.by_name

    def __iter__(self) -> Iterator[MessageCodec]:
        return iter(self.messages)

    def __len__(self) -> int:
        return len(self.messages)

    @property
    def generated(self) -> bool:
        """Every message uses the generated module's classes (not exec'd source)."""
        return all(mc.generated for mc in self.messages)

    def bind_nodes(self, nodes: Mapping[str, int]) -> None:
        """Bind the node ids (``can.nodes``: name → id) of the implicit-sender messages'
        DBC senders: their ``decode`` then checks the CRC against that node by default."""
        for mc in self.messages:
            if mc.implicit_sender:
                node = mc.senders[0].lower()
                if node in nodes:
                    mc.bind_sender(nodes[node])

    @property
    def schedule(self) -> Schedule:
        """The cycle schedule of this DBC (:mod:`.schedule`), derived once."""
        if self._schedule is None:
            self._schedule = Schedule.from_codec(self, self.optional_nodes)
        return self._schedule

    @classmethod
    def from_config(cls, cfg: HwConfig) -> Codec:
        """Load ``cfg.dbc_path`` and apply the CAN ids of ``cfg.can.ids``."""
        path = cfg.dbc_path
        if not path.is_file():
            raise ConfigError(cfg.source, "can.dbc", f"DBC file not found: {path}")
        db = _load_database(path)
        names = {m.name for m in db.messages}
        for name in cfg.can.ids:
            if name not in names:
                raise ConfigError(
                    cfg.source, f"can.ids.{name}", f"no message {name!r} in {path.name}"
                )
        codec = cls._build(db, path, cfg.can.ids)
        codec.bind_nodes(cfg.can.nodes)
        codec.optional_nodes = frozenset((YAW_DRIVE,)) if cfg.drive.yaw else frozenset()
        return codec

    @classmethod
    def from_dbc(
        cls,
        path: str | Path,
        ids: Mapping[str, int] | None = None,
        nodes: Mapping[str, int] | None = None,
        *,
        generated: bool = True,
    ) -> Codec:
        """Load a DBC; ``ids`` (message name → CAN id) override the DBC's frame ids,
        ``nodes`` (node name → id, ``can.nodes``) are bound (:meth:`bind_nodes`);
        ``generated=False``: exec the codec even if the generated module matches the DBC."""
        p = Path(path)
        if not p.is_file():
            raise ProtocolError(f"{p}: DBC file not found")
        db = _load_database(p)
        names = {m.name for m in db.messages}
        for name in ids or {}:
            if name not in names:
                raise ProtocolError(f"{p}: ids: no message named {name!r}")
        codec = cls._build(db, p, ids or {}, generated=generated)
        if nodes:
            codec.bind_nodes(nodes)
        return codec

    @classmethod
    def _build(
        cls, db: Any, path: Path, ids: Mapping[str, int], *, generated: bool = True
    ) -> Codec:
        for m in db.messages:
            if m.name in ids:
                frame_id = ids[m.name]
                if not 0 <= frame_id <= 0x7FF:
                    raise ProtocolError(f"{path}: {m.name}: 0x{frame_id:X} is not an 11-bit id")
                m.frame_id = frame_id
        db.refresh()
        seen: dict[int, str] = {}
        for m in db.messages:
            if m.frame_id in seen:
                raise ProtocolError(
                    f"{path}: {m.name} and {seen[m.frame_id]} share CAN id 0x{m.frame_id:03X}"
                )
            seen[m.frame_id] = m.name
        # the committed module's classes when it was generated from this very DBC
        impls, source_digest = _generated_classes(path) if generated else ({}, "")
        messages = tuple(_message_codec(path, m, impls.get(m.name)) for m in db.messages)
        if impls and _source_digest(messages) != source_digest:
            # generated by another generator (not regenerated after a change): exec instead
            _log.debug("%s is stale (run %s): exec'd codec", GENERATED_MODULE, REGENERATE)
            for mc in messages:
                mc._load(None)
        data_ids: dict[int, str] = {}
        for mc in messages:
            if mc.data_id in data_ids:
                raise ProtocolError(
                    f"{path}: {mc.name} and {data_ids[mc.data_id]} share E2EDataID {mc.data_id}"
                )
            data_ids[mc.data_id] = mc.name
        # The 16-bit data ID enters the CRC as an 8-bit start register: two messages with
        # the same register would accept each other's frames (same DLC, same CRC).
        starts: dict[int, str] = {}
        for mc in messages:
            if mc.crc_start in starts:
                raise ProtocolError(
                    f"{path}: the E2EDataIDs of {mc.name} and {starts[mc.crc_start]} give the"
                    " same CRC start value; their frames could be mistaken for each other"
                )
            starts[mc.crc_start] = mc.name
        return cls(messages, db, path)


def _load_database(path: Path) -> Any:
    import cantools  # only at start-up

    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises parser-specific types; report them all alike
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ProtocolError(f"{path}: cannot load DBC: {first}") from None
    return db


def _message_codec(
    path: Path, m: Any, impl: Callable[[MessageCodec], Any] | None = None
) -> MessageCodec:
    where = f"{path}: {m.name}"
    if m.is_extended_frame:
        raise ProtocolError(f"{where}: extended (29-bit) ids are not used by this protocol")
    if getattr(m, "is_fd", False) or not 2 <= m.length <= MAX_DLC:
        raise ProtocolError(f"{where}: DLC must be 2..8 (classic CAN), got {m.length}")
    if m.is_multiplexed():
        raise ProtocolError(f"{where}: multiplexed messages are not supported")
    attrs = m.dbc.attributes if m.dbc is not None else {}
    if "E2EDataID" not in attrs:
        raise ProtocolError(f"{where}: missing message attribute E2EDataID")
    data_id = int(attrs["E2EDataID"].value)
    if not 0 <= data_id <= 0xFFFF:
        raise ProtocolError(f"{where}: E2EDataID must be 0..65535, got {data_id}")

    by_name = {s.name: s for s in m.signals}
    # No Sender signal: the sender is implicit, folded into the CRC (module docstring).
    implicit = "Sender" not in by_name
    if implicit and len(m.senders) != 1:
        raise ProtocolError(f"{where}: an implicit-sender message needs exactly one sender")
    for name, (start, length) in _HEADER_LAYOUT.items():
        if implicit and name == "Sender":
            continue
        s = by_name.get(name)
        if (
            s is None
            or s.start != start
            or s.length != length
            or s.is_signed
            or s.byte_order != "little_endian"
            or s.scale != 1
            or s.offset != 0
        ):
            raise ProtocolError(
                f"{where}: header signal {name} must be unsigned little-endian {start}|{length}"
                " with scale 1, offset 0"
            )
    payload = []
    for s in m.signals:
        if s.name in HEADER_SIGNALS:
            continue
        sw = f"{where}.{s.name}"
        if s.byte_order != "little_endian":
            raise ProtocolError(f"{sw}: only little-endian (Intel, @1) signals are supported")
        if s.is_float:
            raise ProtocolError(f"{sw}: IEEE float signals are not supported")
        first = _IMPLICIT_HEADER_BITS if implicit else 16
        if s.start < first or s.start + s.length > 8 * m.length:
            raise ProtocolError(
                f"{sw}: bits {s.start}..{s.start + s.length - 1} must lie in the payload"
                f" (bits {first}..{8 * m.length - 1} of a {m.length}-byte frame)"
            )
        if not s.scale > 0:
            raise ProtocolError(f"{sw}: scale must be positive, got {s.scale}")
        if not s.name.isidentifier() or keyword.iskeyword(s.name) or s.name.startswith("_"):
            raise ProtocolError(f"{sw}: signal names must be Python identifiers")
        payload.append(_signal_spec(s))
    return MessageCodec(
        m.name,
        m.frame_id,
        m.length,
        data_id,
        tuple(payload),
        cycle_time_ms=m.cycle_time,
        send_type=m.send_type,
        senders=tuple(m.senders),
        receivers=tuple(sorted(m.receivers)),
        comment=m.comment,
        implicit_sender=implicit,
        impl=impl,
    )


def _to_raw_bound(phys: float, scale: float, offset: float, *, upper: bool) -> int:
    """The innermost raw integer within a physical bound (tolerating float noise)."""
    x = (phys - offset) / scale
    nearest = round(x)
    if abs(x - nearest) < 1e-6:
        return nearest
    return math.floor(x) if upper else math.ceil(x)


def _signal_spec(s: Any) -> SignalSpec:
    if s.is_signed:
        lo, hi = -(1 << (s.length - 1)), (1 << (s.length - 1)) - 1
    else:
        lo, hi = 0, (1 << s.length) - 1
    if s.minimum is not None:
        lo = max(lo, _to_raw_bound(s.minimum, s.scale, s.offset, upper=False))
    if s.maximum is not None:
        hi = min(hi, _to_raw_bound(s.maximum, s.scale, s.offset, upper=True))
    return SignalSpec(
        name=s.name,
        start_bit=s.start,
        length_bits=s.length,
        signed=s.is_signed,
        scale=s.scale,
        offset=s.offset,
        unit=s.unit or "",
        raw_min=lo,
        raw_max=hi,
        choices=dict(s.choices) if s.choices else None,
        comment=s.comment,
    )


# -- code generation ----------------------------------------------------------------------
#
# The frame is cut into struct fields (tools/bench_can.py "codec-variants" measured this
# against one 64-bit integer with shifts: ~1.5x faster both ways):
# * a signal that starts on a byte boundary and is 8/16/32/64 bits wide is its own field
#   (struct does the sign extension);
# * the bytes between such signals form a "run" holding the other signals (header
#   nibbles, bits, the 24-bit Position), read as unsigned B/H/I/Q pieces and taken apart
#   with constant shifts and masks.
# The CRC is fed byte by byte from the field values (encode) or the frame (decode).

_DIRECT_CODES = {
    (1, False): "B",
    (1, True): "b",
    (2, False): "H",
    (2, True): "h",
    (4, False): "I",
    (4, True): "i",
    (8, False): "Q",
    (8, True): "q",
}
# mutate: equivalent[8 → 9] — a piece is taken only if it fits: no 9-byte piece ever does
_PIECES = (8, 4, 2, 1)


@dataclass(frozen=True, slots=True)
class _Bits:
    """One signal (header or payload) for the generator."""

    key: str  # "crc", "counter", "sender" or the payload signal's index as a string
    start_bit: int
    length_bits: int
    signed: bool


@dataclass(slots=True)
class _Field:
    offset: int  # first byte
    size: int  # bytes
    direct: _Bits | None  # the signal this field is, or None for a run
    members: list[_Bits]  # the signals inside a run
    pieces: list[tuple[int, int]]  # run pieces: (byte offset within the run, size)


def _layout(dlc: int, bits: list[_Bits]) -> list[_Field]:
    aligned = {
        b.start_bit // 8: b
        for b in bits
        if b.start_bit % 8 == 0 and b.length_bits in (8, 16, 32, 64)
    }
    fields: list[_Field] = []
    byte = 0
    while byte < dlc:
        if byte in aligned:
            b = aligned[byte]
            fields.append(_Field(byte, b.length_bits // 8, b, [], []))
            byte += b.length_bits // 8
            continue
        end = byte
        while end < dlc and end not in aligned:
            end += 1
        members = [
            b for b in bits if b not in aligned.values() and byte * 8 <= b.start_bit < end * 8
        ]
        pieces, off = [], 0
        while off < end - byte:
            size = next(n for n in _PIECES if n <= end - byte - off)
            pieces.append((off, size))
            off += size
        fields.append(_Field(byte, end - byte, None, members, pieces))
        byte = end
    return fields


# Bump when the generated text changes for the same DBC (it enters the digest).
GENERATOR_VERSION = "1"
GENERATED_MODULE = "ballbot_rt/protocol/_codec_gen.py"  # relative to the repository root
REGENERATE = "python tools/gen_codec.py"  # the command that rewrites it
# float parameters are exact for integers up to 2**53; wider integer signals stay int
_FLOAT_EXACT_BITS = 53


def dbc_digest(dbc_bytes: bytes) -> str:
    """sha256 over the generator version and the DBC file's bytes (the generated module's key)."""
    return hashlib.sha256(
        f"ballbot_rt codec {GENERATOR_VERSION}\n".encode() + dbc_bytes
    ).hexdigest()


def _generate(mc: MessageCodec) -> str:
    """Typed source of the class ``Msg_<name>`` (its ``encode``/``decode``) for one message.

    The same text is ``exec``'d at run time (:func:`_exec_class`) and written into the
    committed module :data:`GENERATED_MODULE` (:func:`generated_module_source`), which
    mypyc can compile.
    """
    dlc = mc.dlc
    implicit = mc.implicit_sender
    n = mc.name
    bits = [_Bits("crc", 0, 8, False), _Bits("counter", 8, 4, False)]
    if not implicit:
        bits.append(_Bits("sender", 12, 4, False))
    bits += [_Bits(str(i), s.start_bit, s.length_bits, s.signed) for i, s in enumerate(mc.signals)]
    fields = _layout(dlc, bits)
    fmt = "<"
    for f in fields:
        if f.direct is not None:
            fmt += _DIRECT_CODES[(f.size, f.direct.signed)]
        else:
            fmt += "".join(_DIRECT_CODES[(size, False)] for _, size in f.pieces)
    assert struct.calcsize(fmt) == dlc

    def raw_name(b: _Bits) -> str:
        return {"crc": "_c", "counter": "_k", "sender": "_s"}.get(b.key, f"_r{b.key}")

    # ---- encode: clamp + round each payload value, build the fields, CRC, pack.
    # The arguments are Any and become int/float inside the ``try`` (mypyc: a typed
    # parameter would refuse a non-number with its own TypeError, not ProtocolError).
    params = ", ".join(("counter", "sender", *mc.signal_names))
    units = ", ".join(f"{g.name} [{g.unit}]" if g.unit else g.name for g in mc.signals)
    enc = [
        f"    def encode(self, {', '.join(f'{p}: Any' for p in params.split(', '))}) -> bytes:",
        f'        """The frame of counter, sender{", " if units else ""}{units}."""',
        "        try:",
        "            _k: int = counter & 15",
        "            _s: int = sender & 15",
    ]
    for i, sig in enumerate(mc.signals):
        if sig.is_integer:
            x = sig.name
        elif sig.offset == 0:
            x = f"{sig.name} / {sig.scale!r}"
        else:
            x = f"({sig.name} - {sig.offset!r}) / {sig.scale!r}"
        # a float holds every integer up to 2**53 exactly; a wider one stays untyped
        wide = sig.is_integer and sig.length_bits > _FLOAT_EXACT_BITS
        enc += [
            f"            _x{i}{'' if wide else ': float'} = {x}",
            f"            if _x{i} >= {sig.raw_max}:",
            f"                _r{i} = {sig.raw_max}",
            f"            elif _x{i} <= {sig.raw_min}:",
            f"                _r{i} = {sig.raw_min}",
            "            else:",
            f"                _r{i} = round(_x{i})",
        ]
    byte_expr: dict[int, str] = {}  # frame byte → expression of its value
    pack_args: list[str] = []
    for j, f in enumerate(fields):
        if f.direct is not None:
            name = raw_name(f.direct)
            pack_args.append(name)
            for k in range(f.size):
                shifted = f"({name} >> {8 * k})" if k else name
                byte_expr[f.offset + k] = (
                    shifted if (f.size == 1 and not f.direct.signed) else f"({shifted} & 255)"
                )
            continue
        terms = []
        for b in f.members:
            rel = b.start_bit - 8 * f.offset
            v = raw_name(b)
            if b.signed:
                v = f"({v} & {(1 << b.length_bits) - 1})"
            terms.append(f"({v} << {rel})" if rel else v)
        enc.append(f"            _w{j} = " + (" | ".join(terms) if terms else "0"))
        for k in range(f.size):
            if f.size == 1:
                byte_expr[f.offset] = f"_w{j}"  # the members fill at most this byte
            else:
                byte_expr[f.offset + k] = f"((_w{j} >> {8 * k}) & 255)" if k else f"(_w{j} & 255)"
        for off, size in f.pieces:
            pack_args.append(
                f"((_w{j} >> {8 * off}) & {(1 << (8 * size)) - 1})"
                if len(f.pieces) > 1
                else f"_w{j}"
            )
    enc.append("        except (TypeError, ValueError, OverflowError):")
    enc.append(f"            raise _ProtocolError(self.mc._encode_problem(({params},))) from None")
    # implicit sender: its node id is one more CRC byte after the data ID (not sent)
    reg = f"_T[{mc.crc_start} ^ _s]" if implicit else str(mc.crc_start)
    for byte in range(1, dlc):
        table = "_TX" if byte == dlc - 1 else "_T"
        enc.append(f"        _c = {table}[{reg} ^ {byte_expr.get(byte, '0')}]")
        reg = "_c"
    enc.append(f"        return _pack_{n}({', '.join(pack_args)})")

    # ---- decode: unpack the fields (struct checks the length), CRC over the bytes the
    # fields hold (ints all the way: no indexing of ``data``), scale
    targets: list[str] = []
    value_of: dict[str, str] = {}
    run_lines: list[str] = []
    frame_byte: dict[int, str] = {}  # frame byte → expression of it from the fields

    def field_bytes(name: str, first: int, size: int, signed: bool) -> None:
        for k in range(size):
            shifted = f"({name} >> {8 * k})" if k else name
            frame_byte[first + k] = shifted if size == 1 and not signed else f"({shifted} & 255)"

    for j, f in enumerate(fields):
        if f.direct is not None:
            name = "_crc" if f.direct.key == "crc" else f"_r{f.direct.key}"
            targets.append(name)
            value_of[f.direct.key] = name
            field_bytes(name, f.offset, f.size, f.direct.signed)
            continue
        if len(f.pieces) == 1:
            targets.append(f"_w{j}")
            field_bytes(f"_w{j}", f.offset, f.size, False)
        else:
            parts = []
            for off, size in f.pieces:
                targets.append(f"_w{j}_{off}")
                parts.append(f"(_w{j}_{off} << {8 * off})" if off else f"_w{j}_{off}")
                field_bytes(f"_w{j}_{off}", f.offset + off, size, False)
            run_lines.append(f"        _w{j} = " + " | ".join(parts))
        for b in f.members:
            rel = b.start_bit - 8 * f.offset
            expr = (
                f"((_w{j} >> {rel}) & {(1 << b.length_bits) - 1})"
                if rel
                else (f"(_w{j} & {(1 << b.length_bits) - 1})")
            )
            if b.signed:
                half = 1 << (b.length_bits - 1)
                expr = f"(({expr} ^ {half}) - {half})"  # two's complement sign extension
            value_of[b.key] = expr
    out = ["_c == _crc", value_of["counter"], "sender" if implicit else value_of["sender"]]
    types = ["bool", "int", "int"]
    for i, s in enumerate(mc.signals):
        raw = value_of[str(i)]
        types.append("int" if s.is_integer else "float")
        if s.is_integer:
            out.append(raw)
        elif s.offset == 0:
            out.append(f"{raw} * {s.scale!r}")
        else:
            out.append(f"({raw} * {s.scale!r} + {s.offset!r})")
    result = f"tuple[{', '.join(types)}]"
    if implicit:  # default: the node bound by bind_sender (unbound: the caller must say)
        dec = [
            f"    def decode(self, data: Any, sender: int | None = None) -> {result}:",
            "        if sender is None:",
            "            sender = self.sender_id",
            "            if sender is None:",
            f'                raise TypeError("{n}.decode(): implicit sender: which node sent it?")',
        ]
    else:
        dec = [f"    def decode(self, data: Any) -> {result}:"]
    dec.insert(
        1, f'        """(crc_ok, counter, sender{", " if units else ""}{units}) of a frame."""'
    )
    dec += [
        "        try:",
        f"            {', '.join(targets)}, = _unpack_{n}(data)",
        "        except (struct.error, TypeError):",
        "            raise _ProtocolError(self.mc._dlc_problem(data)) from None",
        *run_lines,
    ]
    reg = f"_T[{mc.crc_start} ^ (sender & 15)]" if implicit else str(mc.crc_start)
    for byte in range(1, dlc):
        table = "_TX" if byte == dlc - 1 else "_T"
        dec.append(f"        _c = {table}[{reg} ^ {frame_byte[byte]}]")
        reg = "_c"
    dec.append("        return (" + ", ".join(out) + ",)")

    head = [
        f"# struct {fmt!r}",
        f"_S_{n}: Final = struct.Struct({fmt!r})",
        f"_pack_{n}: Final[Callable[..., bytes]] = _S_{n}.pack",
        f"_unpack_{n}: Final[Callable[[Any], tuple[{', '.join(['int'] * len(targets))}]]] = _S_{n}.unpack",
        "",
        "",
        f"class Msg_{n}:",
        f'    """{n}: encode/decode of its frames (ballbot_rt.protocol.codec)."""',
        "",
        "    def __init__(self, mc: Any) -> None:",
        "        self.mc = mc  # the MessageCodec: names and ids for the error messages",
        "        self.sender_id: int | None = None  # implicit sender: the bound node",
        "",
    ]
    return "\n".join([*head, *enc, "", *dec]) + "\n"


# What a generated class uses besides builtins: the generated module's head, and exec'd
# before each class (from __future__: the annotations are for mypyc, never evaluated).
_PRELUDE = """\
from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, Final

from ..errors import ProtocolError as _ProtocolError
from .crc import TABLE, TABLE_XOROUT

_T: Final = TABLE
_TX: Final = TABLE_XOROUT
"""


def _exec_class(mc: MessageCodec) -> Callable[[MessageCodec], Any]:
    """``Msg_<name>`` of :func:`_generate`, compiled from the module's text at run time:
    the prelude, then the class (relative imports resolve in this package)."""
    namespace: dict[str, Any] = {"__name__": __name__, "__package__": __package__}
    code = compile(_PRELUDE + mc.source, f"<ballbot_rt codec {mc.name}>", "exec", dont_inherit=True)
    exec(code, namespace)
    return namespace[f"Msg_{mc.name}"]


def generated_module_source(dbc_path: str | Path) -> str:
    """The text of :data:`GENERATED_MODULE` for a DBC (``tools/gen_codec.py`` writes it)."""
    p = Path(dbc_path)
    codec = Codec.from_dbc(p, generated=False)
    header = (
        f'"""Encode/decode of every message of {p.name}, generated by {REGENERATE}."""\n'
        "\n"
        "# Generated, do not edit: edit the DBC, then run the command above.\n"
        f"# DBC: {p.name}\n"
        f"# digest: sha256 of generator version {GENERATOR_VERSION} + the DBC bytes\n"
    )
    body = "\n\n".join(mc.source for mc in codec)
    classes = "".join(f"    {mc.name!r}: Msg_{mc.name},\n" for mc in codec)
    return (
        f"{header}\n{_PRELUDE}\nDBC_NAME: Final = {p.name!r}\n"
        f"DIGEST: Final = {dbc_digest(p.read_bytes())!r}\n"
        f"SOURCE_DIGEST: Final = {_source_digest(codec.messages)!r}  # sha256 of the classes\n"
        f"\n\n{body}\n\nMESSAGES: Final[dict[str, Any]] = {{\n{classes}}}\n"
    )


def _source_digest(messages: tuple[MessageCodec, ...]) -> str:
    """sha256 of the generated classes' text (what the module holds after its header)."""
    return hashlib.sha256("\n\n".join(mc.source for mc in messages).encode()).hexdigest()


def _generated_classes(dbc_path: Path) -> tuple[Mapping[str, Any], str]:
    """The committed module's classes by message name and the digest of their text, if it
    was generated from these DBC bytes; else none."""
    try:
        from . import _codec_gen
    except ImportError:  # pragma: no cover - the module is committed
        return {}, ""
    if dbc_digest(dbc_path.read_bytes()) != _codec_gen.DIGEST:
        _log.debug("%s: not the DBC of %s: exec'd codec", dbc_path, GENERATED_MODULE)
        return {}, ""
    return _codec_gen.MESSAGES, _codec_gen.SOURCE_DIGEST


_CRC_TABLE_ARRAY: list[Any] = []


def _crc_table_array() -> Any:
    """:data:`crc.TABLE` as a uint8 numpy array (built once, for :meth:`MessageCodec.decode_array`)."""
    if not _CRC_TABLE_ARRAY:
        import numpy as np

        _CRC_TABLE_ARRAY.append(np.array(_crc.TABLE, dtype=np.uint8))
    return _CRC_TABLE_ARRAY[0]
