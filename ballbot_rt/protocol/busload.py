"""CAN bus load of the cyclic schedule (docs/DESIGN.md §4.5): the one home of the formula.

Every per-cycle frame is sent once per control period, each node's heartbeat once per
``heartbeat_period_s``; event frames (ESTOP) are not counted. Frame lengths: :func:`frame_bits` (classic CAN, 11-bit ids, interframe space included;
worst case: every stuff bit the CRC-protected part can hold). The frame-by-frame table of
a schedule is :meth:`~ballbot_rt.protocol.schedule.Schedule.bus_load`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from .constants import MAX_DLC


def frame_bits(dlc: int, *, stuffed: bool = True) -> int:
    """Bits on the wire of a classic CAN data frame, 11-bit id (docs/DESIGN.md §4).

    Nominal 47 + 8·dlc (SOF…EOF plus the 3-bit intermission); worst-case bit stuffing
    adds ⌊(34 + 8·dlc − 1)/4⌋ (the 34 + 8·dlc bits from SOF to the CRC are stuffed).
    An 8-byte frame: 111 nominal, 135 worst case.
    """
    if not 0 <= dlc <= MAX_DLC:
        raise ValueError(f"classic CAN DLC is 0..8, got {dlc}")
    nominal = 47 + 8 * dlc
    return nominal + (34 + 8 * dlc - 1) // 4 if stuffed else nominal


MAX_WORST_CASE_LOAD = 0.70  # budget: a config whose worst-case load exceeds it is refused


def bus_load_fraction(
    cycle_dlcs: Iterable[int],
    rate_hz: float,
    bitrate: int,
    heartbeat_count: int,
    heartbeat_period_s: float,
    heartbeat_dlc: int,
    *,
    stuffed: bool,
) -> float:
    """Fraction of ``bitrate`` used by the per-cycle frames at ``rate_hz`` plus heartbeats."""
    per_cycle = sum(frame_bits(n, stuffed=stuffed) for n in cycle_dlcs)
    heartbeats_per_s = heartbeat_count / heartbeat_period_s
    return (per_cycle * rate_hz + heartbeats_per_s * frame_bits(heartbeat_dlc, stuffed=stuffed)) / (
        bitrate
    )


def worst_case_bus_load(
    cycle_dlcs: Iterable[int],
    rate_hz: float,
    bitrate: int,
    heartbeat_count: int,
    heartbeat_period_s: float,
    heartbeat_dlc: int,
) -> float:
    """Worst-case (fully stuffed) bus load fraction; the config loader refuses > 70 %."""
    return bus_load_fraction(
        cycle_dlcs,
        rate_hz,
        bitrate,
        heartbeat_count,
        heartbeat_period_s,
        heartbeat_dlc,
        stuffed=True,
    )


def frame_entry(name: str, dlc: int, dlc_wire: int | None = None) -> dict[str, Any]:
    """One frame of a profile's cycle: name, DLC, nominal and worst-case bits on the wire.

    ``dlc_wire`` is the data field actually sent (0 for a remote request of ``dlc`` bytes).
    """
    wire = dlc if dlc_wire is None else dlc_wire
    return {
        "name": name,
        "dlc": dlc,
        "bits": frame_bits(wire, stuffed=False),
        "bits_worst": frame_bits(wire),
    }


def profile_bus_load(
    profile: str,
    rate_hz: float,
    bitrate: int,
    frames: list[dict[str, Any]],
    heartbeats: list[tuple[float, int]],
) -> dict[str, Any]:
    """A drive profile's bus-load summary: per-cycle ``frames`` (:func:`frame_entry`) at
    ``rate_hz`` plus ``heartbeats`` as (frames per second, DLC) pairs, of ``bitrate``."""
    nom = sum(f["bits"] for f in frames)
    worst = sum(f["bits_worst"] for f in frames)
    hb_nom = sum(n * frame_bits(dlc, stuffed=False) for n, dlc in heartbeats)
    hb_worst = sum(n * frame_bits(dlc) for n, dlc in heartbeats)
    return {
        "profile": profile,
        "rate_hz": rate_hz,
        "bitrate": bitrate,
        "frames_per_cycle": len(frames),
        "bits_per_cycle": nom,
        "bits_per_cycle_worst": worst,
        "cycle_time_us": nom / bitrate * 1e6,
        "cycle_time_us_worst": worst / bitrate * 1e6,
        "heartbeats_per_s": sum(n for n, _ in heartbeats),
        "load_percent": 100.0 * (nom * rate_hz + hb_nom) / bitrate,
        "load_percent_worst": 100.0 * (worst * rate_hz + hb_worst) / bitrate,
        "frames": frames,
    }
