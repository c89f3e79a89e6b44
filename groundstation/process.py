"""What every ground-station process's `main` shares: mission and bus flags, the bus config
from them, and a stop event set by SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import signal
import threading

from groundstation import bus
from groundstation.scenario import Scenario


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mission", required=True, help="mission .toml or built-in scenario name")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--connect", action="append", default=[], help="hub/router endpoint")
    p.add_argument("--bus-mode", choices=["peer", "client"], help="default: the mission's")
    p.add_argument("--fleet", help="key prefix (default: mission.fleet)")


def bus_config(args: argparse.Namespace, mission: Scenario) -> bus.BusConfig:
    return bus.process_config(
        args.bus_mode,
        args.connect,
        default_mode=mission.bus.mode,
        default_connect=mission.bus.connect,
        hub_port=mission.bus.hub_port,
    )


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (call from the main thread)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop
