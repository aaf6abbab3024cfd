"""Laws of the typed wire messages (revisor.messages): round trip, strict rejection naming the field."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revisor import contract
from revisor.errors import InputError
from revisor.messages import (
    MAX_PAYLOAD_BYTES,
    ArrayHeader,
    LimitsMsg,
    ModeCommand,
    Nominal,
    NominalEcho,
    Revised,
    SimControl,
    State,
    WorkerStatus,
    decode,
    encode,
)

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-3, 1e4, allow_nan=False)
angle = st.floats(-1.5, 1.5, allow_nan=False)
stamp = st.integers(0, (1 << 63) - 1)
count = st.integers(0, 1 << 40)
name = st.text(min_size=1, max_size=12)
maybe = st.one_of  # readability: maybe(st.none(), x)
polygon = st.lists(st.tuples(finite, finite), min_size=3, max_size=6)

envelope = {"id": maybe(st.none(), name), "stamp_ns": maybe(st.none(), stamp), "seq": maybe(st.none(), count)}
limits = st.builds(LimitsMsg, accel_min_mps2=st.floats(-20, -1e-3), accel_max_mps2=st.floats(1e-3, 20),
                   steer_max_rad=st.floats(1e-3, 1.49))
states = st.builds(State, x_m=finite, y_m=finite, yaw_rad=finite, speed_mps=finite, length_m=positive,
                   width_m=positive, wheelbase_m=positive, accel_mps2=finite, steer_rad=finite,
                   watchdog=st.booleans(), paused=st.booleans(), planner=maybe(st.none(), name),
                   lane=maybe(st.none(), name), role=maybe(st.none(), name),
                   limits=maybe(st.none(), limits), extras=maybe(st.none(), st.lists(polygon, max_size=3)),
                   **envelope)
nominals = st.builds(Nominal, accel_mps2=finite, steer_rad=angle, **envelope)
reviseds = st.builds(Revised, accel_mps2=finite, steer_rad=finite,
                     status=st.sampled_from(["passthrough", "revised", "fallback"]),
                     reason=maybe(st.none(), st.text(max_size=30)), barriers=st.lists(finite, max_size=5),
                     road_barriers=st.lists(finite, max_size=2), min_h=maybe(st.none(), finite),
                     active=st.lists(name, max_size=3), mode=st.sampled_from(contract.MODES),
                     solve_us=maybe(st.none(), st.floats(0, 1e6)), perception_stamp_ns=maybe(st.none(),
                                                                                             stamp),
                     scene_seq=maybe(st.none(), count), nominal_seq=maybe(st.none(), count),
                     nominal=maybe(st.none(), st.builds(NominalEcho, accel_mps2=finite, steer_rad=finite)),
                     worker=maybe(st.none(), name), **envelope)
modes = st.builds(ModeCommand, mode=st.sampled_from(contract.MODES), **envelope)
sims = st.one_of(st.builds(SimControl, command=st.sampled_from(["pause", "resume"]), **envelope),
                 st.builds(SimControl, command=st.just("disturb"), vehicle=name,
                           kind=st.sampled_from(["brake", "cut_in", "swerve"]), **envelope))
statuses = st.builds(WorkerStatus, mode=st.sampled_from(contract.MODES), shard=name, vehicles=count,
                     cycles=count, commands=count, rejected=count, fallback=count, last_cycle_us=count,
                     **envelope)


@st.composite
def headers(draw):
    rows = draw(st.integers(0, 5))
    return ArrayHeader(schema=1, dtype="<f8", shape=[rows, 8], stamp_ns=draw(stamp), seq=draw(count),
                       camera=draw(maybe(st.none(), name)), labels=draw(st.lists(name, min_size=rows,
                                                                                 max_size=rows)),
                       resolution_m=draw(maybe(st.none(), positive)))


@settings(max_examples=150, deadline=None)
@given(msg=st.one_of(states, nominals, reviseds, modes, sims, statuses, headers()))
def test_every_message_survives_a_round_trip(msg):
    assert decode(encode(msg), type(msg)) == msg


@settings(max_examples=60, deadline=None)
@given(msg=states)
def test_a_state_decodes_from_the_documented_json_fields(msg):
    """Outside code that writes plain JSON with the documented names gets the same message."""
    as_json = json.dumps(json.loads(encode(msg))).encode()
    assert decode(as_json, State) == msg


def _state(**over):
    base = {"id": "v0", "stamp_ns": 1, "seq": 1, "schema": 1, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0,
            "speed_mps": 1.0, "length_m": 0.45, "width_m": 0.18, "wheelbase_m": 0.27}
    base.update(over)
    return json.dumps(base).encode()


@pytest.mark.parametrize(("payload", "field"), [
    (_state(x_m="fast"), "$.x_m"),
    (_state(speed_mps=1e308), "$.speed_mps"),
    (b'{"x_m": 1' + b"0" * 400 + b', "y_m": 0}', "$.x_m"),
    (_state(length_m=0.0), "$.length_m"),
    (_state(limits={"accel_min_mps2": 1.0, "accel_max_mps2": 2.0, "steer_max_rad": 0.5}), "accel_min_mps2"),
    (_state(extras=[[[0, 0], [1, 0]]]), "$.extras[0]"),
    (_state(schema=2), "schema"),
    (_state(wheelbase_m=None), "$.wheelbase_m"),
])
def test_a_bad_state_is_rejected_naming_the_field(payload, field):
    with pytest.raises(InputError, match=field.replace("$", r"\$").replace("[", r"\[")):
        decode(payload, State)


def test_missing_fields_nan_nesting_and_size_are_rejected_not_crashes():
    with pytest.raises(InputError, match="accel_mps2"):
        decode(b'{"steer_rad": 0.1}', Nominal)
    with pytest.raises(InputError):
        decode(b'{"accel_mps2": NaN, "steer_rad": 0}', Nominal)
    with pytest.raises(InputError, match="steer_rad"):
        decode(b'{"accel_mps2": 0, "steer_rad": 1.6}', Nominal)  # beyond +-pi/2
    with pytest.raises(InputError):
        decode(b"[" * 100_000, State)
    with pytest.raises(InputError):
        decode(b'{"mode": "' + b"x" * (MAX_PAYLOAD_BYTES + 1) + b'"}', ModeCommand)
    with pytest.raises(InputError, match="mode"):
        decode(b'{"mode": "fast"}', ModeCommand)
    with pytest.raises(InputError, match="vehicle"):
        decode(b'{"command": "disturb"}', SimControl)
    with pytest.raises(InputError, match="labels"):
        decode(b'{"schema": 1, "dtype": "<f8", "shape": [2, 8], "labels": ["a"]}', ArrayHeader)


def test_unknown_fields_are_ignored_for_outside_planners():
    msg = decode(b'{"accel_mps2": 1.0, "steer_rad": 0.0, "my_planner_debug": {"x": [1, 2]}}', Nominal)
    assert msg.accel_mps2 == 1.0 and msg.schema == 1


def test_encode_refuses_nan():
    with pytest.raises(InputError, match="nan"):
        encode(NominalEcho(accel_mps2=math.nan, steer_rad=0.0))
    with pytest.raises(InputError, match=r"\$.barriers\[1\]"):
        encode({"barriers": [1.0, math.inf]})
