"""The worker pool: which live worker serves which vehicle. Pure logic (no Zenoh, the clock passed in).

Any number of ``revisor worker`` processes form one pool. Each announces itself twice:

* a **liveliness token** ``revisor/alive/worker/{name}``: the router withdraws it ~2 ms after the process
  dies (its TCP link closes), so a killed worker is noticed at once (:meth:`WorkerPool.lost`);
* a **heartbeat** on ``revisor/status/worker/heartbeat/{name}`` every ``HEARTBEAT_S`` (40 ms) from its cycle
  loop. A *frozen* worker (SIGSTOP, a stuck cycle) keeps its token for the whole link lease (~1.5 s), far
  beyond the vehicles' 200 ms watchdog, so the heartbeat is what notices it: a peer not heard for
  ``TIMEOUT_S`` (120 ms = 3 heartbeats) is out of the pool. Heartbeats are judged by their *arrival* time on
  the judge's own clock, never by their stamps (clock skew between hosts cannot fake a live worker).

Every worker computes the same assignment from the same live set: **rendezvous hashing** (highest random
weight) — vehicle ``v`` goes to the live worker ``w`` with the largest ``hash(w, v)``. When a worker leaves,
only its own vehicles move (each to its runner-up); when one joins, it takes about ``1/n`` of the fleet
and nothing else moves. No coordinator, no messages beyond the heartbeats.

Hand-over without a gap: a worker that loses a vehicle to a newcomer keeps serving it for ``HANDOFF_S``
(0.5 s, make-before-break), so the newcomer's first command is sure to arrive before the old owner stops.
For that short overlap a vehicle may get two answers to one nominal; its rule (:mod:`vehicle_agents.agent`,
``on_revised``) applies only commands newer in both the nominal and the perception they answer, so the
second answer to the same inputs (or an older one) is dropped.

A worker that was itself frozen must not wake up believing everyone else died (its peers' heartbeats are
all old by its clock): :meth:`WorkerPool.resumed` gives every known peer a fresh timeout, so the worker
falls back to its ordinary share and a peer that really died drops out ``TIMEOUT_S`` later.
"""

from __future__ import annotations

import hashlib
import math

__all__ = ["HANDOFF_S", "HEARTBEAT_S", "TIMEOUT_S", "WorkerPool", "rendezvous_owner", "weight"]

HEARTBEAT_S = 0.04
# 3 heartbeats. A frozen worker's vehicles got their last command up to a cycle (50 ms) before the freeze:
# 120 ms + that + the takeover cycle stays within their 200 ms watchdog (at 150 ms 7 of 8 vehicles touched
# it). A false alarm (a loaded box stalls a process 250+ ms) only makes two workers answer for a while.
TIMEOUT_S = 0.12
HANDOFF_S = 0.5  # overlap is harmless (the vehicles keep the first answer); a gap is not


def weight(worker: str, vehicle_id: str) -> int:
    """The rendezvous weight of (worker, vehicle): a stable 64-bit hash (the same on every host and run,
    unlike Python's salted ``hash``)."""
    digest = hashlib.blake2b(f"{worker}\x00{vehicle_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def rendezvous_owner(vehicle_id: str, workers: list[str] | tuple[str, ...] | set[str]) -> str | None:
    """The worker that serves ``vehicle_id`` among ``workers`` (None if there is none)."""
    best, best_w = None, -1
    for w in workers:
        wt = weight(w, vehicle_id)
        if wt > best_w or (wt == best_w and best is not None and w < best):
            best, best_w = w, wt
    return best


class WorkerPool:
    """One worker's view of the pool: its peers' heartbeats and tokens, and which vehicles it serves.

    ``name``: this worker (always in its own live set). Times are seconds on one monotonic clock.
    """

    def __init__(self, name: str, *, timeout_s: float = TIMEOUT_S, handoff_s: float = HANDOFF_S) -> None:
        if not name:
            raise ValueError("a pool member needs a name")
        if not (timeout_s > 0 and handoff_s >= 0 and math.isfinite(timeout_s + handoff_s)):
            raise ValueError(f"timeout_s must be > 0 and handoff_s >= 0, got {timeout_s}, {handoff_s}")
        self.name = name
        self.timeout_s = timeout_s
        self.handoff_s = handoff_s
        self._heard: dict[str, float] = {}  # peer -> arrival time of its last heartbeat
        self._owned_at: dict[str, float] = {}  # vehicle -> last time this worker was its owner
        self._last_live: tuple[str, ...] = (name,)

    # ------------------------------------------------------------------ what the worker hears
    def heard(self, peer: str, now_s: float) -> None:
        """A heartbeat of ``peer`` arrived now (also after a lost token: the peer is back)."""
        if peer and peer != self.name:
            self._heard[peer] = now_s

    def lost(self, peer: str) -> None:
        """``peer``'s liveliness token was withdrawn: it is out at once (until it is heard again)."""
        self._heard.pop(peer, None)

    def resumed(self, now_s: float) -> None:
        """This worker was frozen (its loop stood still longer than the timeout): judge every known peer
        afresh from now instead of declaring them all dead by an old clock."""
        for peer in self._heard:
            self._heard[peer] = now_s

    # ------------------------------------------------------------------ the assignment
    def live(self, now_s: float) -> tuple[str, ...]:
        """The live workers (sorted), this one included."""
        peers = [p for p, t in self._heard.items() if now_s - t <= self.timeout_s]
        live = tuple(sorted({self.name, *peers}))
        self._last_live = live
        return live

    def owner(self, vehicle_id: str, now_s: float) -> str:
        """The live worker that serves ``vehicle_id`` now."""
        owner = rendezvous_owner(vehicle_id, self.live(now_s))
        assert owner is not None  # this worker is always live
        return owner

    def serves(self, vehicle_ids: list[str] | tuple[str, ...], now_s: float) -> set[str]:
        """Which of ``vehicle_ids`` this worker answers now: those it owns, and for ``handoff_s`` those it
        owned until a newcomer took them (make-before-break)."""
        live = self.live(now_s)
        out = set()
        for vid in vehicle_ids:
            if rendezvous_owner(vid, live) == self.name:
                self._owned_at[vid] = now_s
                out.add(vid)
            elif now_s - self._owned_at.get(vid, -math.inf) <= self.handoff_s:
                out.add(vid)
        return out

    @property
    def last_live(self) -> tuple[str, ...]:
        """The live set as last computed (for status and logs)."""
        return self._last_live
