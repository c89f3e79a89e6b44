"""Setpoint watchdog of the Tello driver: judged by data age, so a frozen executive is caught
as surely as one that exited. Pure: the caller passes the time (any monotonic clock)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

WatchdogAction = Literal["follow", "hover", "land"]


@dataclass(frozen=True)
class SetpointWatchdog:
    hover_after_s: float = 0.3  # no fresh setpoint this long: rc 0 0 0 0
    land_after_s: float = 1.5  # this long: land

    def action(self, now: float, last_setpoint_at: float | None) -> WatchdogAction:
        """What to do with a flying drone whose newest setpoint arrived at last_setpoint_at."""
        if last_setpoint_at is None:
            return "hover"  # flying, never commanded: hold until told or timed out elsewhere
        age = now - last_setpoint_at
        if age >= self.land_after_s:
            return "land"
        if age >= self.hover_after_s:
            return "hover"
        return "follow"
