"""The loop's clock: the wall clock on hardware, a virtual clock on the digital twin.

On the twin, time moves only when the loop sleeps (``sleep_until``), and the twin's simulation advances
with it (listeners registered by ``on_advance``). Tests on two busy cores are then deterministic, and the
watchdogs trip only on injected faults, never because the machine was slow.
"""

from __future__ import annotations

import time
from typing import Callable


class WallClock:
    """``time.monotonic()``: what the hardware drivers stamp their samples with."""

    virtual = False

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def sleep(self, seconds: float) -> None:
        self.sleep_until(self.now() + seconds)


class VirtualClock:
    """Simulated time: ``now()`` changes only through ``sleep_until`` / ``advance``, which call every
    listener with the new time, in registration order."""

    virtual = True

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._listeners: list[Callable[[float], None]] = []

    def now(self) -> float:
        return self._t

    def on_advance(self, listener: Callable[[float], None]) -> None:
        self._listeners.append(listener)

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass (a fault injection can charge a slow policy or a stalled device this way)."""
        if seconds < 0:
            raise ValueError(f"time cannot run backwards ({seconds} s)")
        self._t += seconds
        for listener in self._listeners:
            listener(self._t)

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self.advance(t - self._t)

    def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))
