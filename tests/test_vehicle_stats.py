"""A vehicle process's timing samples are bounded: none without ``--stats-out``, at most ``MAX_SAMPLES`` per
series with it (it used to keep every command's sample, growing 1.7-2.5 MB/min). Pure: no network."""

from __future__ import annotations

from vehicle_agents.process import MAX_SAMPLES, VehicleStats


def test_samples_are_kept_only_when_asked_and_never_beyond_the_bound() -> None:
    off, on = VehicleStats(keep_samples=False), VehicleStats(keep_samples=True)
    for k in range(MAX_SAMPLES + 500):
        for s in (off, on):
            s.e2e_ms.append(1.0)
            s.nominal_ms.append(2.0)
            s.rx_s.append(float(k))
    assert (len(off.e2e_ms), len(off.nominal_ms), len(off.rx_s)) == (0, 0, 0)
    assert (len(on.e2e_ms), len(on.nominal_ms), len(on.rx_s)) == (MAX_SAMPLES,) * 3
    d = on.as_dict()
    assert d["rx_s"][-1] == MAX_SAMPLES + 499 and len(d["e2e_ms"]) == MAX_SAMPLES  # the newest kept
