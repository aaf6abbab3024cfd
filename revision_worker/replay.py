"""Re-run a revision worker on a recording, offline and deterministically (``revisor worker --replay``).

The live worker (:mod:`revision_worker.process`) decodes what arrives and runs the pure
:class:`revision_worker.cycle.WorkerCycle` once per scene. :func:`replay` does the same from an MCAP
recording (:mod:`revisor.recording`, written by ``revisor record``): every recorded state, nominal command,
mode switch and scene is decoded by the same decoders and handed to the cycle with its recorded arrival
time as ``rx_ns``; every recorded scene triggers one cycle at its arrival time (``now_ns``). No clock, no
network, no thread: the same recording gives the same revised commands, bit for bit (``solve_us`` is 0:
the cycle's timer is a constant), so an incident can be reproduced and a change of the worker compared on
exactly the inputs the fleet saw.

What it cannot reproduce is the live worker's timing (which states had arrived when a live cycle ran, its
1.5-period cycles without scenes); ``tests/test_record_replay.py`` reports how many live commands the
replay reproduced exactly.

``revisor worker --replay FILE.mcap --out revised.mcap [--map M] [--mode full] [--shard i/n]`` writes
the commands as ``revisor/vehicle/{id}/cmd/revised`` messages (log time = the cycle's ``now_ns``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from typing import Any

from revision_worker.cycle import STALE_MS, WorkerCycle
from revision_worker.requests import RoadWindows, parse_nominal, parse_scene, parse_state
from revisor import contract
from revisor.errors import InputError
from revisor.maps import RoadMap, parse_map
from revisor.messages import ModeCommand, decode
from revisor.recording import Recorded, RecordingWriter, read_recording, unbatched

__all__ = ["map_of_recording", "replay", "replay_file"]


def map_of_recording(records: Iterable[Recorded]) -> RoadMap | None:
    """The road map the recording holds (``revisor record`` asks the hub for it first), or None."""
    for rec in records:
        if rec.key == contract.key_map():
            with contextlib.suppress(InputError, ValueError, KeyError, TypeError):
                msg = contract.decode_json(rec.payload)
                for key in ("stamp_ns", "seq", "id"):  # the envelope (its schema is the map file's, 1)
                    msg.pop(key, None)
                return parse_map(msg, "revisor/map (recorded)")
    return None


def replay(records: Iterable[Recorded], road_map: RoadMap, *, mode: str = "full", stale_ms: float = STALE_MS,
           shard: tuple[int, int] = (0, 1), name: str = "replay") -> Iterator[tuple[int, str, bytes]]:
    """``(now_ns, vehicle_id, revised payload)`` for every command the worker's cycle gives on ``records``."""
    core = WorkerCycle(RoadWindows(road_map), mode=mode, stale_ms=stale_ms, shard=shard, name=name,
                       warn=lambda message: None, timer=lambda: 0)
    seqs: dict[str, int] = {}
    for rec in unbatched(records):  # a vehicle process's batches: their per-vehicle messages
        parts = rec.key.split("/")
        rx_ns = rec.log_time_ns
        if len(parts) == 4 and parts[1] == "vehicle" and parts[3] == "state":
            try:
                core.set_state(parts[2], parse_state(rec.payload, parts[2]), rx_ns)
            except InputError as exc:
                core.set_state(parts[2], None, rx_ns, str(exc))
        elif len(parts) == 5 and parts[1] == "vehicle" and parts[3:] == ["cmd", "nominal"]:
            try:
                core.set_nominal(parts[2], parse_nominal(rec.payload, parts[2]), rx_ns)
            except InputError as exc:
                core.set_nominal(parts[2], None, rx_ns, str(exc))
        elif rec.key == contract.key_worker_mode():
            with contextlib.suppress(InputError, ValueError):
                core.set_mode(decode(rec.payload, ModeCommand).mode)
        elif rec.key == contract.key_scene():
            try:
                arr, header = contract.decode_array(rec.payload)
                core.set_scene(parse_scene(arr, header), rx_ns)
            except (InputError, ValueError) as exc:
                core.set_scene(None, rx_ns, str(exc))
                continue
            for vid, body in core.step(rx_ns):
                seq = seqs[vid] = seqs.get(vid, 0) + 1
                msg: dict[str, Any] = {**body, "schema": contract.SCHEMA_VERSION, "stamp_ns": rx_ns,
                                       "seq": seq, "id": vid}
                try:
                    yield rx_ns, vid, contract.encode_json(msg)
                except ValueError:  # a non-finite number: never written, as never sent
                    continue


def replay_file(path: str, out: str | None, road_map: RoadMap | None = None, **kwargs: Any) -> dict[str, Any]:
    """:func:`replay` on the file at ``path``, the commands written to ``out`` (MCAP) if given; a summary."""
    road_map = road_map or map_of_recording(read_recording(path, [contract.key_map()]))
    if road_map is None:
        raise InputError(f"{path} holds no revisor/map message: give --map")
    writer = RecordingWriter(out) if out else None
    n = 0
    statuses: dict[str, int] = {}
    try:
        for now_ns, vid, payload in replay(read_recording(path), road_map, **kwargs):
            n += 1
            status = contract.decode_json(payload).get("status", "?")
            statuses[status] = statuses.get(status, 0) + 1
            if writer is not None:
                writer.write(contract.key_revised(vid), payload, now_ns)
    finally:
        if writer is not None:
            writer.close()
    return {"commands": n, "statuses": statuses, "map": road_map.name}
