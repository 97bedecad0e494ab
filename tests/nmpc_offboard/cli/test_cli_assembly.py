"""Tests of the estimator ``fly`` builds (nmpc_offboard.cli.assembly): its process model follows
the output mode unless ``--inner-loop`` says otherwise.
"""

from __future__ import annotations

import argparse

import pytest

from nmpc_offboard.cli.assembly import INNER_LOOP_OF_OUTPUT, build_estimator
from nmpc_offboard.cli.fly import add_fly_arguments
from nmpc_offboard.control.output import OUTPUT_MODES
from nmpc_offboard.estimation.config import INNER_LOOPS
from nmpc_offboard.params import VehicleParams


def _fly_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_fly_arguments(parser)
    return parser.parse_args(list(argv))


def test_every_output_mode_has_a_process_model():
    assert set(INNER_LOOP_OF_OUTPUT) == set(OUTPUT_MODES)
    assert set(INNER_LOOP_OF_OUTPUT.values()) <= set(INNER_LOOPS)


@pytest.mark.parametrize(("argv", "inner_loop", "tau_s"), [
    (("--output", "rotors"), "rotors", 0.04),
    (("--output", "thrust-torque"), "rotors", 0.04),
    (("--output", "rates"), "rates", 0.04),
    (("--output", "rates", "--inner-loop", "hold"), "hold", 0.04),
    (("--output", "rates", "--rate-time-constant", "0.07"), "rates", 0.07),
    (("--output", "rotors", "--inner-loop", "rates"), "rates", 0.04),
])
def test_the_ekf_integrates_what_the_vehicle_applies_in_each_output_mode(argv, inner_loop, tau_s):
    config = build_estimator(_fly_args(*argv), VehicleParams()).ekf.config
    assert (config.inner_loop, config.rate_time_constant_s) == (inner_loop, tau_s)


def test_options_without_an_inner_loop_choose_by_the_output_mode():
    args = _fly_args("--output", "rates")
    del args.inner_loop, args.rate_time_constant
    assert build_estimator(args, VehicleParams()).ekf.config.inner_loop == "rates"


def test_arm_timeout_reaches_the_loop_and_defaults_to_90_s():
    from nmpc_offboard.arguments import UsageError
    from nmpc_offboard.cli.assembly import check_fly_args, offboard_config
    from nmpc_offboard.reference import hover_reference

    reference = hover_reference()
    assert offboard_config(_fly_args(), reference).arm_timeout_s == 90.0
    assert offboard_config(_fly_args("--arm-timeout", "30"), reference).arm_timeout_s == 30.0
    with pytest.raises(UsageError, match="--arm-timeout -1.0: expected a number > 0"):
        check_fly_args(_fly_args("--arm-timeout", "-1"))
