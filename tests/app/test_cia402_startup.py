"""CiA 402 start-up end to end: two drives configured over SDO, started, enabled by PDO.

And the CLI mapping of a refused configuration: one ``error:`` line, exit 3, nothing armed.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from ballbot_rt.cli.common import run_main
from ballbot_rt.protocol import cia402 as c

from ..cia402_support import Rig

X, Y = c.DEFAULT_DRIVE_NODE_IDS


@pytest.fixture
def rig(virtual_channel: str) -> Iterator[Rig]:
    r = Rig(virtual_channel)
    yield r
    r.close()


def test_start_up_then_first_torque(rig: Rig) -> None:
    rig.configure()
    assert [d.nmt_state for d in rig.drives] == [c.NmtState.OPERATIONAL] * 2
    rig.heartbeat()
    rig.enable()
    ans = rig.cycle(c.Command.ENABLE_OPERATION, 250)
    assert all(c.check_status(a[0]) is None for a in ans.values())
    assert rig.port.torque_nm == {0: pytest.approx(0.25 * 0.8 * 4), 1: pytest.approx(0.8)}
    # The safe command of a FAULT: quick stop, torque off in the same cycle.
    ans = rig.cycle(c.Command.QUICK_STOP, 250)
    assert rig.port.torque_nm == {0: 0.0, 1: 0.0}
    assert all(c.check_status(a[0]) is not None for a in ans.values())


def test_cli_exit_3_one_line_nothing_armed(rig: Rig, capsys: pytest.CaptureFixture[str]) -> None:
    rig.drives[0].reject_write(0x6060, 0x06090030)

    def handler(_argv: object) -> int:
        rig.configure()
        return 0

    assert run_main(handler, []) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: drive x (CiA 402 node 0x21): SDO write 0x6060:00 (modes of operation: CST) "
        "= 10 rejected: abort code 0x06090030 (Value range of parameter exceeded) "
        "— nothing armed"
    ]
    assert all(d.state is c.PowerState.SWITCH_ON_DISABLED for d in rig.drives)
    assert rig.port.torque_nm == {}  # no torque was ever set
