"""When `revisor up` restarts a role that died: exponential back-off, pure logic (the clock passed in).

A role that dies is started again after ``initial_s`` (0.25 s), then after twice as long at each further
death, up to ``max_s`` (8 s); a child that ran ``stable_s`` (10 s) before dying starts the series afresh.
Why a back-off at all: a role that dies at once (a port taken, a bad map, the hub not there yet) would
otherwise be restarted in a tight loop that eats the CPU the rest of the fleet needs; why so short a first
delay: while the hub or the only worker is down, the fleet stands on its watchdogs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Backoff"]


@dataclass
class Backoff:
    """The restart delays of one role."""

    initial_s: float = 0.25
    max_s: float = 8.0
    stable_s: float = 10.0
    failures: int = 0

    def __post_init__(self) -> None:
        if not (0 < self.initial_s <= self.max_s and self.stable_s > 0
                and math.isfinite(self.max_s + self.stable_s)):
            raise ValueError(f"bad back-off {self.initial_s}, {self.max_s}, {self.stable_s}")

    def delay_after(self, ran_s: float) -> float:
        """The delay before restarting a child that died after running ``ran_s`` seconds."""
        if ran_s >= self.stable_s:
            self.failures = 0
        delay = min(self.max_s, self.initial_s * 2.0 ** self.failures)
        self.failures += 1
        return delay
