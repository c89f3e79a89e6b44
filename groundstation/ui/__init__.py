"""Operator web UI (viser), a separate process that talks only to the Zenoh bus.

Run it with ``python -m groundstation.ui --mission NAME_OR_FILE --connect tcp/127.0.0.1:7447``
(:mod:`groundstation.ui.cli`). Modules: :mod:`~groundstation.ui.model` (bus state, pure),
:mod:`~groundstation.ui.scene` (3D scene), :mod:`~groundstation.ui.panels` (status HTML),
:mod:`~groundstation.ui.controls` (operator mode, confirm, commands),
:mod:`~groundstation.ui.app` (wiring, threads, shutdown).
"""

from __future__ import annotations

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m groundstation.ui``."""
    from groundstation.ui.cli import main as _main

    return _main(argv)
