"""Drive profiles: how the controller's drive commands and status reach commercial drives
(docs/DESIGN.md §9). ``native`` is the project's own DBC protocol (``hw_config/ballbot.dbc``,
handled inline by the link); ``odrive`` is ODrive CANSimple (:mod:`.odrive`); ``cia402``
is CANopen CiA 402 (a separate module that implements :class:`.base.DriveAdapter`).
"""

from __future__ import annotations

from typing import Any

from .base import PROFILES, AxisSpec, DriveAdapter, DriveStatus

__all__ = ["PROFILES", "AxisSpec", "DriveAdapter", "DriveStatus", "adapter_for"]


def adapter_for(cfg: Any) -> DriveAdapter | None:
    """The profile adapter ``cfg.drives.profile`` names; None for ``native`` (the link's own
    E2E path, hw_config/ballbot.dbc)."""
    profile = cfg.drives.profile
    if profile == "native":
        return None
    if profile == "odrive":
        from .odrive import adapter_from_config

        return adapter_from_config(cfg)
    from ...errors import ConfigError

    raise ConfigError(cfg.source, "drives.profile", f"profile {profile!r} has no adapter here")
