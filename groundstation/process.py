"""What every ground-station process's `main` shares: mission and bus flags, the bus config
from them, the one-per-fleet liveliness token, and a stop event set by SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import threading

import zenoh

from groundstation import bus, keys
from groundstation.errors import GroundStationError
from groundstation.scenario import Scenario

CLAIM_LINK_S = 1.0  # how long a starting process waits for its first link (hub or router)
CLAIM_WATCH_S = 1.5  # then for a rival's token to reach it (peers link to each other after gossip)


class AlreadyRunning(GroundStationError):
    """Another process of the same role already serves this fleet."""


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The flags every bus process takes: --mission, --set, --connect, --bus-mode, --fleet."""
    p.add_argument("--mission", required=True, help="mission .toml or built-in scenario name")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override (repeatable)"
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh hub (peer) or router (client) endpoint, e.g. tcp/127.0.0.1:7447; "
        "repeatable (default: the mission's [bus])",
    )
    p.add_argument("--bus-mode", choices=bus.MODES, help="default: the mission's bus.mode")
    p.add_argument("--fleet", help="key prefix gs/<fleet>/ (default: mission.fleet)")


def bus_config(args: argparse.Namespace, mission: Scenario) -> bus.BusConfig:
    return bus.process_config(
        args.bus_mode,
        args.connect,
        default_mode=mission.bus.mode,
        default_connect=mission.bus.connect,
        hub_port=mission.bus.hub_port,
    )


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (call from the main thread, once per process).

    The handler takes no lock: setting a threading.Event from a handler deadlocks when the
    signal lands while the main thread holds that Event's lock (seen: a recorder and a range
    adapter hung for good when a second signal came during the first's `set`). It writes a
    byte to a pipe; a watcher thread reads it and sets the event.
    """
    stop = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def on_signal(_signum: int, _frame: object) -> None:
        with contextlib.suppress(BlockingIOError):  # a full pipe already holds a wake-up
            os.write(write_fd, b"!")

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    def watch() -> None:
        os.read(read_fd, 1)  # blocks until the first signal arrives
        stop.set()

    threading.Thread(target=watch, name="signals", daemon=True).start()
    return stop


def claim_alive(session: zenoh.Session, fleet: str, process: str) -> zenoh.LivelinessToken:
    """Declare ``alive/<process>`` unless another process already holds it (two executives are
    two brains sending setpoints; two Tello drivers fight over the drones).

    Raises:
        AlreadyRunning: the token is alive on the bus (one clear line for the user).
    """
    key = keys.alive(fleet, process)
    rival = threading.Event()
    with bus.watch_alive(session, key, lambda _k, up: rival.set() if up else None, history=True):
        bus.wait_for_peers(session, 1, CLAIM_LINK_S)
        rival.wait(CLAIM_WATCH_S)
    if rival.is_set():
        raise AlreadyRunning(
            f"another {process} already runs for fleet {fleet!r} ({key} is alive); "
            "refusing to start a second one"
        )
    return bus.declare_alive(session, key)
