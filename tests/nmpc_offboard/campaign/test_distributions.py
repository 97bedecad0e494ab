"""Distributions: every draw stays inside the support the spec was checked against."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.campaign.distributions import Distribution, parse_distribution
from nmpc_offboard.errors import ParamsError


@pytest.mark.parametrize(("text", "nominal", "support"), [
    (0.7, 1.0, (0.7, 0.7)),
    ({"uniform": [0.5, 0.8]}, 1.0, (0.5, 0.8)),
    ({"normal": [1.0, 0.1]}, 1.0, (0.7, 1.3)),
    ({"relative": 0.2}, 0.65, (0.52, 0.78)),
    ({"choice": [1, 2, 4]}, 1.0, (1.0, 4.0)),
])
def test_draws_lie_in_the_support(text: object, nominal: float, support: tuple[float, float]):
    dist = parse_distribution("q", text)
    lo, hi = dist.support(nominal)
    assert (lo, hi) == pytest.approx(support)
    rng = np.random.default_rng(3)
    draws = np.array([dist.draw(rng, nominal) for _ in range(2000)])
    assert np.all((draws >= lo) & (draws <= hi))
    if hi > lo:
        assert draws.std() > 0.1 * (hi - lo)  # they do spread


def test_choice_draws_only_its_values():
    dist = parse_distribution("rotor", {"choice": [1, 3]})
    rng = np.random.default_rng(0)
    assert {dist.draw(rng) for _ in range(100)} == {1.0, 3.0}


def test_a_fixed_value_has_no_spread():
    assert parse_distribution("q", 2.0).is_fixed() and parse_distribution("q", {"relative": 0.0}).is_fixed()
    assert not parse_distribution("q", {"uniform": [1, 2]}).is_fixed()


@pytest.mark.parametrize("text", [{"uniform": [1]}, {"normal": [1, -1]}, {"choice": []}, "big",
                                  {"uniform": [0, 1], "normal": [0, 1]}, {"fixed": [float("nan")]}])
def test_malformed_distributions_are_refused(text: object):
    with pytest.raises(ParamsError, match="'q'"):
        parse_distribution("q", text)


def test_an_unknown_kind_is_refused_by_the_dataclass_too():
    with pytest.raises(ParamsError, match="one of fixed, uniform"):
        Distribution("beta", (1.0, 2.0), "q")
