"""DecodeStats: rejections counted per (message type, reason), logged rate-limited."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger("groundstation.messages")


class DecodeStats:
    """Counts accepted and rejected payloads per (message type, reason); rate-limited logs.

    Thread-safe (Zenoh calls subscribers from its own threads). One instance per subscriber or
    per process, as you like; there is no module-level instance.

    Args:
        name: shown in log lines (e.g. the subscriber's key expression).
        log_interval_s: at most one log line per (type, reason) per this many seconds.
        clock: monotonic clock in seconds (injected for tests).
        logger: where log lines go.
    """

    def __init__(
        self,
        name: str = "",
        *,
        log_interval_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        logger: logging.Logger | None = None,
    ) -> None:
        self.name = name
        self.log_interval_s = float(log_interval_s)
        self._clock = clock
        self._log = logger or log
        self._lock = threading.Lock()
        self._accepted: dict[str, int] = {}
        self._rejected: dict[tuple[str, str], int] = {}
        self._last_log: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}
        self.log_lines = 0
        """Number of log lines emitted (for tests of the rate limit)."""

    def accept(self, type_name: str) -> None:
        """Count one accepted payload of `type_name`."""
        with self._lock:
            self._accepted[type_name] = self._accepted.get(type_name, 0) + 1

    def reject(self, type_name: str, reason: str, detail: str = "") -> None:
        """Count one rejected payload and log it unless (type, reason) logged recently."""
        key = (type_name, reason)
        with self._lock:
            self._rejected[key] = self._rejected.get(key, 0) + 1
            now = self._clock()
            last = self._last_log.get(key)
            if last is not None and now - last < self.log_interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last_log[key] = now
            suppressed = self._suppressed.pop(key, 0)
            total = self._rejected[key]
            self.log_lines += 1
        more = f" (+{suppressed} more since last report)" if suppressed else ""
        self._log.warning(
            "%s: rejected %s payload: %s%s%s [total %d]",
            self.name or "decode",
            type_name,
            reason,
            f" ({detail})" if detail else "",
            more,
            total,
        )

    def accepted(self, type_name: str | None = None) -> int:
        """Accepted payloads of `type_name`, or of all types."""
        with self._lock:
            if type_name is None:
                return sum(self._accepted.values())
            return self._accepted.get(type_name, 0)

    def rejected(self, type_name: str | None = None, reason: str | None = None) -> int:
        """Rejected payloads matching `type_name` and `reason` (None matches any)."""
        with self._lock:
            return sum(
                n
                for (t, r), n in self._rejected.items()
                if (type_name is None or t == type_name) and (reason is None or r == reason)
            )

    def snapshot(self) -> dict[str, Any]:
        """Plain-dict copy: ``{"accepted": {type: n}, "rejected": {"type/reason": n}}``."""
        with self._lock:
            return {
                "accepted": dict(self._accepted),
                "rejected": {f"{t}/{r}": n for (t, r), n in self._rejected.items()},
            }
