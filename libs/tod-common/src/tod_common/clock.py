"""The simulation clock: fixed sim steps paced against the wall clock by a time scale."""

from __future__ import annotations

import time
from collections.abc import Callable

SIM_DT = 0.1  # 10 Hz, the rate of the dataset behind the paper


class Pacer:
    """Sleeps until the next wall-clock deadline of a fixed-rate loop.

    ``wait()`` returns the lag in seconds (how late the loop woke up; 0 when on
    time). If the loop falls more than ``max_behind`` periods behind, the
    schedule is reset instead of bursting to catch up.
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        max_behind: int = 5,
    ) -> None:
        if period_s <= 0:
            raise ValueError("period must be positive")
        self.period = period_s
        self._clock = clock
        self._sleep = sleep
        self._next = clock() + period_s
        self._max_behind = max_behind

    def wait(self) -> float:
        now = self._clock()
        if now < self._next:
            self._sleep(self._next - now)
            now = self._clock()
        lag = max(0.0, now - self._next)
        self._next += self.period
        if now - self._next > self._max_behind * self.period:
            self._next = now + self.period
        return lag
