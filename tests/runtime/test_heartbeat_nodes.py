"""Every node's heartbeat is watched: losing any one of them FAULTs, naming that node.

The nodes are those of ``can.nodes`` (except the controller itself), so a node added to
the config is covered without touching this file. Only the heartbeat is dropped — the
node's cyclic frames keep coming — so nothing but the heartbeat check can trip.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ballbot_rt.config import HwConfig, load_config
from ballbot_rt.protocol.constants import heartbeat_message
from ballbot_rt.runtime.safety import SafetyMonitor
from ballbot_rt.runtime.states import State

from .conftest import CYCLIC_MESSAGES, REPO, session
from .test_safety import good_frames

T_DROP = 1.0  # s: the robot balances by then
REASON = "heartbeat_timeout"

NODES = tuple(
    n for n in load_config(REPO / "hw_config" / "ballbot.yaml").can.nodes if n != "controller"
)


def _named_nodes(reason: str, nodes: tuple[str, ...]) -> set[str]:
    # "drive_x" must not also count as a mention of a node called "drive"
    words = set(reason.replace(":", " ").replace(",", " ").split())
    return {n for n in nodes if n in words}


def test_the_config_has_the_three_nodes_the_issue_names() -> None:
    assert set(NODES) >= {"imu", "drive_x", "drive_y"}


@pytest.mark.parametrize("node", NODES)
def test_heartbeat_loss_of_each_node_faults_naming_it(
    hw: HwConfig, tmp_path: Path, node: str
) -> None:
    drop = f"drop@{T_DROP:g}:node={node},msg={heartbeat_message(node)}"
    res = session(hw, tmp_path, faults=(drop,), balance_duration_s=2.5)
    s = res.summary
    assert res.exit_code == 3 and s["final_state"] == "FAULT", s["fault"]
    reason = s["fault"]["reason"]
    assert reason.split(":", 1)[0] == REASON, reason
    assert _named_nodes(reason, NODES) == {node}, reason
    # detected one timeout after the last heartbeat heard before T_DROP, not earlier
    timeout_s = hw.safety.heartbeat_timeout_s
    hb_period_s = hw.can.heartbeat_period_s
    t_fault = s["fault"]["t_s"]
    assert (
        T_DROP + timeout_s - hb_period_s <= t_fault <= T_DROP + timeout_s + 2 * hw.control.period_s
    )


@pytest.mark.parametrize("node", NODES)
def test_monitor_watches_every_node_of_its_list(hw: HwConfig, node: str) -> None:
    """The monitor alone: one node's heartbeat ages past the limit, the others stay fresh."""
    nodes = tuple(n for n in hw.can.nodes if n != "controller")
    mon = SafetyMonitor(hw, CYCLIC_MESSAGES, nodes)
    f = good_frames()
    f.heartbeat_t = [0.0] * len(nodes)
    j = nodes.index(node)
    period_s = hw.control.period_s
    limit_s = hw.safety.heartbeat_timeout_s
    n_ok = int(limit_s / period_s)  # cycles up to the limit: still fine
    for k in range(1, n_ok + 1):
        t = k * period_s
        for i in range(len(nodes)):
            if i != j:
                f.heartbeat_t[i] = t
        assert mon.check(t, State.BALANCE, f, overrun=False, tracking_error_m=0.0) is None, k
    reason = None
    for k in range(n_ok + 1, n_ok + 3):
        t = k * period_s
        for i in range(len(nodes)):
            if i != j:
                f.heartbeat_t[i] = t
        reason = mon.check(t, State.BALANCE, f, overrun=False, tracking_error_m=0.0)
        if reason is not None:
            break
    assert reason is not None and reason.split(":", 1)[0] == REASON, reason
    assert _named_nodes(reason, nodes) == {node}, reason
