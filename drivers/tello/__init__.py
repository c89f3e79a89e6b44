"""Tello driver: the djitellopy-based fleet link (no bus here; see link.py)."""

from drivers.tello.link import (
    LinkStats,
    TelloFleetLink,
    TelloState,
    choose_bind_host,
    parse_state_fields,
    parse_state_packet,
    reply_fits,
    to_stick,
    velocity_to_rc,
)

__all__ = [
    "LinkStats",
    "TelloFleetLink",
    "TelloState",
    "choose_bind_host",
    "parse_state_fields",
    "parse_state_packet",
    "reply_fits",
    "to_stick",
    "velocity_to_rc",
]
