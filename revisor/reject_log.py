"""Rejections logged once per cause and rate-limited, so a flood of bad input never floods the log.

A process under fuzzing sees thousands of malformed messages a second, each rejected with a reason. Logging
each one (or even one per vehicle and reason: a fuzzer invents vehicle ids) gave thousands of lines and kept
every reason in memory. :class:`RejectLog` logs

* the first rejection of each *cause* (the reason with numbers and quoted names folded: ``payload of 1048577
  bytes`` and ``payload of 2000000 bytes`` are one cause), in full;
* nothing more for that cause, but a count;
* at most ``burst`` lines, refilled at ``lines_per_s``: past that, causes are counted, not logged;
* every ``summary_s`` a single summary line if anything was suppressed (how many, the top causes).

The set of causes is bounded (``max_causes``, oldest forgotten first). Pure: takes a logger and a clock.
"""

from __future__ import annotations

import logging
import re
import time
from collections import Counter
from collections.abc import Callable

__all__ = ["RejectLog", "cause_of"]

_QUOTED = re.compile(r"'[^']{0,200}'|\"[^\"]{0,200}\"|`[^`]{0,200}`")
_NUMBER = re.compile(r"[-+]?\d[\d.e+-]*")
_CAUSE_CHARS = 160


def cause_of(reason: str) -> str:
    """The reason with quoted names and numbers folded (one cause whatever the vehicle or the size)."""
    text = _QUOTED.sub("'…'", str(reason)[:1000])
    return _NUMBER.sub("N", text)[:_CAUSE_CHARS]


class RejectLog:
    """``reject(where, reason)``: count it, log it if its cause is new and the line budget allows."""

    def __init__(self, logger: logging.Logger, *, burst: int = 20, lines_per_s: float = 0.5,
                 summary_s: float = 10.0, max_causes: int = 512,
                 clock: Callable[[], float] = time.monotonic, level: int = logging.WARNING,
                 verb: str = "rejected") -> None:
        self.logger = logger
        self.level = level
        self.verb = verb
        self.burst = burst
        self.lines_per_s = lines_per_s
        self.summary_s = summary_s
        self.max_causes = max_causes
        self._clock = clock
        self._tokens = float(burst)
        self._refilled_s = clock()
        self._summary_at_s = self._refilled_s + summary_s
        self._causes: dict[str, int] = {}  # cause -> count (insertion order: oldest first)
        self._suppressed: Counter[str] = Counter()
        self.total = 0  # every rejection
        self.lines = 0  # lines logged

    def _take_token(self, now_s: float) -> bool:
        self._tokens = min(float(self.burst), self._tokens + (now_s - self._refilled_s) * self.lines_per_s)
        self._refilled_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def reject(self, where: str, reason: str) -> None:
        """One rejected message at ``where`` (a key or a role's input name) for ``reason``."""
        self.total += 1
        now = self._clock()
        cause = f"{cause_of(where)}: {cause_of(reason)}"
        count = self._causes.get(cause)
        if count is not None:
            self._causes[cause] = count + 1
        else:
            if len(self._causes) >= self.max_causes:
                self._causes.pop(next(iter(self._causes)))
            self._causes[cause] = 1
            if self._take_token(now):
                self.lines += 1
                self.logger.log(self.level, "%s %s: %s", self.verb, where, str(reason)[:300])
            else:
                self._suppressed[cause] += 1
        if self._suppressed and now >= self._summary_at_s:
            self._summary(now)

    def warn(self, message: str) -> None:
        """For callers that format their own message (``WorkerCycle(warn=...)``)."""
        self.reject("input", message)

    def _summary(self, now_s: float) -> None:
        n = sum(self._suppressed.values())
        top = "; ".join(f"{c} (x{k})" for c, k in self._suppressed.most_common(3))
        self.lines += 1
        self.logger.log(self.level, "%d more new %s causes not logged in the last %.0f s (%s)", n, self.verb,
                        self.summary_s, top)
        self._suppressed.clear()
        self._summary_at_s = now_s + self.summary_s

    def counts(self) -> dict[str, int]:
        """Rejections per cause (the causes still remembered)."""
        return dict(self._causes)
