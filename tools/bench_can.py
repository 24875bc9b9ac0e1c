#!/usr/bin/env python3
"""CAN benchmarks (timing lives here, never in tests).

    .venv/bin/python tools/bench_can.py                 # every section
    .venv/bin/python tools/bench_can.py codec           # µs per encode/decode, codec vs cantools
    .venv/bin/python tools/bench_can.py codec-variants  # why the codec packs one int (vs struct)
    .venv/bin/python tools/bench_can.py codec-gen       # exec'd vs the generated module (mypyc)

Sections are the functions registered in ``SECTIONS`` (name → function(args)); the
simulator's sections (simulator µs per control period, lockstep cycles/s over the virtual
bus) are added the same way: ``SECTIONS["sim"] = bench_sim``. Each prints its own table.
"""

from __future__ import annotations

import argparse
import platform
import struct
import sys
import timeit
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.protocol import crc as crc_mod
from ballbot_rt.protocol.codec import Codec, MessageCodec


def _best_us(stmt: str, env: dict, repeat: int, run_s: float) -> float:
    """Best-of-``repeat`` µs per call over short runs of ``run_s`` each.

    The minimum of many short runs is the least disturbed estimate on a shared machine
    (other processes only ever add time).
    """
    timer = timeit.Timer(stmt, globals=env)
    per_call_s = timer.timeit(number=200) / 200
    number = max(100, int(run_s / max(per_call_s, 1e-9)))
    return min(timer.repeat(repeat=repeat, number=number)) / number * 1e6


def _heading(header: str) -> None:
    """A table's column names, underlined."""
    print(header)
    print("-" * len(header))


def _sample_values(mc: MessageCodec) -> list[float | int]:
    """Representative non-trivial values (a third of the way up each signal's range)."""
    out: list[float | int] = []
    for s in mc.signals:
        v = s.minimum + (s.maximum - s.minimum) / 3.0
        out.append(round(v) if s.is_integer else v)
    return out


def bench_codec(args: argparse.Namespace) -> None:
    cfg: HwConfig = args.cfg
    codec = Codec.from_config(cfg)
    db = codec.database
    print("\n## codec: µs per call (best of", args.repeat, "runs), generated codec vs cantools")
    print("   cantools encode: encode_message(name, dict) incl. its range checks, *no* CRC;")
    print("   cantools decode: decode_message(id, data, decode_choices=False)\n")
    _heading(
        f"{'message':22s} {'dlc':>3s} {'encode':>8s} {'cantools':>9s} {'ratio':>6s}"
        f" {'decode':>8s} {'cantools':>9s} {'ratio':>6s}"
    )
    totals: dict[str, tuple[float, float]] = {}
    for mc in codec:
        values = _sample_values(mc)
        data = mc.encode(5, 2, *values)
        names = [f"v{i}" for i in range(len(values))]
        env = {
            "enc": mc.encode,
            "dec": mc.decode,
            "data": data,
            **dict(zip(names, values, strict=True)),
        }
        sig = {
            "CRC": data[0],
            "Counter": 5,
            **({} if mc.implicit_sender else {"Sender": 2}),  # implicit: in the CRC (§4.5)
            **dict(zip(mc.signal_names, values, strict=True)),
        }
        env |= {"db": db, "name": mc.name, "sig": sig, "fid": mc.frame_id}
        call = ", ".join(("5", "2", *names))
        enc_us = _best_us(f"enc({call})", env, args.repeat, args.run_time)
        dec_call = "dec(data, 2)" if mc.implicit_sender else "dec(data)"
        dec_us = _best_us(dec_call, env, args.repeat, args.run_time)
        ct_enc = _best_us("db.encode_message(name, sig)", env, args.repeat, args.run_time)
        ct_dec = _best_us(
            "db.decode_message(fid, data, decode_choices=False)", env, args.repeat, args.run_time
        )
        totals[mc.name] = (enc_us, dec_us)
        print(
            f"{mc.name:22s} {mc.dlc:3d} {enc_us:8.3f} {ct_enc:9.2f} {ct_enc / enc_us:5.0f}x"
            f" {dec_us:8.3f} {ct_dec:9.2f} {ct_dec / dec_us:5.0f}x"
        )
    controller, plant = _per_cycle(codec, totals)
    period_us = 1e6 / cfg.control.rate_hz
    print(
        f"\nper control cycle: controller codec work {controller:.2f} µs"
        f" (SYNC + the commands encoded, 4 sensor frames decoded), simulator side {plant:.2f} µs;"
        f" period {period_us:.0f} µs at {cfg.control.rate_hz:g} Hz"
    )
    sched = codec.schedule
    bl = sched.bus_load(
        codec, cfg.control.rate_hz, cfg.can.bitrate, len(cfg.can.nodes), cfg.can.heartbeat_period_s
    )
    load, nominal = bl["load_percent_worst"] / 100, bl["load_percent"] / 100
    print(
        f"bus load at {cfg.control.rate_hz:g} Hz, {cfg.can.bitrate / 1e6:g} Mbit/s:"
        f" {100 * nominal:.1f} % unstuffed, {100 * load:.1f} % worst-case stuffed"
    )


def _per_cycle(codec: Codec, totals: dict[str, tuple[float, float]]) -> tuple[float, float]:
    """µs of codec work per control cycle: (controller side, simulator side), from
    ``totals`` (message → (encode µs, decode µs)) and the DBC's cycle schedule."""
    sched = codec.schedule
    controller = (
        totals[sched.sync][0]
        + sum(totals[n][1] for n in sched.answers)
        + sum(totals[n][0] for n in sched.commands)
    )
    plant = (
        totals[sched.sync][1]
        + sum(totals[n][0] for n in sched.answers)
        + sum(totals[n][1] for n in sched.commands)
    )
    return controller, plant


def bench_codec_gen(args: argparse.Namespace) -> None:
    """The same generated classes exec'd (interpreted) vs imported from _codec_gen.

    Compiled as built by ``pip install -e .`` (setup.py's ``COMPILED``, docs/DESIGN.md §5.8);
    ``BALLBOT_RT_PURE=1`` for the interpreted module.
    """
    from ballbot_rt.protocol import _codec_gen

    gen = Codec.from_config(args.cfg)
    ref = Codec.from_dbc(args.cfg.dbc_path, args.cfg.can.ids, args.cfg.can.nodes, generated=False)
    where = Path(_codec_gen.__file__).name
    kind = "compiled (mypyc)" if where.endswith((".so", ".pyd")) else "interpreted"
    print(f"\n## codec-gen: µs per call (best of {args.repeat} runs), exec'd vs {where}, {kind}")
    print(f"   generated module in use: {gen.generated}\n")
    _heading(
        f"{'message':22s} {'encode':>8s} {'gen':>8s} {'ratio':>6s}"
        f" {'decode':>8s} {'gen':>8s} {'ratio':>6s}"
    )
    tot_ref: dict[str, tuple[float, float]] = {}
    tot_gen: dict[str, tuple[float, float]] = {}
    for mc in gen:
        values = _sample_values(mc)
        names = [f"v{i}" for i in range(len(values))]
        call = ", ".join(("5", "2", *names))
        out = []
        for c, totals in ((ref, tot_ref), (gen, tot_gen)):
            m = c[mc.name]
            data = bytearray(m.encode(5, 2, *values))  # python-can's Message.data type
            env = {"enc": m.encode, "dec": m.decode, "data": data}
            env |= dict(zip(names, values, strict=True))
            enc_us = _best_us(f"enc({call})", env, args.repeat, args.run_time)
            unbound = m.implicit_sender and m.sender_id is None  # (a node not configured)
            dec_us = _best_us(
                "dec(data, 2)" if unbound else "dec(data)", env, args.repeat, args.run_time
            )
            totals[mc.name] = (enc_us, dec_us)
            out.append((enc_us, dec_us))
        (re_, rd), (ge, gd) = out
        print(
            f"{mc.name:22s} {re_:8.3f} {ge:8.3f} {re_ / ge:5.1f}x"
            f" {rd:8.3f} {gd:8.3f} {rd / gd:5.1f}x"
        )
    (rc, rp), (gc, gp) = _per_cycle(ref, tot_ref), _per_cycle(gen, tot_gen)
    print(
        f"\nper control cycle: controller codec work {rc:.2f} → {gc:.2f} µs,"
        f" simulator side {rp:.2f} → {gp:.2f} µs (exec'd → generated)"
    )


def bench_codec_variants(args: argparse.Namespace) -> None:  # protocol-fact-ok: see below
    """IMU_ANGLES decoded three ways: the design choice behind codec.py, measured.

    The two hand-written decoders re-code the frame's bit layout on purpose (they are the
    alternatives measured against the generated codec) and are asserted equal to it.
    """
    codec = Codec.from_config(args.cfg)
    mc = codec[codec.schedule.answers[0]]
    data = mc.encode(5, 2, 1.234, -2.5, 45.0, 1)
    T, TX, start = crc_mod.TABLE, crc_mod.TABLE_XOROUT, mc.crc_start
    s_q = struct.Struct("<Q")  # one 64-bit word over the zero-padded frame
    pad = b"\0" * (8 - mc.dlc)
    from_bytes = int.from_bytes
    yaw_scale = mc.signals[2].scale

    # hand-written equivalents, inlined like the generated code (no helper calls)
    def dec_int(d: bytes) -> tuple:
        if len(d) != 8:
            raise ValueError
        v = from_bytes(d, "little")
        c = T[start ^ d[1]]
        c = T[c ^ d[2]]
        c = T[c ^ d[3]]
        c = T[c ^ d[4]]
        c = T[c ^ d[5]]
        c = T[c ^ d[6]]
        c = TX[c ^ d[7]]
        return (
            c == (v & 255),
            (v >> 8) & 15,
            (v >> 12) & 15,
            ((((v >> 16) & 65535) ^ 32768) - 32768) * 0.001,
            ((((v >> 32) & 65535) ^ 32768) - 32768) * 0.001,
            ((((v >> 48) & 32767) ^ 16384) - 16384) * yaw_scale,
            (v >> 63) & 1,
        )

    def dec_q(d: bytes) -> tuple:
        if len(d) != 8:
            raise ValueError
        (v,) = s_q.unpack(d + pad)
        c = T[start ^ d[1]]
        c = T[c ^ d[2]]
        c = T[c ^ d[3]]
        c = T[c ^ d[4]]
        c = T[c ^ d[5]]
        c = T[c ^ d[6]]
        c = TX[c ^ d[7]]
        return (
            c == (v & 255),
            (v >> 8) & 15,
            (v >> 12) & 15,
            ((((v >> 16) & 65535) ^ 32768) - 32768) * 0.001,
            ((((v >> 32) & 65535) ^ 32768) - 32768) * 0.001,
            ((((v >> 48) & 32767) ^ 16384) - 16384) * yaw_scale,
            (v >> 63) & 1,
        )

    assert dec_int(data) == dec_q(data) == mc.decode(data)
    env = {"a": mc.decode, "b": dec_int, "c": dec_q, "data": data}
    print("\n## codec variants: IMU_ANGLES decode, µs per call (same result, same CRC)\n")
    for label, stmt in (
        (f"struct fields {mc.source.splitlines()[0][9:]} (codec.py, generated)", "a(data)"),
        ("int.from_bytes + shifts/masks (hand-written)", "b(data)"),
        ("struct '<Q' over zero-padded frame (hand-written)", "c(data)"),
    ):
        print(f"{label:52s} {_best_us(stmt, env, args.repeat, args.run_time):7.3f}")


# name → function(args). Other benchmark sections register here (see the module docstring).
SECTIONS: dict[str, Callable[[argparse.Namespace], None]] = {
    "codec": bench_codec,
    "codec-variants": bench_codec_variants,
    "codec-gen": bench_codec_gen,
}

# The simulator's sections (tools/bench_sim.py): sim (µs per control period), bus
# (python-can virtual bus µs per frame), lockstep (cycles/s with a minimal controller).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_sim import SIM_SECTIONS  # noqa: E402

SECTIONS.update(SIM_SECTIONS)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sections", nargs="*", help=f"any of: {', '.join(SECTIONS)} (default all)")
    parser.add_argument("--config", default=None, help="hw_config YAML (default: ballbot.yaml)")
    parser.add_argument("--repeat", type=int, default=200, help="timing runs, best is reported")
    parser.add_argument("--run-time", type=float, default=0.001, help="seconds per timing run")
    args = parser.parse_args(argv)
    unknown = [s for s in args.sections if s not in SECTIONS]
    if unknown:
        parser.error(f"unknown section {unknown[0]!r} (choose from {', '.join(SECTIONS)})")
    args.cfg = load_config(args.config)
    print(f"python {platform.python_version()} on {platform.machine()}, {platform.platform()}")
    for name in args.sections or list(SECTIONS):
        SECTIONS[name](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
