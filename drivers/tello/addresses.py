"""Which address each drone has and which local address the link binds."""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable
from typing import TYPE_CHECKING

from groundstation.errors import ConfigError, GroundStationError

if TYPE_CHECKING:
    from groundstation.scenario import Scenario


def choose_bind_host(ips: Iterable[str]) -> str:
    """'127.0.0.1' if every drone address is loopback, '' (wildcard) if none is."""
    kinds = {ipaddress.IPv4Address(ip).is_loopback for ip in ips}
    if kinds == {True}:
        return "127.0.0.1"
    if kinds == {False}:
        return ""
    raise ConfigError("drones", "mixes loopback and network addresses; use one link per kind")


def drone_addresses(mission: Scenario, loopback_base: int | None) -> dict[str, str]:
    """id -> IPv4. Dry run: 127.0.0.(base + i) like the fake Tellos; else the mission's."""
    if loopback_base is not None:
        return {d.id: f"127.0.0.{loopback_base + i}" for i, d in enumerate(mission.drones)}
    missing = [f"drones[{i}].address" for i, d in enumerate(mission.drones) if not d.address]
    if missing:
        raise GroundStationError(f"{missing[0]}: every drone needs an address for a real flight")
    return {d.id: d.address for d in mission.drones}  # type: ignore[misc]
