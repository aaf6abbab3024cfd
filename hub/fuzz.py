"""`revisor fuzz`: send random and structured junk to every key the fleet listens on, at a given rate.

``revisor fuzz --connect EP --seconds S [--rate R] [--seed N] [--ids v0,v1] [--config FILE]`` finds the
running vehicles (their states, for ``--discover-s``) and the map's cameras (``revisor/map``), then sends
``R`` messages a second, round-robin over the key families of :func:`hub.fuzz_payloads.families` (state,
nominal, revised, the three camera arrays, the scene, the two control keys, the worker status, the fleet's
batch keys), plus junk
queries on ``revisor/map``. At the end it prints one JSON line ``fuzz: {...}`` with the messages sent per
family and per mutation, and the achieved rate.

What goes to a real vehicle's or camera's key is always invalid (see :mod:`hub.fuzz_payloads`), so after a
run: every process must still be alive, no vehicle may have applied a fuzzed command (those carry
``"worker": "fuzz"``), memory must not have grown and the logs must stay bounded. ``tests/test_fuzz.py``
checks exactly that on a real fleet; ``benchmarks/bench_fuzz.py`` is the long run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time

import zenoh

from hub.fuzz_payloads import BIG_P, families
from revisor import batch, contract
from revisor.transport import add_config_flag, add_connect_flag, open_role_session

__all__ = ["discover", "main", "run_fuzz"]


def discover(session: zenoh.Session, seconds: float, groups: set[str] | None = None
             ) -> tuple[list[str], list[str]]:
    """The vehicle ids publishing states for ``seconds`` (on their own keys or in batches; the batches'
    groups are added to ``groups`` if given), and the map's camera ids (from the hub)."""
    ids: set[str] = set()

    def on_state(sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            ids.add(contract.vehicle_id_of(str(sample.key_expr)))

    def on_batch(sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            if groups is not None:
                groups.add(contract.group_of(str(sample.key_expr)))
            ids.update(vid for vid, _ in batch.split(sample.payload.to_bytes())[0])

    sub = session.declare_subscriber(contract.ALL_STATES, on_state)
    batch_sub = session.declare_subscriber(contract.ALL_BATCH_STATES, on_batch)
    cameras: list[str] = []
    with contextlib.suppress(Exception):
        for reply in session.get(contract.key_map(), timeout=2.0):
            with contextlib.suppress(Exception):
                cameras = [str(c["id"]) for c in contract.decode_json(reply.ok.payload.to_bytes())["cameras"]]
    time.sleep(max(0.0, seconds))
    sub.undeclare()
    batch_sub.undeclare()
    return sorted(ids), cameras


def run_fuzz(session: zenoh.Session, ids: list[str], cameras: list[str], seconds: float, rate_hz: float,
             seed: int = 0, stop: threading.Event | None = None, per_key: int | None = None,
             only: list[str] | None = None, big_p: float = BIG_P, groups: list[str] | None = None) -> dict:
    """Send junk for ``seconds`` (or until every family sent ``per_key``) at ``rate_hz`` messages a second
    in total; the per-family counts."""
    fams = [f for f in families(ids, cameras, seed, big_p, groups) if not only or f.name in only]
    stop = stop or threading.Event()
    period_s = 1.0 / rate_hz
    map_queries = 0
    t0 = time.monotonic()
    next_s = t0
    i = 0
    while not stop.is_set() and time.monotonic() - t0 < seconds:
        fam = fams[i % len(fams)]
        if per_key is not None and i % len(fams) == 0 and fams[-1].sent >= per_key:
            break
        i += 1
        key, payload = fam.next()
        # DROP, like the fleet's own latest-value traffic: a junk sender must not be throttled by (or
        # throttle) a slow subscriber; "sent" counts the puts, what arrives is the subscribers' business.
        session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP)
        if i % (len(fams) * 10) == 0:  # junk queries on the map (the hub's queryable ignores payloads)
            with contextlib.suppress(Exception):
                for _ in session.get(contract.key_map(), payload=payload[:4096], timeout=0.5):
                    pass
            map_queries += 1
        next_s += period_s
        delay = next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -1.0:  # far behind (the box is loaded): do not burst to catch up
            next_s = time.monotonic()
    elapsed = time.monotonic() - t0
    total = sum(f.sent for f in fams)
    return {"seconds": round(elapsed, 2), "messages": total, "rate_hz": round(total / max(elapsed, 1e-9), 1),
            "per_key": {f.name: f.sent for f in fams}, "map_queries": map_queries,
            "per_mutation": {f.name: dict(sorted(f.counts.items())) for f in fams},
            "vehicles": ids, "cameras": cameras}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor fuzz", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--seconds", type=float, default=10.0, help="how long to fuzz (default 10)")
    p.add_argument("--rate", type=float, default=500.0, help="messages per second in total (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ids", default="", help="vehicle ids to target (default: those seen publishing states)")
    p.add_argument("--discover-s", type=float, default=1.0, help="listen this long for vehicles (default 1)")
    p.add_argument("--only", action="append", default=None, metavar="FAMILY",
                   help="fuzz only this key family (repeatable; e.g. revised, state, scene/obstacles)")
    p.add_argument("--big-p", type=float, default=BIG_P,
                   help=f"share of megabyte payloads (default {BIG_P:g})")
    p.add_argument("--out", default="", help="also write the JSON report to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not (args.rate > 0 and args.seconds >= 0):
        print("revisor fuzz: --rate must be > 0 and --seconds >= 0", file=sys.stderr)
        return 2
    session = open_role_session("fuzz", args)
    if session is None:
        return 1
    try:
        groups: set[str] = set()
        ids, cameras = discover(session, args.discover_s, groups)
        if args.ids:
            ids = [i for i in args.ids.split(",") if i]
        print(f"fuzz: {len(ids)} vehicles ({','.join(ids)}), cameras {','.join(cameras) or '?'}, "
              f"{args.rate:g} msg/s for {args.seconds:g} s", flush=True)
        report = run_fuzz(session, ids, cameras, args.seconds, args.rate, args.seed, only=args.only,
                          big_p=args.big_p, groups=sorted(groups) or None)
    finally:
        session.close()
    line = json.dumps(report, separators=(",", ":"))
    print(f"fuzz: {line}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
