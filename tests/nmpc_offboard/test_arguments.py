"""nmpc_offboard.arguments: the ``--foxglove [HOST:]PORT`` endpoint."""

from __future__ import annotations

import pytest

from nmpc_offboard.arguments import OneLineArgumentParser, UsageError, add_foxglove_option, parse_endpoint


@pytest.mark.parametrize(("text", "endpoint"), [
    ("8765", ("127.0.0.1", 8765)),  # loopback unless a host is given
    ("0.0.0.0:9000", ("0.0.0.0", 9000)),
    ("localhost:1", ("localhost", 1)),
    ("[::1]:8765", ("::1", 8765)),
    ("0", ("127.0.0.1", 0)),  # any free port
])
def test_an_endpoint_is_host_and_port_with_loopback_by_default(text, endpoint):
    assert parse_endpoint(text) == endpoint


@pytest.mark.parametrize("text", ["", "abc", ":8765", "host:", "h:70000", "h:-1", "::1:8765", "[::1]"])
def test_a_bad_endpoint_says_what_is_expected(text):
    with pytest.raises(UsageError, match=r"expected \[HOST:\]PORT"):
        parse_endpoint(text)


def test_the_option_alone_means_the_default_endpoint_and_a_bad_one_is_a_usage_error():
    p = OneLineArgumentParser(prog="t")
    add_foxglove_option(p, "it", wait=True)
    assert p.parse_args([]).foxglove is None
    assert p.parse_args(["--foxglove"]).foxglove == ("127.0.0.1", 8765)
    assert p.parse_args(["--foxglove", "9"]).foxglove == ("127.0.0.1", 9)
    assert p.parse_args(["--foxglove-wait", "2.5"]).foxglove_wait == 2.5
    with pytest.raises(UsageError, match="--foxglove"):
        p.parse_args(["--foxglove", "x:y"])
    with pytest.raises(UsageError, match="--foxglove-wait"):
        p.parse_args(["--foxglove-wait", "-1"])
