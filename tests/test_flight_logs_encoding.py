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


class Status(enum.Enum):
    OK = 0


def test_numpy_enum_and_bytes_are_encoded() -> None:
    payload = {"a": np.array([1.0, np.nan, np.inf]), "b": np.float32(0.5), "c": np.int64(3),
               "d": np.array([[1, 2], [3, 4]], dtype=np.int32), "e": Status.OK, "f": b"\x01\xff",
               "g": np.bool_(True), "h": (1, 2)}
    decoded = _no_constants(encode_payload(payload))
    assert decoded == {"a": [1.0, None, None], "b": 0.5, "c": 3, "d": [[1, 2], [3, 4]], "e": "OK",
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
