"""Which recorded message to publish when: the replay's decision logic, pure.

A :class:`Timeline` holds the recording's message times (s from its first message) and channels
(one per key) and the playback state: playing or paused, speed, and where in the recording it
is. The caller passes its clock's ``now`` (s, any monotonic origin) to every call; nothing here
reads a clock, sleeps or touches the bus, so tests drive it on a virtual clock.

- :meth:`Timeline.due` returns the indices of the messages to publish at ``now``, in order.
- A seek (and the start, ``start_s``) first returns the newest message of every channel at or
  before the new position, so the display shows the whole picture of that instant, then goes on
  from there.
- While paused, that picture is returned again every ``hold_period_s`` (the display marks data
  older than a second or two as stale; a paused replay is a still picture, not a dead bus).
- At the end of the recording playback pauses there (``ended``); a seek or play goes on.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

from groundstation.errors import ConfigError

HOLD_PERIOD_S = 0.5
"""While paused, the picture is re-sent this often (0: never)."""


@dataclass(frozen=True)
class TimelineStatus:
    position_s: float
    duration_s: float
    speed: float
    playing: bool
    ended: bool


class Timeline:
    """Play, pause, seek and speed over recorded message times, on the caller's clock."""

    def __init__(
        self,
        times_s: Sequence[float],
        channels: Sequence[int],
        *,
        now: float,
        start_s: float = 0.0,
        speed: float = 1.0,
        playing: bool = True,
        hold_period_s: float = HOLD_PERIOD_S,
    ) -> None:
        if len(times_s) != len(channels):
            raise ValueError("times_s and channels differ in length")
        if any(b < a for a, b in itertools.pairwise(times_s)):
            raise ValueError("times_s must not decrease")
        self._times = list(times_s)
        self._channels = list(channels)
        self._by_channel: dict[int, tuple[list[float], list[int]]] = {}
        for i, (t, c) in enumerate(zip(self._times, self._channels, strict=True)):
            ts, idx = self._by_channel.setdefault(c, ([], []))
            ts.append(t)
            idx.append(i)
        self.duration_s = self._times[-1] if self._times else 0.0
        self._speed = self._checked_speed(speed)
        self._hold = hold_period_s
        self._playing = False
        self._ended = False
        self._pos = 0.0  # position at the anchor time
        self._anchor = now
        self._cursor = 0  # the next message of ordinary playback
        self._pending: list[int] = []
        self._next_hold = now + hold_period_s
        self.late_s = 0.0
        """How late (s) the most overdue message of the last :meth:`due` went out."""
        self.seek(start_s, now)
        if playing:
            self.play(now)

    # -- the state -------------------------------------------------------------------------

    @staticmethod
    def _checked_speed(speed: float) -> float:
        if not speed > 0.0:
            raise ConfigError("--speed", f"must be > 0, got {speed}")
        return float(speed)

    def position(self, now: float) -> float:
        """Recording time shown at `now`, s."""
        if not self._playing:
            return self._pos
        return min(self.duration_s, self._pos + (now - self._anchor) * self._speed)

    def status(self, now: float) -> TimelineStatus:
        return TimelineStatus(
            self.position(now), self.duration_s, self._speed, self._playing, self._ended
        )

    def _reanchor(self, now: float) -> None:
        self._pos = self.position(now)
        self._anchor = now

    def _snapshot(self, position: float) -> list[int]:
        """The newest message of each channel at or before `position`, in recording order."""
        out = []
        for ts, idx in self._by_channel.values():
            k = bisect.bisect_right(ts, position)
            if k:
                out.append(idx[k - 1])
        return sorted(out)

    # -- the controls ----------------------------------------------------------------------

    def play(self, now: float) -> None:
        """Go on from the position shown (from the start again after the end)."""
        if self._playing:
            return
        if self._ended:
            self.seek(0.0, now)
        self._anchor = now
        self._playing = True

    def pause(self, now: float) -> None:
        if not self._playing:
            return
        self._reanchor(now)
        self._playing = False
        self._next_hold = now + self._hold

    def seek(self, position_s: float, now: float) -> None:
        """Show the recording at `position_s` (clamped to it): every channel's newest message
        at or before it comes next, then playback goes on from there (if playing)."""
        pos = min(max(float(position_s), 0.0), self.duration_s)
        self._pos, self._anchor = pos, now
        self._ended = False
        self._cursor = bisect.bisect_right(self._times, pos)
        self._pending = self._snapshot(pos)
        self._next_hold = now + self._hold

    def set_speed(self, speed: float, now: float) -> None:
        speed = self._checked_speed(speed)
        self._reanchor(now)
        self._speed = speed

    # -- the schedule ----------------------------------------------------------------------

    def due(self, now: float) -> list[int]:
        """Indices of the messages to publish at `now`, in order (each index at most once per
        pass through the recording, except the seek and hold pictures)."""
        out, self._pending = self._pending, []
        pos = self.position(now)
        end = bisect.bisect_right(self._times, pos, lo=self._cursor)
        self.late_s = 0.0
        if end > self._cursor and self._playing:  # how late the most overdue one goes out
            self.late_s = max(0.0, now - self._due_at(self._cursor))
        out.extend(range(self._cursor, end))
        self._cursor = end
        if self._playing and pos >= self.duration_s and end == len(self._times):
            self._reanchor(now)
            self._playing = False
            self._ended = True
            self._next_hold = now + self._hold
        elif not self._playing and self._hold > 0 and now >= self._next_hold:
            if not out:
                out = self._snapshot(pos)
            self._next_hold = now + self._hold
        return out

    def wake_at(self, now: float) -> float:
        """When :meth:`due` has something next (on the caller's clock; ``now`` if at once)."""
        if self._pending:
            return now
        if self._playing:
            if self._cursor >= len(self._times):
                return now  # the end: due() pauses there
            return max(now, self._due_at(self._cursor))
        return self._next_hold if self._hold > 0 else float("inf")

    def _due_at(self, index: int) -> float:
        """When message `index` is due on the caller's clock (while playing)."""
        return self._anchor + (self._times[index] - self._pos) / self._speed
