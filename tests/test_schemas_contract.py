"""Contract tests of the wire format: golden vectors, plain-msgpack interop, validation."""

from __future__ import annotations

import json
import math

import msgpack
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import (
    ALL_MESSAGES,
    MAX_SEGMENTS,
    ChainEstimate,
    PressureCommand,
    SchemaError,
    SegmentEstimate,
    SegmentWires,
    decode,
    decode_as,
    encode,
    keys,
)
from schemas.examples import EXAMPLES as SINGLE_SEGMENT_EXAMPLES
from schemas.golden import expected_path, vector_path
from schemas.golden.arm_examples import ARM_EXAMPLES, SEGMENT_WIRES_KEY

EXAMPLES = {**SINGLE_SEGMENT_EXAMPLES, **ARM_EXAMPLES}
ALL = list(ALL_MESSAGES)


def _concrete(pattern: str) -> str:
    """A key matching ``pattern``: segment 2 for ``segment/*/...``, else "x" for each ``*``."""
    if pattern.startswith("segment/*/"):
        return pattern.replace("*", "2")
    return pattern.replace("*", "x")


KEY_OF = {cls: _concrete(pattern) for pattern, cls in keys.REGISTRY.items()}


def test_every_message_type_has_an_example_and_a_registry_key():
    assert not set(SINGLE_SEGMENT_EXAMPLES) & set(ARM_EXAMPLES)
    assert set(EXAMPLES) == set(ALL_MESSAGES)
    assert set(keys.REGISTRY.values()) == set(ALL_MESSAGES)


@pytest.mark.parametrize("pattern", sorted(keys.REGISTRY))
def test_every_registry_key_has_a_golden_vector(pattern):
    cls = keys.REGISTRY[pattern]
    assert vector_path(cls.__name__).is_file(), f"{pattern}: no golden vector"
    assert expected_path(cls.__name__).is_file()


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_round_trip(cls):
    example = EXAMPLES[cls]
    assert decode(keys.full_key("trunk", KEY_OF[cls]), encode(example)) == example


@pytest.mark.parametrize("pattern", sorted(keys.REGISTRY))
def test_round_trip_on_every_registry_key(pattern):
    cls = keys.REGISTRY[pattern]
    key = keys.full_key("trunk", _concrete(pattern))
    assert decode(key, encode(EXAMPLES[cls])) == EXAMPLES[cls]


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_encoding_matches_golden_bytes(cls):
    assert encode(EXAMPLES[cls]) == vector_path(cls.__name__).read_bytes()


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_golden_bytes_decode_with_plain_msgpack(cls):
    golden = vector_path(cls.__name__).read_bytes()
    expected = json.loads(expected_path(cls.__name__).read_text())
    assert msgpack.unpackb(golden) == expected
    # and a generic writer produces the very same bytes from the plain dict
    assert msgpack.packb(expected) == golden


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_golden_bytes_decode_to_the_example(cls):
    golden = vector_path(cls.__name__).read_bytes()
    assert decode_as(cls, golden) == EXAMPLES[cls]


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_version_default_matches_class_version(cls):
    assert EXAMPLES[cls].v == cls.VERSION


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_unknown_extra_field_still_decodes(cls):
    plain = msgpack.unpackb(encode(EXAMPLES[cls]))
    plain["added_in_a_later_version_m"] = [1.5, "x", {"nested": True}]
    assert decode_as(cls, msgpack.packb(plain)) == EXAMPLES[cls]


def _plain(cls):
    return msgpack.unpackb(encode(EXAMPLES[cls]))


KEY = "softfuse/trunk/imu/tip/raw"


def _raises(data: bytes, key: str = KEY) -> SchemaError:
    with pytest.raises(SchemaError) as info:
        decode(key, data)
    assert info.value.key == key
    return info.value


def test_wrong_type_names_field():
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    raw["t_ns"] = "yesterday"
    err = _raises(msgpack.packb(raw))
    assert err.field == "t_ns" and "Expected `int`, got `str`" in err.problem


def test_missing_field_names_field():
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    del raw["gyro_rps"]
    err = _raises(msgpack.packb(raw))
    assert err.field == "gyro_rps" and "missing" in err.problem


def test_wrong_array_length_names_field():
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    raw["accel_mps2"] = [0.0, 9.8]
    err = _raises(msgpack.packb(raw))
    assert err.field == "accel_mps2" and "length 3" in err.problem


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_float_names_field(bad):
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    raw["gyro_rps"][2] = bad
    err = _raises(msgpack.packb(raw))
    assert err.field == "gyro_rps[2]" and "finite" in err.problem


def test_nonfinite_in_nested_struct_names_path():
    key = "softfuse/trunk/state/estimate"
    raw = msgpack.unpackb(encode(EXAMPLES[keys.message_type(key)]))
    raw["sensors"][1]["nis"] = math.nan
    err = _raises(msgpack.packb(raw), key)
    assert err.field == "sensors[1].nis"


def test_unknown_enum_value_names_field():
    key = "softfuse/trunk/state/estimate"
    raw = msgpack.unpackb(encode(EXAMPLES[keys.message_type(key)]))
    raw["estimator"] = "particle"
    err = _raises(msgpack.packb(raw), key)
    assert err.field == "estimator" and "'particle'" in err.problem


@pytest.mark.parametrize(
    "data", [b"", b"\xc1", b"\x81\xa1v", b"\x81\xa1v\xc1", b"\x81\xa1"],
    ids=["empty", "reserved-byte", "truncated-map", "bad-byte-in-map", "truncated-key"],
)
def test_bytes_that_are_not_msgpack(data):
    err = _raises(data)
    assert err.field == "<message>" and "MessagePack" in err.problem


def test_not_a_map():
    err = _raises(msgpack.packb([1, 2, 3]))
    assert err.field == "<message>" and "object" in err.problem


def test_other_version_is_rejected():
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    raw["v"] = 2
    err = _raises(msgpack.packb(raw))
    assert err.field == "v" and "version" in err.problem


def test_negative_time_rejected():
    raw = _plain(keys.REGISTRY["imu/*/raw"])
    raw["t_ns"] = -1
    assert _raises(msgpack.packb(raw)).field == "t_ns"


def test_unregistered_key():
    err = _raises(encode(EXAMPLES[keys.REGISTRY["imu/angles"]]), "softfuse/trunk/nowhere")
    assert err.field == "<message>" and "no message type" in err.problem


def test_message_on_the_wrong_key_is_rejected():
    data = encode(EXAMPLES[keys.REGISTRY["imu/angles"]])
    with pytest.raises(SchemaError, match="softfuse/trunk/valves/command: field 'pressure_pa'"):
        decode("softfuse/trunk/valves/command", data)


def test_constructing_an_invalid_message_fails():
    cls = keys.REGISTRY["valves/command"]
    with pytest.raises(ValueError, match="finite"):
        cls(t_ns=1, pressure_pa=(0.0, math.nan, 0.0), t_source_ns=0)


def test_key_builders():
    assert keys.full_key("trunk", keys.imu_raw("base")) == "softfuse/trunk/imu/base/raw"
    assert keys.message_type("softfuse/arm2/mocap/tip/pose").__name__ == "MocapPose"
    assert keys.message_type("health/fusion").__name__ == "Health"
    assert keys.relative_key("softfuse/trunk/valves/estop") == "valves/estop"
    assert keys.all_keys("trunk") == "softfuse/trunk/**"
    with pytest.raises(ValueError, match="robot name"):
        keys.full_key("my robot", "imu/angles")
    with pytest.raises(ValueError, match="IMU device"):
        keys.imu_raw("a/b")
    with pytest.raises(KeyError, match="no message type is registered for key"):
        keys.message_type("imu/base/raw/extra")


# ---- an arm of N segments: SegmentWires, ChainEstimate and the segment/{j}/... keys ---------

CHAIN_KEY = keys.full_key("trunk", keys.CHAIN_ESTIMATE)
WIRES_KEY = keys.full_key("trunk", SEGMENT_WIRES_KEY)

#: the single-segment registry before arms existed: every key keeps its type
SINGLE_SEGMENT_KEYS = {
    "imu/*/raw": "ImuRaw", "imu/angles": "ImuAngles", "wire/sample": "WireSample",
    "mocap/*/pose": "MocapPose", "mocap/angle": "MocapAngle", "state/estimate": "StateEstimate",
    "control/reference": "Reference", "valves/command": "PressureCommand",
    "valves/applied": "PressureCommand", "valves/measured": "PressureMeasured",
    "valves/status": "ValveStatus", "valves/estop": "EStop", "health/*": "Health",
    "sim/truth": "SimTruth", "sim/regulators": "PressureCommand",
}


def test_single_segment_keys_keep_their_types():
    for pattern, type_name in SINGLE_SEGMENT_KEYS.items():
        assert keys.REGISTRY[pattern].__name__ == type_name, pattern


def _overlap(a: str, b: str) -> bool:
    """Whether some key matches both registry patterns (``*`` is any one key segment)."""
    pa, pb = a.split("/"), b.split("/")
    return len(pa) == len(pb) and all(x == y or "*" in (x, y) for x, y in zip(pa, pb, strict=True))


def test_no_key_matches_two_registry_patterns():
    patterns = sorted(keys.REGISTRY)
    clashes = [(a, b) for i, a in enumerate(patterns) for b in patterns[i + 1:] if _overlap(a, b)]
    assert clashes == []


@pytest.mark.parametrize("what", keys.SEGMENT_VALVE_KEYS)
def test_segment_valve_keys_carry_their_single_segment_twins_type(what):
    for j in range(1, MAX_SEGMENTS + 1):
        key = keys.segment_valves(j, what)
        assert key == f"segment/{j}/valves/{what}"
        assert keys.message_type(key) is keys.message_type(f"valves/{what}")
        assert keys.segment_of(key) == j


def test_segment_key_builders():
    assert [keys.segment_wire(j) for j in (1, 4)] == ["segment/1/wire", "segment/4/wire"]
    assert keys.message_type(keys.segment_wire(3)) is SegmentWires
    assert keys.message_type(CHAIN_KEY) is ChainEstimate
    assert keys.segment_of("softfuse/arm3/segment/3/wire") == 3
    assert keys.segment_of("segment/1/valves/estop") == 1
    assert keys.segment_of("valves/estop") is None
    assert keys.segment_of(keys.CHAIN_ESTIMATE) is None
    # an arm's IMUs stay on imu/{device}/raw
    assert keys.message_type(keys.imu_raw("end3")).__name__ == "ImuRaw"


@pytest.mark.parametrize("j", [0, 5, -1, True, 2.0, "2", None])
def test_segment_key_builders_reject_bad_segment_numbers(j):
    with pytest.raises(ValueError, match="segment number"):
        keys.segment_wire(j)
    with pytest.raises(ValueError, match="segment number"):
        keys.segment_valves(j, "command")


def test_segment_valves_rejects_an_unknown_key():
    with pytest.raises(ValueError, match="unknown valves key 'open'.*command, applied"):
        keys.segment_valves(1, "open")


@pytest.mark.parametrize("key", ["segment/0/wire", "segment/5/wire", "segment/x/valves/status",
                                 "segment/02/wire", "segment/+2/wire", "segment/*/wire"])
def test_keys_of_segments_outside_one_to_four_have_no_type(key):
    with pytest.raises(ValueError, match=r"segment/\{j\}/\.\.\. key with j in 1\.\.4"):
        keys.segment_of(key)
    says = "with wildcards" if "*" in key else "segment must be one of 1, 2, 3, 4"
    with pytest.raises(KeyError, match=says):
        keys.message_type(key)
    err = _raises(encode(ARM_EXAMPLES[SegmentWires]), keys.full_key("trunk", key))
    assert err.field == "<message>" and ("with wildcards" if "*" in key
                                         else "no message type") in err.problem


def test_segment_of_rejects_a_bare_segment_key():
    for key in ("segment", "segment/2"):
        with pytest.raises(ValueError, match="not a segment"):
            keys.segment_of(key)


def test_segment_wires_that_disagree_with_their_key_are_found():
    wires = ARM_EXAMPLES[SegmentWires]
    assert keys.key_disagreement(WIRES_KEY, wires) is None
    field, problem = keys.key_disagreement(keys.full_key("trunk", keys.segment_wire(3)), wires)
    assert field == "segment"
    assert f"segment {wires.segment}" in problem and "key's segment 3" in problem
    assert keys.key_disagreement(keys.imu_raw("x"), wires)[0] == "segment"
    assert keys.key_disagreement(CHAIN_KEY, ARM_EXAMPLES[ChainEstimate]) is None


def test_decode_rejects_segment_wires_on_another_segments_key():
    raw = _plain(SegmentWires)
    raw["segment"] = 1
    key = keys.full_key("trunk", keys.segment_wire(4))
    err = _raises(msgpack.packb(raw), key)
    assert err.field == "segment" and "segment 1" in err.problem and "segment 4" in err.problem


@pytest.mark.parametrize("segment", [0, 5])
def test_segment_wires_segment_outside_one_to_four_is_rejected(segment):
    raw = _plain(SegmentWires)
    raw["segment"] = segment
    err = _raises(msgpack.packb(raw), WIRES_KEY)
    assert err.field == "segment" and ("<= 4" in err.problem or ">= 1" in err.problem)


@pytest.mark.parametrize(("field", "length"), [("lengths_m", 2), ("lengths_m", 4),
                                               ("raw_codes", 2)])
def test_segment_wires_wrong_array_length_names_field(field, length):
    raw = _plain(SegmentWires)
    raw[field] = [1] * length
    err = _raises(msgpack.packb(raw), WIRES_KEY)
    assert err.field == field and "length 3" in err.problem


def test_segment_wires_nonfinite_length_names_field():
    raw = _plain(SegmentWires)
    raw["lengths_m"][1] = math.inf
    err = _raises(msgpack.packb(raw), WIRES_KEY)
    assert err.field == "lengths_m[1]" and "finite" in err.problem


@pytest.mark.parametrize(("n", "bound"), [(0, ">= 1"), (MAX_SEGMENTS + 1, "<= 4")])
def test_chain_estimate_needs_one_to_four_segments(n, bound):
    raw = _plain(ChainEstimate)
    raw["segments"] = [raw["segments"][0]] * n
    err = _raises(msgpack.packb(raw), CHAIN_KEY)
    assert err.field == "segments" and bound in err.problem


@pytest.mark.parametrize("n", range(1, MAX_SEGMENTS + 1))
def test_chain_estimate_of_every_arm_size_round_trips(n):
    example = ARM_EXAMPLES[ChainEstimate]
    segments = [example.segments[i % len(example.segments)] for i in range(n)]
    message = msgspec.structs.replace(example, segments=segments)
    assert decode(CHAIN_KEY, encode(message)) == message
    assert len(msgpack.unpackb(encode(message))["segments"]) == n


@pytest.mark.parametrize(("path", "bad"), [(("direction_rad",), math.nan),
                                           (("covariance_rad2", 1), math.inf),
                                           (("mount_yaw_rad",), -math.inf)])
def test_nonfinite_in_a_segment_names_path(path, bad):
    raw = _plain(ChainEstimate)
    target = raw["segments"][2]
    if len(path) == 1:
        target[path[0]] = bad
        expected = f"segments[2].{path[0]}"
    else:
        target[path[0]][path[1]] = bad
        expected = f"segments[2].{path[0]}[{path[1]}]"
    err = _raises(msgpack.packb(raw), CHAIN_KEY)
    assert err.field == expected and "finite" in err.problem


@pytest.mark.parametrize(("field", "length"), [("tip_position_m", 2),
                                               ("segments[1].covariance_rad2", 3)])
def test_chain_estimate_wrong_array_length_names_field(field, length):
    raw = _plain(ChainEstimate)
    if field.startswith("segments"):
        raw["segments"][1]["covariance_rad2"] = [0.0] * length
    else:
        raw[field] = [0.0] * length
    err = _raises(msgpack.packb(raw), CHAIN_KEY)
    assert err.field == field and "length" in err.problem


def test_chain_estimate_segment_missing_a_field_names_path():
    raw = _plain(ChainEstimate)
    del raw["segments"][0]["bend_sigma_rad"]
    err = _raises(msgpack.packb(raw), CHAIN_KEY)
    assert err.field == "segments[0].bend_sigma_rad" and "missing" in err.problem


def test_constructing_a_nonfinite_segment_fails():
    fields = msgspec.structs.asdict(ARM_EXAMPLES[ChainEstimate].segments[0])
    fields["bend_y_rad"] = math.nan
    with pytest.raises(ValueError, match="finite.*bend_y_rad"):
        SegmentEstimate(**fields)


@pytest.mark.parametrize("cls", [SegmentWires, ChainEstimate], ids=lambda c: c.__name__)
@pytest.mark.parametrize("version", [0, 2])
def test_arm_messages_of_another_version_are_rejected(cls, version):
    raw = _plain(cls)
    raw["v"] = version
    err = _raises(msgpack.packb(raw), keys.full_key("trunk", KEY_OF[cls]))
    assert err.field == "v" and "version" in err.problem


def test_t_published_ns_is_optional():
    raw = _plain(ChainEstimate)
    del raw["t_published_ns"]
    assert decode(CHAIN_KEY, msgpack.packb(raw)).t_published_ns == 0


def test_arm_example_segments_are_self_consistent():
    for seg in ARM_EXAMPLES[ChainEstimate].segments:
        assert seg.bend_rad == pytest.approx(math.hypot(seg.bend_x_rad, seg.bend_y_rad), abs=1e-15)
        assert seg.direction_rad == pytest.approx(math.atan2(seg.bend_y_rad, seg.bend_x_rad),
                                                  abs=1e-15)
        assert -math.pi < seg.direction_rad <= math.pi
        assert 0.0 <= seg.direction_sigma_rad <= math.pi


# ---- property tests -----------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)


def _strategy(info: msgspec.inspect.Type) -> st.SearchStrategy:
    """A hypothesis strategy for one msgspec type, honouring its constraints."""
    i = msgspec.inspect
    if isinstance(info, i.FloatType):
        return finite
    if isinstance(info, i.BoolType):
        return st.booleans()
    if isinstance(info, i.IntType):
        lo = info.ge if info.ge is not None else -(2**63)
        hi = info.le if info.le is not None else 2**64 - 1
        return st.integers(min_value=lo, max_value=hi)
    if isinstance(info, i.StrType):
        return st.text(min_size=info.min_length or 0, max_size=info.max_length or 40)
    if isinstance(info, i.EnumType):
        return st.sampled_from(list(info.cls))
    if isinstance(info, i.TupleType):
        return st.tuples(*(_strategy(t) for t in info.item_types))
    if isinstance(info, i.ListType):
        return st.lists(_strategy(info.item_type), min_size=info.min_length or 0,
                        max_size=4 if info.max_length is None else info.max_length)
    if isinstance(info, i.DictType):
        return st.dictionaries(_strategy(info.key_type), _strategy(info.value_type), max_size=4)
    if isinstance(info, i.StructType):
        fields = {
            f.name: _strategy(f.type) for f in info.fields if f.name != "v"
        }
        return st.builds(info.cls, **fields)
    raise NotImplementedError(f"no strategy for {info!r}")


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_property_decode_encode_round_trip(cls, data):
    message = data.draw(_strategy(msgspec.inspect.type_info(cls)))
    encoded = encode(message)
    assert decode_as(cls, encoded) == message
    # a generic MessagePack writer given the same plain dict writes the very same bytes
    assert msgpack.packb(msgspec.to_builtins(message)) == encoded


@pytest.mark.parametrize("key", ["softfuse/**/valves/command", "softfuse/*/valves/command",
                                 "softfuse/trunk/segment/*/valves/command",
                                 "softfuse/**/segment/1/valves/command",
                                 "softfuse/trunk/valves/comm$*"])
def test_a_sample_on_a_wildcard_key_is_not_a_message(key):
    """A put on a key expression reaches every subscriber it intersects, past access-control
    rules that name the concrete pattern: such a sample is refused, whatever it carries."""
    with pytest.raises(SchemaError, match="wildcards"):
        decode(key, encode(EXAMPLES[PressureCommand]))
