"""``ballbot-rt check``: listen to the bus and say which nodes are there and how healthy.

Passive by default (a controller may be running): every frame is counted by id, decoded
when the DBC knows it, CRC-checked, its E2E sender compared with ``can.nodes`` and its
alive counter run through a profile-1 :class:`E2EReceiver` per (message, sender). Nodes
are *present* when their heartbeat is heard. With ``send_sync`` the check sends SYNC at
the control rate (no drive commands: the drives stay disabled) so the IMU and drives
answer with their cyclic frames, which are then also checked against the SYNC counter.

With ``sim`` the built-in simulator runs in real time on an in-process virtual bus, so
the check can be demonstrated without hardware.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

from ..config import HwConfig
from ..protocol.bus import open_bus
from ..protocol.codec import Codec
from ..protocol.constants import NodeState
from ..protocol.e2e import ACCEPTED, E2EReceiver, E2EStatus
from ..protocol.profiles import adapter_for
from ..protocol.profiles import cia402 as _cia402
from ..protocol.profiles import odrive as _odrive
from ..protocol.schedule import CONTROLLER, counter_delta, cycle_counter


def check_bus(
    cfg: HwConfig,
    *,
    duration_s: float,
    sim: bool = False,
    send_sync: bool = False,
    interface: str | None = None,
    channel: str | None = None,
) -> dict[str, Any]:
    """Listen to the bus ``duration_s`` [s]: node and message rates [Hz], E2E errors, verdict."""
    codec = Codec.from_config(cfg)
    if sim:
        interface, channel = "virtual", f"ballbot-check-{id(cfg)}-{time.monotonic_ns()}"
    bus = open_bus(cfg.can, interface=interface, channel=channel)
    closers: list[Any] = [bus]
    stop = threading.Event()
    threads: list[threading.Thread] = []
    id_to_node = {v: k for k, v in cfg.can.nodes.items()}
    per_msg: dict[str, dict[str, Any]] = {}
    rx: dict[tuple[str, int], E2EReceiver] = {}
    hb_state: dict[str, int] = {}
    hb_count: dict[str, int] = {}
    unknown: dict[int, int] = {}
    sync_counter = -1
    # A drive profile's boards (docs/DESIGN.md §9): their heartbeats by CAN id
    prof = adapter_for(cfg)
    od_hb: dict[int, int] = {}  # heartbeat id → axis index
    od_hb_n: dict[int, int] = {}
    od_last: dict[int, tuple[int, int]] = {}  # axis → (error, state)
    if isinstance(prof, _odrive.ODriveAdapter):
        for i, a in enumerate(prof.axes):
            od_hb[_odrive.frame_id(a.node_id, _odrive.Cmd.HEARTBEAT)] = i
    co_ids: dict[int, tuple[str, int]] = {}  # CiA 402: heartbeat / EMCY id → (kind, axis)
    co_last: dict[tuple[str, int], int] = {}
    co_n: dict[int, int] = {}
    if isinstance(prof, _cia402.Cia402Adapter):
        for i, lk in enumerate(prof.links):
            co_ids[lk.ids.heartbeat] = ("hb", i)
            co_ids[lk.ids.emcy] = ("emcy", i)
    drives: dict[str, Any] = {}
    try:
        if sim:
            from ..sim.nodes import SimulatedRobot

            rbus = open_bus(cfg.can, interface="virtual", channel=channel)
            closers.append(rbus)
            robot = SimulatedRobot(rbus, cfg, lockstep=False, codec=codec)
            t = threading.Thread(target=robot.run, args=(stop,), daemon=True)
            t.start()
            threads.append(t)
        co_setup: tuple[dict[str, Any], dict[str, str]] = ({}, {})
        if isinstance(prof, _cia402.Cia402Adapter):  # configure first: then they heartbeat
            co_setup = _cia402_setup(prof, bus)
        sched = codec.schedule
        sync = codec[sched.sync]
        me = cfg.can.nodes[CONTROLLER]
        period_ns = round(1e9 / cfg.control.rate_hz)
        t0 = time.monotonic_ns()
        end = t0 + int(duration_s * 1e9)
        next_sync = t0
        k = 0
        while True:
            now = time.monotonic_ns()
            if now >= end:
                break
            if send_sync and now >= next_sync:
                sync_counter = cycle_counter(k)
                own_sync = prof.sync_frame(sync_counter) if prof is not None else None
                bus.send(own_sync if own_sync is not None else sync.message(sync.encode(k, me)))
                k += 1
                next_sync += period_ns
                if next_sync <= now:  # fell behind: skip whole periods
                    next_sync += ((now - next_sync) // period_ns + 1) * period_ns
            wait_ns = min(end, next_sync) - now if send_sync else end - now
            msg = bus.recv(max(0.0, wait_ns * 1e-9))
            if msg is None:
                continue
            if msg.arbitration_id in od_hb and len(msg.data) == 8 and not msg.is_remote_frame:
                i = od_hb[msg.arbitration_id]
                err, state, _p, _d = prof.codec.decode("Heartbeat", msg.data)  # type: ignore[union-attr]
                od_hb_n[i] = od_hb_n.get(i, 0) + 1
                od_last[i] = (err, state)
                continue
            co = co_ids.get(msg.arbitration_id)
            if co is not None and msg.data and not msg.is_remote_frame:
                if co[0] == "hb":
                    co_n[co[1]] = co_n.get(co[1], 0) + 1
                    co_last[co] = msg.data[0]
                elif len(msg.data) == 8:
                    co_last[co] = _cia402_emcy_code(msg.data)
                continue
            mc = codec.by_id.get(msg.arbitration_id)
            if mc is None or msg.is_extended_id:
                unknown[msg.arbitration_id] = unknown.get(msg.arbitration_id, 0) + 1
                continue
            st = per_msg.setdefault(
                mc.name,
                {"frames": 0, "crc_errors": 0, "wrong_sender": 0, "counter_errors": 0,
                 "stale": 0, "late": 0, "senders": {}},
            )  # fmt: skip
            st["frames"] += 1
            try:
                values = mc.decode(msg.data)
            except Exception:
                st["crc_errors"] += 1
                continue
            crc_ok, counter, sender = values[0], values[1], values[2]
            if not crc_ok and mc.implicit_sender:  # sender in the CRC (docs/DESIGN.md §4.5)
                who = mc.sender_of(msg.data, sorted(set(cfg.can.nodes.values())))
                if who is not None:
                    crc_ok, sender = True, who
            if not crc_ok:
                st["crc_errors"] += 1
                continue
            node = id_to_node.get(sender, f"unknown({sender})")
            st["senders"][node] = st["senders"].get(node, 0) + 1
            expected_node = sched.senders.get(mc.name)
            expected = None if expected_node is None else cfg.can.nodes.get(expected_node)
            if expected is not None and sender != expected:
                st["wrong_sender"] += 1
                continue
            key = (mc.name, sender)
            r = rx.setdefault(key, E2EReceiver(sender, cfg.can.max_delta_counter))
            status = r.check(True, counter, sender)
            if status not in ACCEPTED:
                st["counter_errors" if status is E2EStatus.WRONG_SEQUENCE else "stale"] += 1
            # A cyclic answer echoes our SYNC: one answering an older SYNC is late (a timing
            # observation — this checker is not real-time — not an E2E error).
            if (
                send_sync
                and mc.name in sched.answers
                and sync_counter >= 0
                and counter_delta(sync_counter, counter) not in (0, 1)
            ):
                st["late"] += 1
            if mc.name == sched.heartbeats.get(node):
                hb_state[node] = values[3]
                hb_count[node] = hb_count.get(node, 0) + 1
        if isinstance(prof, _odrive.ODriveAdapter):
            drives = _odrive_report(prof, cfg, bus, od_hb_n, od_last, duration_s)
        elif isinstance(prof, _cia402.Cia402Adapter):
            drives = _cia402_report(prof, co_setup, co_n, co_last, duration_s)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2.0)
        for b in closers:
            with contextlib.suppress(Exception):
                b.shutdown()
    elapsed = max(duration_s, 1e-9)
    nodes = {}
    for name, d in drives.items():  # the drive nodes are the profile's boards
        hb_count[name] = d["heartbeats"]
        if d["profile"] == "cia402":  # configured, not started: pre-operational is right
            hb_state[name] = int(NodeState.FAULT if d["error"] else NodeState.PRE_OPERATIONAL)
        else:
            hb_state[name] = int(NodeState.FAULT if d["error"] else NodeState.OPERATIONAL)
    for name, node_id in cfg.can.nodes.items():
        n_hb = hb_count.get(name, 0)
        frames = sum(s["senders"].get(name, 0) for s in per_msg.values())
        state = hb_state.get(name)
        nodes[name] = {
            "id": node_id,
            "present": n_hb > 0,
            "heartbeat_hz": n_hb / elapsed,
            "frames_per_s": frames / elapsed,
            "state": NodeState(state).name if state in NodeState._value2member_map_ else state,
        }
    messages = {
        name: {**s, "rate_hz": s["frames"] / elapsed} for name, s in sorted(per_msg.items())
    }
    e2e_errors = sum(
        s["crc_errors"] + s["wrong_sender"] + s["counter_errors"] + s["stale"]
        for s in per_msg.values()
    )
    # The controller's node is expected absent during a check (we are not running one).
    others = [n for n in nodes if n != CONTROLLER]
    ok = all(nodes[n]["present"] for n in others) and e2e_errors == 0
    faulted = [n for n in others if nodes[n]["state"] == "FAULT"]
    refused = [f"{n}: {p}" for n, d in drives.items() for p in d["problems"]]
    return {
        "profile": cfg.drives.profile,
        "drives": drives,
        "arming_refused": refused,
        "interface": interface or cfg.can.interface,
        "channel": channel or cfg.can.channel,
        "duration_s": duration_s,
        "sync_sent": send_sync,
        "nodes": nodes,
        "messages": messages,
        "unknown_ids": {f"0x{k:03X}": v for k, v in sorted(unknown.items())},
        "e2e_errors": e2e_errors,
        "nodes_in_fault": faulted,
        "ok": ok and not faulted and not refused,
    }


def _odrive_report(
    prof: _odrive.ODriveAdapter,
    cfg: HwConfig,
    bus: Any,
    hb_n: dict[int, int],
    last: dict[int, tuple[int, int]],
    duration_s: float,
) -> dict[str, Any]:
    """Each ODrive axis: state and errors (heartbeat, Get_Error) and its watchdog settings
    (endpoint reads); ``problems`` lists what refuses arming (docs/DESIGN.md §9.3)."""

    def send(m: Any) -> None:
        bus.send(m)

    out: dict[str, Any] = {}
    report = prof.bring_up_read_only(send, bus.recv)
    for i, a in enumerate(prof.axes):
        name = f"drive_{a.name}"
        err, state = last.get(i, (0, -1))
        data = prof.request(send, bus.recv, i, _odrive.Cmd.GET_ERROR, timeout_s=0.2)
        active = disarm = None
        if data is not None and len(data) == 8:
            active, disarm = prof.codec.decode("Get_Error", data)
        wd = report[name]
        entry = {
            "profile": "odrive",
            "firmware": cfg.drives.odrive.firmware,
            "node_id": a.node_id,
            "heartbeats": hb_n.get(i, 0),
            "heartbeat_hz": hb_n.get(i, 0) / max(duration_s, 1e-9),
            "state": _odrive.AxisState(state).name
            if state in _odrive.AxisState._value2member_map_
            else (None if state < 0 else state),
            "error": err,
            "error_names": _odrive.error_names(err),
            "active_errors": active,
            "disarm_reason": disarm,
            "watchdog_enabled": wd["watchdog_enabled"],
            "watchdog_timeout_s": wd["watchdog_timeout_s"],
        }
        problems = [p.split(": ", 1)[1] for p in _odrive.watchdog_problems({name: wd}, cfg)]
        if not entry["heartbeats"]:
            problems.append("no heartbeat")
        if err:
            problems.append(f"axis error {entry['error_names']}")
        entry["problems"] = problems
        out[name] = entry
    return out


def _cia402_emcy_code(data: bytes | bytearray) -> int:
    """The error code of an EMCY frame (protocol.cia402.decode_emcy)."""
    from ..protocol.cia402 import decode_emcy

    return decode_emcy(data)[0]


def _cia402_setup(prof: _cia402.Cia402Adapter, bus: Any) -> tuple[dict[str, Any], dict[str, str]]:
    """The run's SDO configuration written and read back, drive by drive (nothing is
    started or enabled: NMT stays pre-operational); a refused write is reported."""
    return prof.configure_each(bus.send, bus.recv)


def _cia402_report(
    prof: _cia402.Cia402Adapter,
    setup: tuple[dict[str, Any], dict[str, str]],
    hb_n: dict[int, int],
    last: dict[tuple[str, int], int],
    duration_s: float,
) -> dict[str, Any]:
    """Each CiA 402 drive: its state, error code and heartbeat consumer as read back after
    the configuration; ``problems`` lists what refuses arming (docs/DESIGN.md §9.2)."""
    from ..protocol import cia402 as co

    out: dict[str, Any] = {}
    report, setup_errors = setup
    for i, a in enumerate(prof.axes):
        name = f"drive_{a.name}"
        sv = report.get(name)
        entry: dict[str, Any] = {
            "profile": "cia402",
            "firmware": prof.firmware,
            "node_id": a.node_id,
            "heartbeats": hb_n.get(i, 0),
            "heartbeat_hz": hb_n.get(i, 0) / max(duration_s, 1e-9),
            "nmt_state": last.get(("hb", i)),
            "state": None,
            "error": 0,
            "error_names": "none",
            "watchdog_enabled": None,
            "watchdog_timeout_s": None,
            "problems": [],
        }
        if sv is not None:
            sw = sv["statusword"]
            st = co.decode_power_state(sw)
            entry.update(
                statusword=sw,
                state=st.name if st is not None else f"0x{sw:04X}",
                error=sv["error_code"],
                error_names=co.emcy_description(sv["error_code"]) if sv["error_code"] else "none",
                consumer_node_id=sv["consumer_node_id"],
                consumer_ms=sv["consumer_ms"],
                producer_ms=sv["producer_ms"],
                abort_connection=sv["abort_connection"],
                watchdog_enabled=1 if sv["consumer_ms"] else 0,
                watchdog_timeout_s=sv["consumer_ms"] / 1000.0,
            )
            entry["problems"] = list(sv["problems"])
        else:
            entry["problems"].append("supervision not read back")
        if name in setup_errors:
            entry["problems"].append(setup_errors[name])
        if not entry["heartbeats"] and sv is not None and sv["producer_ms"] == 0:
            entry["problems"].append("no heartbeat")
        out[name] = entry
    return out


def format_check(r: dict[str, Any]) -> str:
    """check_bus's report as a text table (rates in Hz) ending in an OK / NOT OK verdict."""
    lines = [
        f"{r['interface']} {r['channel']}: listened {r['duration_s']:g} s"
        + (" (sending SYNC)" if r["sync_sent"] else ""),
        f"  {'node':<11} {'id':>2}  {'present':<7} {'heartbeat':>9}  {'frames/s':>8}  state",
    ]
    for name, n in r["nodes"].items():
        lines.append(
            f"  {name:<11} {n['id']:>2}  {'yes' if n['present'] else 'NO':<7} "
            f"{n['heartbeat_hz']:7.1f} Hz  {n['frames_per_s']:8.1f}  {n['state'] or '—'}"
        )
    lines.append(f"  {'message':<20} {'rate':>9}  crc  sender  counter  stale  late")
    for name, m in r["messages"].items():
        lines.append(
            f"  {name:<20} {m['rate_hz']:7.1f} Hz {m['crc_errors']:4d} {m['wrong_sender']:7d} "
            f"{m['counter_errors']:8d} {m['stale']:6d} {m['late']:5d}"
        )
    if r["unknown_ids"]:
        lines.append(
            "  unknown ids: " + ", ".join(f"{k} ×{v}" for k, v in r["unknown_ids"].items())
        )
    if r.get("drives"):
        lines.append(
            f"  {'drive':<9} {'profile':<7} {'node':>4}  {'state':<20} {'errors':<24} watchdog"
        )
        for name, d in r["drives"].items():
            wd = d["watchdog_enabled"]
            wd_text = (
                "not read back"
                if wd is None or d["watchdog_timeout_s"] is None
                else (f"on, {d['watchdog_timeout_s']:g} s" if wd == 1 else "OFF")
            )
            if d["profile"] == "cia402" and wd is not None:  # heartbeat consumer 0x1016:01
                wd_text = (
                    f"consumer 0x{d['consumer_node_id']:02X} {d['consumer_ms']} ms, "
                    f"producer {d['producer_ms']} ms, 0x6007={d['abort_connection']}"
                    if wd == 1
                    else "heartbeat consumer OFF"
                )
            lines.append(
                f"  {name:<9} {d['profile']:<7} {d['node_id']:>4}  {d['state'] or '—'!s:<20} "
                f"{d['error_names']:<24} {wd_text}"
            )
    verdict = "OK" if r["ok"] else "NOT OK"
    why = []
    missing = [n for n, v in r["nodes"].items() if n != CONTROLLER and not v["present"]]
    if missing:
        why.append("missing: " + ", ".join(missing))
    if r["e2e_errors"]:
        why.append(f"{r['e2e_errors']} E2E errors")
    if r["nodes_in_fault"]:
        why.append("in fault: " + ", ".join(r["nodes_in_fault"]))
    if r.get("arming_refused"):
        why.append("arming refused: " + "; ".join(r["arming_refused"]))
    lines.append(f"  {verdict}" + (f" ({'; '.join(why)})" if why else ""))
    return "\n".join(lines)
