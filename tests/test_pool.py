"""The worker pool's assignment (rendezvous hashing over live workers, timeouts, hand-over) and the
vehicle's rule for two answers to one nominal: pure logic, no network."""

from __future__ import annotations

import time

import pytest

from revision_worker.pool import HANDOFF_S, TIMEOUT_S, WorkerPool, rendezvous_owner
from revisor.fleet_scenarios import load_scenario
from vehicle_agents.agent import INPUT_STALE_S, MAX_AHEAD_S, SUPERSEDED, VehicleAgent

IDS = [f"v{k}" for k in range(200)]


def _pools(names: list[str]) -> dict[str, WorkerPool]:
    return {n: WorkerPool(n) for n in names}


def _hear_all(pools: dict[str, WorkerPool], now_s: float, silent: tuple[str, ...] = ()) -> None:
    for a, pa in pools.items():
        for b in pools:
            if b != a and b not in silent:
                pa.heard(b, now_s)


def test_every_vehicle_is_served_by_exactly_one_live_worker_and_shares_are_even() -> None:
    pools = _pools(["w0", "w1", "w2"])
    _hear_all(pools, 0.0)
    served = {n: p.serves(IDS, 0.01) for n, p in pools.items()}
    assert sorted(v for s in served.values() for v in s) == sorted(IDS)  # each exactly once
    many = [f"x{k}" for k in range(3000)]
    shares = [sum(rendezvous_owner(v, list(pools)) == n for v in many) / len(many) for n in pools]
    assert all(0.30 <= s <= 0.37 for s in shares), shares  # ~1/3 each (a small fleet varies more)


def test_a_dead_workers_vehicles_move_to_the_others_and_only_those() -> None:
    before = {v: rendezvous_owner(v, ["w0", "w1", "w2"]) for v in IDS}
    after = {v: rendezvous_owner(v, ["w0", "w2"]) for v in IDS}
    moved = {v for v in IDS if before[v] != after[v]}
    assert moved == {v for v in IDS if before[v] == "w1"}


def test_a_lost_token_removes_a_peer_at_once_and_silence_after_the_timeout() -> None:
    p = WorkerPool("w0")
    p.heard("w1", 0.0)
    p.heard("w2", 0.0)
    assert p.live(0.01) == ("w0", "w1", "w2")
    p.lost("w1")
    assert p.live(0.01) == ("w0", "w2")
    assert p.live(TIMEOUT_S - 0.001) == ("w0", "w2")
    assert p.live(TIMEOUT_S + 0.001) == ("w0",)  # w2 silent (frozen) past the timeout
    p.heard("w2", 1.0)
    assert p.live(1.0) == ("w0", "w2")  # and back when it beats again


def test_a_joining_worker_is_answered_over_by_the_old_owner_for_the_handoff() -> None:
    p0 = WorkerPool("w0")
    assert p0.serves(IDS, 0.0) == set(IDS)  # alone
    assert p0.serves(IDS, 0.09) == set(IDS)  # its last cycle as the owner of everything
    mine = {v for v in IDS if rendezvous_owner(v, ["w0", "w1"]) == "w0"}
    for t in (0.1, 0.09 + HANDOFF_S - 0.01):  # w1 joined at 0.1 and beats on
        p0.heard("w1", t)
        assert p0.serves(IDS, t) == set(IDS)  # make-before-break: still everything within the hand-over
    p0.heard("w1", 0.09 + HANDOFF_S + 0.01)
    assert p0.serves(IDS, 0.09 + HANDOFF_S + 0.01) == mine
    assert 0 < len(mine) < len(IDS)


def test_a_resumed_worker_does_not_take_the_whole_fleet() -> None:
    p = WorkerPool("w0")
    p.heard("w1", 0.0)
    p.serves(IDS, 0.0)
    p.resumed(5.0)  # it was frozen for 5 s: w1's heartbeat is old by its clock
    assert p.live(5.0) == ("w0", "w1")
    assert p.serves(IDS, 5.0) == {v for v in IDS if rendezvous_owner(v, ["w0", "w1"]) == "w0"}


def test_bad_pool_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        WorkerPool("")
    with pytest.raises(ValueError):
        WorkerPool("w0", timeout_s=0.0)


# ------------------------------------------------------------------ the vehicle's rule
def _agent() -> VehicleAgent:
    sc = load_scenario("sandbox_fleet")
    return VehicleAgent(sc.vehicle("v0"), sc.road_map, 0.0)


def _cmd(nominal_ns: int, frame_ns: int, accel: float = 0.5, worker: str = "w0", status: str = "revised",
         sent_ns: int | None = None) -> dict:
    return {"accel_mps2": accel, "steer_rad": 0.0, "status": status, "worker": worker,
            "stamp_ns": sent_ns if sent_ns is not None else time.time_ns(), "nominal_stamp_ns": nominal_ns,
            "perception_stamp_ns": frame_ns}


def test_the_first_answer_to_a_nominal_wins_and_a_second_one_is_dropped() -> None:
    a = _agent()
    n, f = time.time_ns() - 20_000_000, time.time_ns() - 30_000_000
    assert a.on_revised(_cmd(n, f, 0.5, "w0"), 0.0) is None
    reason = a.on_revised(_cmd(n, f, -1.0, "w1"), 0.01)
    assert reason is not None and reason.startswith(SUPERSEDED) and a.revised.accel_mps2 == 0.5
    assert a.superseded == 1 and a.rejected == 0
    # the same nominal on a newer frame is a better answer: taken
    assert a.on_revised(_cmd(n, f + 50_000_000, 0.3, "w1"), 0.02) is None and a.revised.accel_mps2 == 0.3


def test_an_answer_on_older_inputs_is_dropped_but_any_valid_one_after_the_watchdog() -> None:
    a = _agent()
    now = time.time_ns()
    assert a.on_revised(_cmd(now - 10_000_000, now - 20_000_000), 0.0) is None
    older_nominal = _cmd(now - 60_000_000, now, accel=-2.0)
    older_frame = _cmd(now, now - 70_000_000, accel=-2.0)
    assert (a.on_revised(older_nominal, 0.05) or "").startswith(SUPERSEDED)
    assert (a.on_revised(older_frame, 0.06) or "").startswith(SUPERSEDED)
    # the applied command is dead (the watchdog time passed): a valid command on any inputs is taken
    assert a.on_revised(older_nominal, 0.05 + a.watchdog_s + 0.01) is None


def test_a_revision_on_stale_inputs_or_from_the_future_is_refused_a_fallback_is_not() -> None:
    a = _agent()
    now = time.time_ns()
    stale = int((INPUT_STALE_S + 0.05) * 1e9)
    assert "stale" in (a.on_revised(_cmd(now - stale, now), 0.0) or "")
    assert "stale" in (a.on_revised(_cmd(now, now - stale), 0.0) or "")
    ahead = _cmd(now, now, sent_ns=now + int((MAX_AHEAD_S + 0.05) * 1e9))
    assert "clock skew" in (a.on_revised(ahead, 0.0) or "")
    assert a.revised is None
    assert a.on_revised(_cmd(now - stale, now - stale, accel=-3.0, status="fallback"), 0.0) is None


def test_the_state_says_which_command_the_wheels_follow() -> None:
    a = _agent()
    now = time.time_ns()
    a.on_revised(_cmd(now - 1000, now - 2000, worker="w3"), 0.0, now)
    a.step(0.0, 0.02)
    m = a.state_message()
    assert (m["cmd_worker"], m["cmd_nominal_stamp_ns"], m["cmd_frame_stamp_ns"], m["cmd_rx_ns"]) == (
        "w3", now - 1000, now - 2000, now)
