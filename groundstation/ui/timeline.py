"""The replay's timeline in the UI: play, pause, a seek slider, speed, and the time shown.

It exists only on a replay's bus (``groundstation replay``): it is built when the first
:class:`~groundstation.messages.ReplayStatus` arrives on ``replay/status``. Its controls go to
the replay as :class:`~groundstation.messages.ReplayControl` puts on ``replay/control``; the
replay applies them and its next status moves the slider and the time. One timeline for every
tab (a seek in one tab is a seek for all: there is one replay). What to show is pure
(:func:`timeline_html`); the handle wiring is :class:`ReplayTimeline`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import viser

from groundstation import messages as m
from groundstation.ui.panels import esc

SPEEDS = ("0.25", "0.5", "1", "2", "4", "8")
"""Speeds the selector offers, x real time."""
USER_HOLD_S = 1.0
"""After the operator moves the slider, statuses leave it alone this long (no tug of war)."""
STATUS_LOST_S = 3.0
"""No ReplayStatus for this long: the replay is shown as gone."""


def timeline_html(st: m.ReplayStatus, age_s: float) -> str:
    """The line above the controls: file, position / duration, speed, playing; ``data-*`` for
    tests."""
    if age_s > STATUS_LOST_S:
        state = f'<span class="gs-flag-bad">replay silent {age_s:.0f} s</span>'
    elif st.ended:
        state = "at the end"
    else:
        state = "playing" if st.playing else "paused"
    return (
        f'<div class="gs-kv" id="gs-replay" data-position="{st.position_s:.3f}" '
        f'data-duration="{st.duration_s:.3f}" data-playing="{int(st.playing)}" '
        f'data-speed="{st.speed:g}" data-ended="{int(st.ended)}" '
        f'data-start="{st.start_wall_s:.6f}">'
        f"<b>REPLAY</b> of {esc(st.file)}: a recorded flight, nothing here is live<br>"
        f"<b>t = {st.position_s:.1f}</b> / {st.duration_s:.1f} s · ×{st.speed:g} · {state}</div>"
    )


class ReplayTimeline:
    """Newest ReplayStatus (bus thread) and the timeline's GUI (render thread, callbacks)."""

    def __init__(
        self,
        gui: viser.GuiApi,
        send: Callable[[m.ReplayControl], object],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._gui = gui
        self._send = send
        self._clock = clock
        self._lock = threading.Lock()
        self._status: m.ReplayStatus | None = None
        self._rx = 0.0
        self._user_t = -math.inf
        self._html: Any = None
        self._slider: Any = None
        self._speed: Any = None

    @property
    def built(self) -> bool:
        return self._html is not None

    def on_status(self, msg: m.ReplayStatus) -> None:
        now = self._clock()
        with self._lock:
            self._status, self._rx = msg, now

    def update(self) -> None:
        """Build on the first status, then show the newest one."""
        now = self._clock()
        with self._lock:
            st, rx = self._status, self._rx
        if st is None:
            return
        if not self.built:
            self._build(st)
        self._html.content = timeline_html(st, now - rx)
        if now - self._user_t > USER_HOLD_S:
            self._slider.value = round(min(st.position_s, self._slider.max), 1)
            speed = f"{st.speed:g}"
            if speed in SPEEDS:
                self._speed.value = speed

    def _control(self, action: str, **fields: float) -> None:
        self._send(m.ReplayControl(action=action, **fields))  # type: ignore[arg-type]

    def _build(self, st: m.ReplayStatus) -> None:
        gui = self._gui
        with gui.add_folder("Replay", order=5):
            self._html = gui.add_html(timeline_html(st, 0.0))
            play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, color="green")
            pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self._slider = gui.add_slider(
                "Time (s)",
                min=0.0,
                max=max(round(st.duration_s, 1), 0.1),
                step=0.1,
                initial_value=round(st.position_s, 1),
            )
            initial = f"{st.speed:g}" if f"{st.speed:g}" in SPEEDS else "1"
            self._speed = gui.add_dropdown("Speed (x)", SPEEDS, initial_value=initial)
        play.on_click(lambda _ev: self._control("play"))
        pause.on_click(lambda _ev: self._control("pause"))

        @self._slider.on_update
        def _(ev: viser.GuiEvent) -> None:
            if ev.client is None:  # our own update from a status
                return
            self._user_t = self._clock()
            self._control("seek", position_s=float(ev.target.value))

        @self._speed.on_update
        def _(ev: viser.GuiEvent) -> None:
            if ev.client is None:
                return
            self._user_t = self._clock()
            self._control("speed", speed=float(ev.target.value))
