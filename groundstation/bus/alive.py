"""Liveliness: tokens that say a process is up, and watching them."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable

import zenoh

log = logging.getLogger("groundstation.bus")

# ---------------------------------------------------------------------------------------------
# Liveliness
# ---------------------------------------------------------------------------------------------


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (e.g. ``keys.alive(fleet, "executive")``).

    It disappears when undeclared, when the session closes, or when the process dies (the link
    drops). **Keep a reference** to the returned token: it is undeclared when garbage-collected.
    Use as a context manager or call ``undeclare()``.
    """
    return session.liveliness().declare_token(key)


class AliveWatch:
    """Reports liveliness tokens joining and leaving. Create with :func:`watch_alive`.

    ``alive`` is the current set of token keys (thread-safe copy via :meth:`current`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        on_change: Callable[[str, bool], object] | None,
        *,
        history: bool,
    ) -> None:
        self.key_expr = key_expr
        self._on_change = on_change
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self.callback_errors = 0
        self._sub = session.liveliness().declare_subscriber(
            key_expr, self._on_sample, history=history
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            joined = sample.kind == zenoh.SampleKind.PUT
            with self._lock:
                if joined:
                    self._alive.add(key)
                else:
                    self._alive.discard(key)
            if self._on_change is not None:
                self._on_change(key, joined)
        except Exception:
            self.callback_errors += 1
            log.warning("%s: liveliness callback failed", self.key_expr, exc_info=True)

    def current(self) -> set[str]:
        """Keys of the tokens alive right now (as far as this watch has heard)."""
        with self._lock:
            return set(self._alive)

    def close(self) -> None:
        """Undeclare the liveliness subscriber."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    def __enter__(self) -> AliveWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def watch_alive(
    session: zenoh.Session,
    key_expr: str,
    on_change: Callable[[str, bool], object] | None = None,
    *,
    history: bool = True,
) -> AliveWatch:
    """Watch liveliness tokens under `key_expr`; ``on_change(key, alive)`` on join/leave.

    With ``history=True`` tokens already alive are reported as joins on declaration.
    """
    return AliveWatch(session, key_expr, on_change, history=history)


def alive_now(session: zenoh.Session, key_expr: str, timeout_s: float = 2.0) -> set[str]:
    """One-shot query of the liveliness tokens alive under `key_expr`."""
    found: set[str] = set()
    try:
        for reply in session.liveliness().get(key_expr, timeout=timeout_s):
            ok = reply.ok
            if ok is not None:
                found.add(str(ok.key_expr))
    except zenoh.ZError as exc:
        log.warning("liveliness query %s failed: %s", key_expr, exc)
    return found
