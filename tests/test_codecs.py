"""The hot-path JSON encoder (``revisor.contract.encode_json``, msgspec with a strict fallback): the same
JSON as the standard library's, and a NaN or infinity anywhere is still refused (pure, no network)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revisor import contract

leaves = st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=False,
                                                                                     allow_infinity=False) \
    | st.text(max_size=20)
values = st.recursive(leaves, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8),
                                                                                       kids, max_size=4),
                      max_leaves=20)


@settings(max_examples=120, deadline=None)
@given(msg=st.dictionaries(st.text(max_size=8), values, max_size=8))
def test_encode_json_is_the_standard_librarys_json(msg):
    out = contract.encode_json(msg)
    assert json.loads(out) == json.loads(json.dumps(msg, allow_nan=False))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_nan_or_infinity_anywhere_is_refused(bad):
    for msg in ({"accel_mps2": bad}, {"barriers": [1.0, bad]},
                {"nominal": {"steer_rad": bad}, "reason": None}):
        with pytest.raises(ValueError):
            contract.encode_json(msg)


def test_a_revised_command_encodes_byte_for_byte_as_before():
    body = {"barriers": [3.2, 5.1], "road_barriers": [0.5, 1.2], "min_h": 3.2, "accel_mps2": -0.3125,
            "steer_rad": 0.014140750209904736, "status": "revised", "active": ["obstacle:0"], "mode": "full",
            "solve_us": 55.3, "perception_stamp_ns": 1797347308757904067, "nominal": {"accel_mps2": 1.5,
                                                                                     "steer_rad": 0.0},
            "worker": "0of1", "schema": 1, "stamp_ns": 1797347308757906867, "seq": 5, "id": "v12"}
    assert contract.encode_json(body) == json.dumps(body, separators=(",", ":")).encode()


def test_the_finite_walk_sees_every_number_wherever_it_is():
    """``_all_finite``'s flat-dict fast path (a state: ~30 fields, several None) misses nothing nested,
    and numpy scalars are judged by value like floats."""
    import numpy as np

    state = {"x_m": 1.0, "lane": "outer", "watchdog": False, "seq": 3, "cmd_worker": None,
             "limits": {"accel_min_mps2": -6.0}, "extras": [[[0.1, 0.2], [0.3, 0.4]]]}
    assert contract._all_finite(state)
    for where in (("x_m",), ("limits", "accel_min_mps2"), ("extras", 0, 1, 0)):
        for bad in (math.nan, math.inf, np.float64(math.nan), np.float64(-math.inf)):
            msg = json.loads(json.dumps(state))
            holder = msg
            for k in where[:-1]:
                holder = holder[k]
            holder[where[-1]] = bad
            assert not contract._all_finite(msg), (where, bad)
            with pytest.raises(ValueError):
                contract.encode_json(msg)
    assert contract._all_finite({"a": np.float64(2.5), "b": (1.0, [np.int64(3)]), "c": True})
