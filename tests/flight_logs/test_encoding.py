"""JSON encoding of payloads: the fast path and the converting path agree; NaN never escapes."""

from __future__ import annotations

import enum
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight_logs.encoding import (
    encode_json,
    encode_payload,
    metadata_value,
    ns_from_stamp,
    stamp_from_ns,
    to_json_value,
)
from flight_logs.errors import PayloadError
from flight_logs.schemas import derive_schema

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
leaves = st.one_of(st.none(), st.booleans(), st.integers(-2**60, 2**60), floats, st.text(max_size=5))
payloads = st.recursive(
    leaves,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=4), inner, max_size=4)),
    max_leaves=20)


def _no_constants(text: bytes) -> object:
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} leaked into JSON"))


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(max_size=4), payloads, max_size=5))
def test_fast_path_equals_converting_path_and_has_no_nan(payload: dict) -> None:
    fast = encode_payload(payload)
    slow = encode_json(to_json_value(payload))
    assert _no_constants(fast) == _no_constants(slow)


# Decoded MAVLink messages: flat fields of numbers (NaN, ±inf, ±1e308, -0.0 and ints beyond
# 2^64 included), strings, and lists of numbers; plus the odd nested or NumPy value.
special_floats = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -1e308,
                                  5e-324, -0.0, 0.0])
numbers = st.one_of(floats, special_floats, st.integers(-2**70, 2**70))
flat_values = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=6),
                        st.lists(numbers, max_size=25),
                        st.lists(st.one_of(numbers, st.booleans()), max_size=4),
                        st.just({"sec": 1, "nsec": 2}), st.just(np.array([1.0, np.nan])),
                        st.just(np.float64(np.inf)))
flat_payloads = st.dictionaries(st.text(max_size=8), flat_values, max_size=12)


@settings(max_examples=300, deadline=None)
@given(flat_payloads)
def test_orjson_path_is_the_converting_path_value_for_value(payload: dict) -> None:
    """Same values (orjson prints some floats in another form, e.g. 0.00001 for 1e-05), and
    ints beyond 64 bits, which orjson refuses, still come out exactly."""
    slow = encode_json(to_json_value(payload))
    assert _no_constants(encode_payload(payload)) == _no_constants(slow)


def test_nan_becomes_null_and_what_orjson_refuses_falls_back() -> None:
    odometry = {"x": 1.0, "q": [1.0, 0.0, 0.0, 0.0], "pose_covariance": [float("nan")] * 21,
                "n": 2**70, "stamp": {"sec": 1, "nsec": 5}}
    assert _no_constants(encode_payload(odometry)) == {
        "x": 1.0, "q": [1.0, 0.0, 0.0, 0.0], "pose_covariance": [None] * 21, "n": 2**70,
        "stamp": {"sec": 1, "nsec": 5}}
    assert encode_payload({"x": 1.5, "l": [1, 2.5], "s": "t"}) == b'{"x":1.5,"l":[1,2.5],"s":"t"}'
    assert _no_constants(encode_payload({1: float("-inf")})) == {"1": None}  # non-str key


def test_float32_keeps_its_double_value() -> None:
    """NumPy float32 is written as the double it is (0.10000000149011612), not as "0.1"."""
    assert json.loads(encode_payload({"f": np.float32(0.1), "a": np.array([0.1], np.float32)})) \
        == {"f": float(np.float32(0.1)), "a": [float(np.float32(0.1))]}


class Status(enum.Enum):
    OK = 0


def test_numpy_enum_and_bytes_are_encoded() -> None:
    payload = {"a": np.array([1.0, np.nan, np.inf]), "b": np.float32(0.5), "c": np.int64(3),
               "d": np.array([[1, 2], [3, 4]], dtype=np.int32), "e": Status.OK, "f": b"\x01\xff",
               "g": np.bool_(True), "h": (1, 2)}
    decoded = _no_constants(encode_payload(payload))
    assert decoded == {"a": [1.0, None, None], "b": 0.5, "c": 3, "d": [[1, 2], [3, 4]], "e": 0,
                       "f": "01ff", "g": True, "h": [1, 2]}


def test_encoded_bytes_are_a_snapshot_of_mutable_arrays() -> None:
    x = np.zeros(3)
    data = encode_payload({"x": x})
    x[:] = 7.0
    assert json.loads(data) == {"x": [0.0, 0.0, 0.0]}


def test_unencodable_values_raise_payload_error() -> None:
    with pytest.raises(PayloadError, match="cannot encode a object"):
        encode_payload({"o": object()})


@pytest.mark.parametrize("t_ns", [0, 1, 999_999_999, 1_000_000_000, 1_797_166_940_853_189_990, 2**64 - 1])
def test_stamps_round_trip_exactly(t_ns: int) -> None:
    stamp = stamp_from_ns(t_ns)
    assert 0 <= stamp["nsec"] < 10**9 and ns_from_stamp(stamp) == t_ns


def test_metadata_values_are_strings_with_nested_values_as_json() -> None:
    assert metadata_value("s") == "s"
    assert metadata_value(3) == "3" and metadata_value(True) == "true" and metadata_value(1.5) == "1.5"
    assert json.loads(metadata_value({"a": [1, float("nan")]})) == {"a": [1, None]}


def test_derived_schema_accepts_later_messages_with_nulls() -> None:
    import jsonschema

    first = to_json_value({"stamp": {"sec": 1, "nsec": 2}, "v": 1.0, "n": None, "l": [1.0, 2.0],
                           "s": "x", "b": False})
    schema = derive_schema(first, "t")
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate({"stamp": {"sec": 3, "nsec": 4}, "v": None, "n": 5.0, "l": [None], "s": "y",
                         "b": True}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"stamp": {"sec": -1, "nsec": 0}}, schema)
    assert schema["title"] == "t"
