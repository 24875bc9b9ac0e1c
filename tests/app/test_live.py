"""``--live`` (app/live.py, docs/DESIGN.md §6.7): a Foxglove WebSocket client during a run.

A client receives the robot's state while the robot runs; a client that never reads
loses messages (counted in summary.json) without holding anybody up; everything a client
may send besides (un)subscribing is refused and changes nothing in the run.
"""

from __future__ import annotations

import base64
import contextlib
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import connect

from ballbot_rt.app import live as live_mod
from ballbot_rt.app.session import SessionOptions, SessionResult, run_session
from ballbot_rt.config import HwConfig
from ballbot_rt.runtime.loop import RunSpec
from ballbot_rt.runtime.telemetry import load_telemetry

from ..runtime.protowire import decode_flat, descriptor

SUB = "foxglove.websocket.v1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(opts: SessionOptions) -> tuple[threading.Thread, list[SessionResult]]:
    out: list[SessionResult] = []
    th = threading.Thread(target=lambda: out.append(run_session(opts)), daemon=True)
    th.start()
    return th, out


def _connect(stack: contextlib.ExitStack, port: int, **kw: Any) -> Any:
    deadline = time.monotonic() + 20.0
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUB], open_timeout=5, **kw)
            return stack.enter_context(ws)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


def _hello(ws: Any) -> dict[str, dict[str, Any]]:
    info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo"
    assert info["capabilities"] == []  # no clientPublish, parameters, services, …
    while True:  # a client that connects before the run's channels exist gets them later
        adv = json.loads(ws.recv(timeout=10))
        assert adv["op"] == "advertise"
        if adv["channels"]:
            return {c["topic"]: c for c in adv["channels"]}


@pytest.mark.slow
def test_a_client_receives_the_state_and_a_stalled_client_is_dropped_and_counted(
    hw: HwConfig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(live_mod, "CLIENT_QUEUE_MESSAGES", 64)
    port = _free_port()
    opts = SessionOptions(
        cfg=hw,
        # lockstep: messages flow 10-20× faster than real time and no deadline can be
        # missed on a loaded test machine (the timing with a stalled client in real time
        # is tools/bench_live.py's, not a test's)
        spec=RunSpec(plan=None, balance_duration_s=20.0, lockstep=True),
        mode="balance",
        sim=True,
        log_dir=tmp_path,
        install_signal_handlers=False,
        live=("127.0.0.1", port),
    )
    th, out = _start(opts)
    stack = contextlib.ExitStack()
    good = _connect(stack, port)
    chans = _hello(good)
    state = chans["/robot/state"]
    assert state["encoding"] == "protobuf" and state["schemaEncoding"] == "protobuf"
    schema = descriptor(base64.b64decode(state["schema"]))[state["schemaName"]]
    good.send(
        json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": state["id"]}]})
    )
    # the stalled client: a tiny receive buffer, subscribed to everything, never reads again
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    sock.connect(("127.0.0.1", port))
    stalled = _connect(stack, port, sock=sock)
    subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(_hello(stalled).values())]
    stalled.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    rows = []
    while len(rows) < 50:
        msg = good.recv(timeout=10)
        if isinstance(msg, str):
            continue
        op, sub, t_ns = struct.unpack_from("<BIQ", msg)
        assert (op, sub) == (1, 7)
        row = decode_flat(msg[13:], schema)
        assert round(row["t"] * 1e9) == t_ns
        rows.append(row)
    th.join(timeout=60)
    stack.close()
    assert out, "the run did not finish"
    res = out[0]
    assert res.exit_code == 0
    t = np.array([r["t"] for r in rows])
    assert (np.diff(t) > 0).all()  # while the robot runs: advancing time, valid states
    assert {int(r["state"]) for r in rows} <= set(range(7))
    live = res.summary["live"]
    assert live["clients"] == 2
    assert live["dropped"] > 0
    assert res.summary["live_dropped"] == live["dropped"]
    assert live["sent"] >= len(rows)


@pytest.mark.slow
def test_client_messages_are_refused_and_change_nothing(hw: HwConfig, tmp_path: Path) -> None:
    spec = RunSpec(plan=None, balance_duration_s=15.0, lockstep=True)
    base = dict(cfg=hw, spec=spec, mode="balance", sim=True, install_signal_handlers=False)
    port = _free_port()
    th, out = _start(SessionOptions(**base, log_dir=tmp_path / "live", live=("127.0.0.1", port)))
    stack = contextlib.ExitStack()
    ws = _connect(stack, port)
    chans = _hello(ws)
    chan = chans["/robot/state"]["id"]
    attempts = [
        {
            "op": "advertise",
            "channels": [{"id": 1, "topic": "/cmd", "encoding": "json", "schemaName": "x"}],
        },
        {"op": "unadvertise", "channelIds": [1]},
        {"op": "setParameters", "parameters": [{"name": "safety.tilt_limit_deg", "value": 90}]},
        {"op": "getParameters", "parameterNames": ["safety.tilt_limit_deg"], "id": "q"},
        {"op": "subscribeParameterUpdates", "parameterNames": []},
        {"op": "subscribeConnectionGraph"},
        {"op": "fetchAsset", "uri": "file:///etc/passwd", "requestId": 1},
        {"op": "serviceCallRequest"},
    ]
    for a in attempts:
        ws.send(json.dumps(a))
    ws.send(b"\x01" + struct.pack("<I", chan) + b'{"current": 30}')  # client message data
    ws.send(b"\x02" + struct.pack("<III", 1, 1, 4) + b"json{}")  # service call request
    ws.send("not json")
    statuses = []
    while len(statuses) < len(attempts) + 3:
        m = json.loads(ws.recv(timeout=10))
        if m["op"] == "advertise":  # the channels once more: connected while they were set
            continue
        assert m["op"] == "status"
        statuses.append(m)
    assert all(s["level"] == 2 and "read-only" in s["message"] for s in statuses)
    th.join(timeout=60)
    stack.close()
    res = out[0]
    assert res.exit_code == 0
    assert res.summary["live"]["refused"] == len(attempts) + 3
    plain = run_session(SessionOptions(**base, log_dir=tmp_path / "plain"))
    a, _ = load_telemetry(res.run_dir / "telemetry.npz")
    b, _ = load_telemetry(plain.run_dir / "telemetry.npz")
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), name
    assert res.summary["config"] == plain.summary["config"]


def test_live_listens_on_localhost_and_refuses_a_port_in_use(tmp_path: Path) -> None:
    from ballbot_rt.errors import UsageError

    server = live_mod.LiveServer("127.0.0.1", 0)
    try:
        assert server.url == f"ws://127.0.0.1:{server.port}"
        with pytest.raises(UsageError, match=r"cannot listen on 127\.0\.0\.1"):
            live_mod.LiveServer("127.0.0.1", server.port)
    finally:
        server.stop()
