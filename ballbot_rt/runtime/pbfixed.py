"""Protobuf messages of a fixed byte layout, encoded for many rows at once (docs/DESIGN.md §6.7).

``run.mcap`` carries tens of thousands of messages per run; encoding them one by one in
Python would cost the loop more than its budget (they share the GIL). Every message
written here has the same length for every row: each field is always present (proto3
parsers accept a field holding its default value), numbers use fixed-width wire types
(``double``, ``sfixed32``, ``fixed32``), strings are constants, nested messages have a
constant length, and the two varints of ``google.protobuf.Timestamp`` are written
5 bytes wide (an overlong varint — continuation bits over zero groups — is valid
protobuf; parsers read up to 10 bytes). So a message is a template of constant bytes
with value slots at fixed offsets, and :meth:`FixedLayout.encode` fills the slots of N
rows with numpy column copies.

:func:`file_descriptor_set` writes the ``google.protobuf.FileDescriptorSet`` (the MCAP
schema data of encoding ``protobuf``) for the project's own flat message types.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# wire types (protobuf encoding spec)
_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
VARINT_WIDTH = 5  # bytes of a padded varint: values 0 … 2**35 − 1

# FieldDescriptorProto.Type numbers (descriptor.proto)
PROTO_TYPES = {
    "double": 1,
    "int64": 3,
    "uint64": 4,
    "int32": 5,
    "fixed32": 7,
    "bool": 8,
    "string": 9,
    "message": 11,
    "bytes": 12,
    "uint32": 13,
    "sfixed32": 15,
}


def varint(value: int) -> bytes:
    """Minimal protobuf varint of a non-negative integer."""
    if value < 0:
        raise ValueError("varint of a negative number")
    out = bytearray()
    while True:
        b = value & 0x7F
        value >>= 7
        if value:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def tag(field_no: int, wire: int) -> bytes:
    """The key of a field: ``field_no << 3 | wire`` as a varint."""
    return varint(field_no << 3 | wire)


def len_field(field_no: int, data: bytes) -> bytes:
    """A length-delimited field (string, bytes, nested message)."""
    return tag(field_no, _LEN) + varint(len(data)) + data


@dataclass(frozen=True)
class _Slot:
    key: str
    offset: int
    kind: str  # "f8", "i4", "u4", "v5", "raw"
    width: int


class FixedLayout:
    """A protobuf message whose encoding has the same length for every row."""

    def __init__(self) -> None:
        self._tmpl = bytearray()
        self.slots: list[_Slot] = []
        self._cache: tuple[int, np.dtype, np.ndarray] | None = None

    @property
    def size(self) -> int:
        """Bytes of one encoded message."""
        return len(self._tmpl)

    def _slot(self, field_no: int, wire: int, key: str, kind: str, width: int) -> FixedLayout:
        self._tmpl += tag(field_no, wire)
        self.slots.append(_Slot(key, len(self._tmpl), kind, width))
        self._tmpl += bytes(width)
        return self

    def double(self, field_no: int, key: str) -> FixedLayout:
        """``double`` field from column ``key``."""
        return self._slot(field_no, _I64, key, "f8", 8)

    def sfixed32(self, field_no: int, key: str) -> FixedLayout:
        """``sfixed32`` field from column ``key`` (signed, 4 bytes)."""
        return self._slot(field_no, _I32, key, "i4", 4)

    def fixed32(self, field_no: int, key: str) -> FixedLayout:
        """``fixed32`` field from column ``key`` (unsigned, 4 bytes)."""
        return self._slot(field_no, _I32, key, "u4", 4)

    def varint_padded(self, field_no: int, key: str) -> FixedLayout:
        """An integer varint field (``int64``/``int32``/enum) written 5 bytes wide (0 ≤ v < 2**35)."""
        return self._slot(field_no, _VARINT, key, "v5", VARINT_WIDTH)

    def raw_bytes(self, field_no: int, key: str, length: int) -> FixedLayout:
        """``bytes`` field of exactly ``length`` bytes from an (N, length) uint8 column."""
        if length >= 128:
            raise ValueError("fixed bytes fields are shorter than 128 bytes")
        self._tmpl += tag(field_no, _LEN) + varint(length)
        self.slots.append(_Slot(key, len(self._tmpl), "raw", length))
        self._tmpl += bytes(length)
        return self

    def constant(self, field_no: int, data: bytes) -> FixedLayout:
        """A ``string``/``bytes`` field with the same value in every row."""
        self._tmpl += len_field(field_no, data)
        return self

    def message(self, field_no: int, sub: FixedLayout, prefix: str = "") -> FixedLayout:
        """A nested message of layout ``sub`` (its slot keys prefixed by ``prefix``)."""
        self._tmpl += tag(field_no, _LEN) + varint(sub.size)
        base = len(self._tmpl)
        self._tmpl += sub._tmpl
        self.slots += [_Slot(prefix + s.key, base + s.offset, s.kind, s.width) for s in sub.slots]
        return self

    def _dtypes(self) -> tuple[np.dtype, np.ndarray]:
        """A structured dtype over the message bytes (one field per slot) and the template."""
        if getattr(self, "_cache", None) is None or self._cache[0] != len(self.slots):
            fmt = {"f8": "<f8", "i4": "<i4", "u4": "<u4"}
            dt = np.dtype(
                {
                    "names": [f"s{i}" for i in range(len(self.slots))],
                    "formats": [fmt.get(s.kind, ("u1", (s.width,))) for s in self.slots],
                    "offsets": [s.offset for s in self.slots],
                    "itemsize": self.size,
                }
            )
            tmpl = np.frombuffer(bytes(self._tmpl), dtype=np.uint8).copy()
            self._cache = (len(self.slots), dt, tmpl)
        return self._cache[1], self._cache[2]

    def encode(self, n: int, columns: Mapping[str, np.ndarray]) -> np.ndarray:
        """N messages as an (N, size) uint8 array; ``columns[key]`` has N values per slot."""
        dt, tmpl = self._dtypes()
        out = np.empty((n, self.size), dtype=np.uint8)
        out[:] = tmpl
        if n == 0:
            return out
        rec = out.view(dt).reshape(n)  # field assignment casts straight into the bytes
        for i, s in enumerate(self.slots):
            v = columns[s.key]
            name = f"s{i}"
            if s.kind == "v5":
                u = np.asarray(v, dtype=np.int64)
                if (u < 0).any() or (u >= 1 << 35).any():
                    raise ValueError(f"{s.key}: padded varint out of range")
                dst = out[:, s.offset : s.offset + s.width]
                for j in range(VARINT_WIDTH):
                    b = (u >> (7 * j)) & 0x7F
                    dst[:, j] = b | 0x80 if j < VARINT_WIDTH - 1 else b
            else:
                rec[name] = v
        return out


# --- schema data: FileDescriptorSet of flat message types --------------------------------


@dataclass(frozen=True)
class FieldDef:
    """One field of a flat message type: name, number, type name, repeated?"""

    name: str
    number: int
    type: str  # a PROTO_TYPES key
    repeated: bool = False


def _field_proto(f: FieldDef) -> bytes:
    out = len_field(1, f.name.encode())
    out += tag(3, _VARINT) + varint(f.number)
    out += tag(4, _VARINT) + varint(3 if f.repeated else 1)  # LABEL_REPEATED / OPTIONAL
    out += tag(5, _VARINT) + varint(PROTO_TYPES[f.type])
    return out


def file_descriptor_set(full_name: str, fields: Sequence[FieldDef], doc_file: str = "") -> bytes:
    """``FileDescriptorSet`` bytes for one flat proto3 message ``package.Name``."""
    package, _, name = full_name.rpartition(".")
    message = len_field(1, name.encode()) + b"".join(len_field(2, _field_proto(f)) for f in fields)
    file = len_field(1, (doc_file or f"{full_name}.proto").encode())
    if package:
        file += len_field(2, package.encode())
    file += len_field(4, message) + len_field(12, b"proto3")
    return len_field(1, file)


def packed_doubles(field_no: int, values: np.ndarray) -> bytes:
    """A packed ``repeated double`` field."""
    data = np.ascontiguousarray(values, dtype="<f8").tobytes()
    return len_field(field_no, data) if data else b""


def double_field(field_no: int, value: float) -> bytes:
    """One ``double`` field (for the rare messages built one at a time)."""
    return tag(field_no, _I64) + struct.pack("<d", value)
