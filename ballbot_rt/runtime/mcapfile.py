"""An MCAP writer for blocks of equal-size messages (docs/DESIGN.md §6.7).

The ``mcap`` package's writer takes one message per call (≈ 3 µs each in Python; the
foxglove-sdk's ≈ 0.7 µs): ~150 000 messages of a 1m_diag run would cost more GIL time than
the loop can spare (the ≤ 5 % budget, tools/bench_mcap.py). Here the messages come in
*blocks* — N messages of one channel with the same encoded size, an (N, size) uint8 array
and N log times — and a chunk's Message records and MessageIndex records are built with
numpy, a handful of array operations per block. The file layout follows the MCAP spec
(magic, Header, Schema and Channel records, Chunks each followed by their MessageIndex
records, DataEnd, a summary section with the Schemas, Channels, Statistics and ChunkIndex
records and their SummaryOffsets, Footer, magic); the non-bulk records are written with
the ``mcap`` package's record classes. Chunks are lz4-compressed (lz4 releases the
GIL while compressing) — lz4: a third faster than zstd at level 1, files ~1.5× larger.

Within a chunk the records are grouped by channel (then by size), in time order inside a
group; each channel's MessageIndex lists its messages by log time — MCAP readers use the
indexes (or sort) and do not assume an order inside a chunk.
"""

from __future__ import annotations

import functools
import struct
import zlib
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MSG_HEADER = 1 + 8 + 2 + 4 + 8 + 8  # opcode, record length, channel, sequence, log/publish time
_MSG_DTYPE_CACHE: dict[int, np.dtype] = {}


@dataclass
class Block:
    """N messages of one channel, each ``records.shape[1]`` bytes, with their times [ns]."""

    channel_id: int
    data: np.ndarray  # (N, size) uint8
    log_time_ns: np.ndarray  # (N,) int64
    sequence: np.ndarray  # (N,) uint32
    cycle: np.ndarray  # (N,) int64 — the control cycle (chunk boundaries fall between cycles)

    def split(self, cycle: int) -> tuple[Block, Block]:
        """(messages of cycles < ``cycle``, the rest)."""
        i = int(np.searchsorted(self.cycle, cycle, side="left"))
        return (
            Block(self.channel_id, self.data[:i], self.log_time_ns[:i], self.sequence[:i], self.cycle[:i]),
            Block(self.channel_id, self.data[i:], self.log_time_ns[i:], self.sequence[i:], self.cycle[i:]),
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self.log_time_ns)


def _message_dtype(size: int) -> np.dtype:
    """A Message record of ``size`` data bytes: the constant head (opcode, record length,
    channel — one 11-byte field, written once per block), sequence, (log, publish) time."""
    dt = _MSG_DTYPE_CACHE.get(size)
    if dt is None:
        dt = np.dtype(
            [
                ("head", "V11"),
                ("sequence", "<u4"),
                ("times", "<u8", (2,)),
                ("data", "u1", (size,)),
            ]
        )
        assert dt.itemsize == _MSG_HEADER + size
        _MSG_DTYPE_CACHE[size] = dt
    return dt


def _message_indexes(blocks: list[Block], start: int) -> tuple[bytes, dict[int, int]]:
    """The chunk's MessageIndex records (ascending channel id) and where each one starts.

    ``blocks`` in chunk order (sorted by channel, then size); a channel's entries are
    (log time, offset in the chunk) sorted by time — stable, so ties keep chunk order. All
    channels' entries are built at once; only a channel with blocks of several sizes (its
    times interleaved, e.g. ``/can/raw`` by DLC) is sorted.
    """
    lens = np.array([len(b) for b in blocks], dtype=np.int64)
    steps = np.array([_MSG_HEADER + b.data.shape[1] for b in blocks], dtype=np.int64)
    first = np.concatenate(([0], np.cumsum(lens * steps)[:-1]))  # each block's chunk offset
    row = np.arange(int(lens.sum()), dtype=np.int64) - np.repeat(np.cumsum(lens) - lens, lens)
    pairs = np.empty((len(row), 2), dtype="<u8")
    pairs[:, 0] = np.concatenate([b.log_time_ns for b in blocks])
    pairs[:, 1] = np.repeat(first, lens) + row * np.repeat(steps, lens)
    out: list[bytes] = []
    where: dict[int, int] = {}
    pos = start
    lo = 0
    i = 0
    while i < len(blocks):
        ch = blocks[i].channel_id
        j = i
        while j < len(blocks) and blocks[j].channel_id == ch:
            j += 1
        hi = lo + int(lens[i:j].sum())
        seg = pairs[lo:hi]
        if j - i > 1 and (np.diff(seg[:, 0].view(np.int64)) < 0).any():
            seg = seg[np.argsort(seg[:, 0], kind="stable")]
        body = seg.tobytes()
        rec = struct.pack("<BQHI", int(Opcode.MESSAGE_INDEX), 2 + 4 + len(body), ch, len(body))
        where[ch] = pos
        pos += len(rec) + len(body)
        out += (rec, body)
        lo, i = hi, j
    return b"".join(out), where


class McapBlockWriter:
    """Writes an MCAP file from :class:`Block` chunks (schemas and channels first)."""

    def __init__(self, fh: BinaryIO, *, library: str, profile: str = "", compression: str = "lz4"):
        self._fh = fh
        self._compression = compression
        self._compress: Any = None
        if compression == "lz4":
            import lz4.frame

            # no lz4 content checksum: it cost a quarter of the compression time (xxhash32 over
            # every byte, ≈ 4.6 ms of a lockstep 1m_diag run, docs/DESIGN.md §6.7); the
            # chunk's own CRC is "not computed" (0) as before, the summary has its CRC
            self._compress = functools.partial(lz4.frame.compress, content_checksum=False)
        elif compression == "zstd":
            import zstandard

            self._compress = zstandard.ZstdCompressor(level=1).compress
        elif compression:
            raise ValueError(f"unknown MCAP compression {compression!r}")
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self._messages = 0
        self._pos = 0
        self._write(MAGIC)
        rb = RecordBuilder()
        Header(profile=profile, library=library).write(rb)
        self._write(rb.end())

    def _write(self, data: bytes | memoryview) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema; returns its id (1, 2, …)."""
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        rb = RecordBuilder()
        s.write(rb)
        self._write(rb.end())
        return s.id

    def add_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        """Register a channel; returns its id (1, 2, …)."""
        c = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(c)
        self._counts[c.id] = 0
        rb = RecordBuilder()
        c.write(rb)
        self._write(rb.end())
        return c.id

    def write_chunk(self, blocks: list[Block]) -> None:
        """One Chunk record (and its MessageIndex records) holding every message of ``blocks``."""
        blocks = [b for b in blocks if len(b)]
        if not blocks:
            return
        # grouped by channel, then size; a stable sort keeps each group's time order
        blocks.sort(key=lambda b: (b.channel_id, b.data.shape[1]))
        total = sum(len(b) * (_MSG_HEADER + b.data.shape[1]) for b in blocks)
        buf = np.empty(total, dtype=np.uint8)  # the chunk's records, written in place
        offset = 0
        for b in blocks:
            n, size = b.data.shape
            step = _MSG_HEADER + size
            rec = buf[offset : offset + n * step].view(_message_dtype(size))
            rec["head"] = np.void(
                struct.pack("<BQH", int(Opcode.MESSAGE), 2 + 4 + 8 + 8 + size, b.channel_id)
            )
            rec["sequence"] = b.sequence
            rec["times"] = b.log_time_ns[:, None]  # publish time = log time
            rec["data"] = b.data
            offset += n * step
            self._counts[b.channel_id] += n
            self._messages += n
        records = memoryview(buf)
        t_min = min(int(b.log_time_ns.min()) for b in blocks)
        t_max = max(int(b.log_time_ns.max()) for b in blocks)
        self._start_ns = t_min if self._start_ns is None else min(self._start_ns, t_min)
        self._end_ns = max(self._end_ns, t_max)
        compressed = self._compress(records) if self._compress is not None else bytes(records)
        # the Chunk record (as mcap.records.Chunk writes it), its data not copied again
        comp = self._compression.encode()
        head = struct.pack(
            f"<QQQI I{len(comp)}sQ",
            t_min,
            t_max,
            len(records),
            0,  # uncompressed_crc 0 = "not computed" (MCAP spec)
            len(comp),
            comp,
            len(compressed),
        )
        chunk_start = self._pos
        self._write(struct.pack("<BQ", int(Opcode.CHUNK), len(head) + len(compressed)) + head)
        self._write(compressed)
        chunk_length = self._pos - chunk_start
        index_bytes, index_offsets_map = _message_indexes(blocks, self._pos)
        self._write(index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_min,
                message_end_time=t_max,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets_map,
                message_index_length=len(index_bytes),
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=len(records),
            )
        )

    def finish(self) -> None:
        """DataEnd, the summary section (schemas, channels, statistics, chunk indexes), Footer."""
        rb = RecordBuilder()
        DataEnd(data_section_crc=0).write(rb)
        self._write(rb.end())
        summary_start = self._pos
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            start = sb.count
            for r in records:
                r.write(sb)
            if sb.count > start:
                offsets.append(SummaryOffset(opcode, summary_start + start, sb.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self._messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=0,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_ns or 0,
            message_end_time=self._end_ns,
            channel_message_counts=dict(self._counts),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        summary_offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack(
                "<BQQQ", int(Opcode.FOOTER), 8 + 8 + 4, summary_start, summary_offset_start
            ),
            crc,
        )
        self._write(summary)
        rb = RecordBuilder()
        Footer(
            summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
        ).write(rb)
        self._write(rb.end())
        self._write(MAGIC)
