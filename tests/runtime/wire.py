"""What a run put on the wire, cycle by cycle: ``can.log`` decoded with cantools and the DBC.

Independent of the project's codec on purpose (a codec bug must not hide a wire bug). The
log is cut into cycles at the controller's SYNC frames: cycle k is everything logged from
the k-th SYNC up to the next one, so its commands and ESTOPs are those the loop sent in
cycle k (the logger's bus handle sees the frames in the order they were sent).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import cantools

from ballbot_rt.config import HwConfig
from ballbot_rt.protocol.codec import Codec


@dataclass
class WireFrame:
    name: str
    signals: dict[str, Any]


@dataclass
class WireCycle:
    sync_counter: int
    frames: list[WireFrame] = field(default_factory=list)

    def named(self, name: str, sender: int | None = None) -> list[dict[str, Any]]:
        """Decoded signals of this cycle's ``name`` frames (from ``sender`` if given)."""
        return [
            f.signals
            for f in self.frames
            if f.name == name and (sender is None or f.signals["Sender"] == sender)
        ]


def wire_cycles(cfg: HwConfig, run_dir: Path) -> list[WireCycle]:
    """``run_dir/can.log`` cut into cycles at the controller's SYNC frames."""
    db = cantools.database.load_file(str(cfg.dbc_path))
    codec = Codec.from_config(cfg)
    controller = cfg.can.nodes["controller"]
    cycles: list[WireCycle] = []
    with can.CanutilsLogReader(run_dir / "can.log") as reader:
        for msg in reader:
            try:
                m = db.get_message_by_frame_id(msg.arbitration_id)
            except KeyError:
                continue  # junk ids (flood faults)
            try:
                sig = m.decode(bytes(msg.data), decode_choices=False)
            except Exception:
                continue  # a frame the simulator corrupted on purpose
            if "Sender" not in sig:  # implicit sender (docs/DESIGN.md §4.5): in the CRC
                sig["Sender"] = codec[m.name].sender_of(bytes(msg.data), range(16))
            if m.name == "SYNC" and sig["Sender"] == controller:
                cycles.append(WireCycle(int(sig["Counter"])))
            elif cycles:
                cycles[-1].frames.append(WireFrame(m.name, sig))
    return cycles
