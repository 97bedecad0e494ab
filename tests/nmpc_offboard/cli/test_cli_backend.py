"""``--backend`` on fly, demo and simulate: defaults, choices, and what a replay rebuilds."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from nmpc_offboard.cli import build_parser, main
from nmpc_offboard.cli.assembly import fly_backend
from nmpc_offboard.cli.replay import LEGACY_BACKEND, fly_options
from nmpc_offboard.control.ocp import BACKENDS, FLY_BACKEND


def test_flying_defaults_to_rti_c_and_simulate_to_ipopt():
    parser = build_parser()
    assert FLY_BACKEND == "rti-c" and FLY_BACKEND in BACKENDS
    fly_args = parser.parse_args(["fly", "--udp", "127.0.0.1:14550"])
    assert fly_backend(fly_args) == "rti-c"
    # a declared motor fault flies rti-c too, unless another backend is asked for
    faulted = parser.parse_args(["fly", "--udp", "127.0.0.1:14550", "--motor-fault", "5:3:0.75"])
    assert fly_backend(faulted) == "rti-c"
    asked = parser.parse_args(["fly", "--udp", "127.0.0.1:14550", "--motor-fault", "5:3:0.75",
                               "--backend", "ipopt"])
    assert fly_backend(asked) == "ipopt"
    assert fly_backend(SimpleNamespace(backend=None)) == "rti-c"  # a replayed log without one
    assert parser.parse_args(["demo"]).backend == "rti-c"
    assert parser.parse_args(["simulate"]).backend == "ipopt"
    for name in BACKENDS:
        assert parser.parse_args(["demo", "--backend", name]).backend == name


def test_unknown_backend_is_one_line_and_exit_2(capsys):
    assert main(["simulate", "--backend", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--backend" in err and "rti-c" in err


def test_simulate_flies_the_chosen_backend(capsys):
    assert main(["simulate", "--backend", "rti", "--duration", "0.5", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["steps"] == 5 and s["fallbacks"] == 0


@pytest.mark.parametrize(("recorded", "expected"), [({}, LEGACY_BACKEND), ({"backend": "rti"}, "rti")])
def test_replay_rebuilds_the_recorded_backend_and_ipopt_for_older_logs(recorded, expected):
    # Logs from before --backend flew NmpcConfig's default (IPOPT): the option's default
    # (rti-c) would not reproduce them.
    ns, _ignored = fly_options(SimpleNamespace(config={"horizon": 10, **recorded}))
    assert ns.backend == expected


def test_replay_of_a_log_without_angular_noise_uses_the_estimator_default_of_then():
    from nmpc_offboard.estimation.config import EstimatorConfig

    ns, _ = fly_options(SimpleNamespace(config={"horizon": 10}))
    assert ns.angular_noise == EstimatorConfig().angular_accel_var_rad2_s4
    ns, _ = fly_options(SimpleNamespace(config={"horizon": 10, "angular_noise": 0.5}))
    assert ns.angular_noise == 0.5


def test_build_log_goes_to_stderr_and_still_propagates(capsys):
    """The CLI shows code generation's messages; pytest's caplog (the root logger) still sees them."""
    import logging

    from nmpc_offboard.cli import show_build_log

    log = logging.getLogger("nmpc_offboard.control.solvers")
    before = list(log.handlers)
    try:
        show_build_log()
        added = [h for h in log.handlers if h not in before]
        log.warning("compiling test_step")
        assert log.propagate
        assert added or before  # a handler is there (ours, or one set up earlier)
        if added:
            assert "nmpc-offboard: compiling test_step" in capsys.readouterr().err
    finally:
        for h in [h for h in log.handlers if h not in before]:
            log.removeHandler(h)


def test_flying_has_a_tilt_limit_and_slew_weight_by_default_and_can_fly_the_papers_problem():
    from nmpc_offboard.cli.assembly import build_controller
    from nmpc_offboard.cli.fly import FLY_MAX_TILT_RAD, FLY_SLEW_WEIGHT
    from nmpc_offboard.control.ocp import NmpcConfig

    parser = build_parser()
    assert 0.4 <= FLY_MAX_TILT_RAD <= 0.6
    assert parser.parse_args(["fly", "--udp", "127.0.0.1:14550"]).max_tilt == FLY_MAX_TILT_RAD
    assert parser.parse_args(["demo"]).max_tilt == FLY_MAX_TILT_RAD
    assert parser.parse_args(["demo", "--max-tilt", "none"]).max_tilt is None
    assert parser.parse_args(["fly", "--max-tilt", "NONE"]).max_tilt is None
    assert parser.parse_args(["fly", "--max-tilt", "0.3"]).max_tilt == 0.3
    assert parser.parse_args(["simulate"]).max_tilt is None  # simulate reproduces the paper
    args = parser.parse_args(["fly", "--udp", "127.0.0.1:14550", "--backend", "ipopt"])
    assert build_controller(args, None).config.tilt_bound_rad == FLY_MAX_TILT_RAD
    assert build_controller(args, None).config.lambda_du == FLY_SLEW_WEIGHT
    args.max_tilt = None
    assert build_controller(args, None).config.tilt_bound_rad == pytest.approx(1.5707963)
    paper = parser.parse_args(["fly", "--udp", "127.0.0.1:14550", "--backend", "ipopt",
                               "--max-tilt", "none", "--slew-weight", "0.1"])
    assert build_controller(paper, None).config == NmpcConfig()  # the paper's problem exactly
    assert parser.parse_args(["demo", "--slew-weight", "0.1"]).slew_weight == 0.1


@pytest.mark.parametrize("bad", ["0", "-0.2", "2", "nan", "abc"])
def test_a_bad_max_tilt_is_one_line_and_exit_2(bad, capsys):
    assert main(["fly", "--udp", "127.0.0.1:14550", "--max-tilt", bad]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--max-tilt" in err


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_a_bad_slew_weight_is_one_line_and_exit_2(bad, capsys):
    assert main(["fly", "--udp", "127.0.0.1:14550", f"--slew-weight={bad}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--slew-weight" in err


def test_replay_of_a_log_without_max_tilt_flies_the_papers_bounds():
    ns, _ = fly_options(SimpleNamespace(config={"horizon": 10}))
    assert ns.max_tilt is None and ns.slew_weight == 0.1
    ns, _ = fly_options(SimpleNamespace(config={"horizon": 10, "max_tilt": 0.5}))
    assert ns.max_tilt == 0.5
