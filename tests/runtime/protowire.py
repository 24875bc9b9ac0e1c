"""An independent protobuf wire-format reader for the tests (no protobuf package needed).

Reads any message into ``{field number: [values]}`` (varint → int, 64-bit → 8 raw bytes,
32-bit → 4 raw bytes, length-delimited → bytes), and a ``FileDescriptorSet`` into
``{message name: {field name: (number, type number, repeated)}}`` — enough to check what
run.mcap's writer produces against the schema it declares, without trusting its code.
"""

from __future__ import annotations

import struct
from typing import Any


def read_varint(buf: bytes, i: int) -> tuple[int, int]:
    """(value, next index) of the varint at ``buf[i]`` (overlong encodings accepted)."""
    shift = value = 0
    for n in range(10):
        b = buf[i + n]
        value |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return value, i + n + 1
    raise ValueError("varint longer than 10 bytes")


def fields(buf: bytes) -> dict[int, list[Any]]:
    """Every field of one message, by number (repeated fields in order)."""
    out: dict[int, list[Any]] = {}
    i = 0
    while i < len(buf):
        key, i = read_varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            v, i = read_varint(buf, i)
        elif wire == 1:
            v, i = buf[i : i + 8], i + 8
        elif wire == 5:
            v, i = buf[i : i + 4], i + 4
        elif wire == 2:
            n, i = read_varint(buf, i)
            v, i = buf[i : i + n], i + n
            if len(v) != n:
                raise ValueError("truncated length-delimited field")
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(number, []).append(v)
    if i != len(buf):
        raise ValueError("trailing bytes")
    return out


def descriptor(fds: bytes) -> dict[str, dict[str, tuple[int, int, bool]]]:
    """Message types of a FileDescriptorSet: full name → field name → (number, type, repeated)."""
    out: dict[str, dict[str, tuple[int, int, bool]]] = {}
    for file in fields(fds).get(1, []):
        f = fields(file)
        package = f[2][0].decode() if 2 in f else ""

        def walk(msg: bytes, prefix: str) -> None:
            m = fields(msg)
            name = f"{prefix}.{m[1][0].decode()}" if prefix else m[1][0].decode()
            out[name] = {}
            for fd in m.get(2, []):
                x = fields(fd)
                out[name][x[1][0].decode()] = (x[3][0], x[5][0], x.get(4, [1])[0] == 3)
            for nested in m.get(3, []):
                walk(nested, name)

        for msg in f.get(4, []):
            walk(msg, package)
    return out


def decode_flat(buf: bytes, schema: dict[str, tuple[int, int, bool]]) -> dict[str, Any]:
    """A flat message of scalar fields as {name: value} (double, sfixed32, fixed32, bytes)."""
    raw = fields(buf)
    out: dict[str, Any] = {}
    for name, (number, typ, repeated) in schema.items():
        vals = raw.get(number, [])
        if typ == 1:  # double
            if repeated:
                out[name] = [x for v in vals for x in struct.unpack(f"<{len(v) // 8}d", v)]
                continue
            vals = [struct.unpack("<d", v)[0] for v in vals]
        elif typ == 15:  # sfixed32
            vals = [struct.unpack("<i", v)[0] for v in vals]
        elif typ == 7:  # fixed32
            vals = [struct.unpack("<I", v)[0] for v in vals]
        if not repeated:
            if len(vals) != 1:
                raise ValueError(f"{name}: {len(vals)} values")
            out[name] = vals[0]
        else:
            out[name] = vals
    return out
