"""The degraded-rotor detector: saturation below the command is found, with the right rotor and
fraction, within a bounded delay; motor lag, latency, lost or reordered reports, lost setpoints
and aggressive commands never make it fire."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.estimation.motor_health import MotorHealth, MotorHealthConfig

OMEGA_MAX = 400.0
NOMINAL = [OMEGA_MAX] * 4
COMMAND_S = 0.1  # the NMPC's period
REPORT_S = 0.02  # ACTUATOR_OUTPUT_STATUS at 50 Hz
PHYSICS_S = 0.005


def aggressive_commands(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) rotor commands of a hard flight: hover ± large swings, full-speed and zero steps,
    ramps, all within the nominal bounds."""
    out = np.empty((n, 4))
    w = np.full(4, 226.0)
    for k in range(n):
        kind = k % 7
        if kind == 0:
            w = np.full(4, OMEGA_MAX)  # full climb
        elif kind == 1:
            w = rng.uniform(0.0, OMEGA_MAX, 4)
        elif kind == 2:
            w = np.zeros(4)  # a cut to zero
        elif kind in (3, 4):
            w = np.clip(w + rng.uniform(-60.0, 120.0, 4), 0.0, OMEGA_MAX)  # ramps
        else:
            w = np.clip(226.0 + rng.normal(0.0, 40.0, 4), 0.0, OMEGA_MAX)
        out[k] = w
    return out


def fly(commands: np.ndarray, *, ceiling: np.ndarray | None = None, tau_s: float = 0.0,
        latency_s: float = 0.0, lookback_s: float | None = None, loss: float = 0.0,
        lost_setpoints: set[int] | None = None, seed: int = 0, reorder: bool = False,
        detector: MotorHealth | None = None) -> tuple[MotorHealth, list]:
    """A vehicle applying ``commands`` (one per COMMAND_S, sent at k·COMMAND_S, applied
    ``latency_s`` later unless lost), clipped to ``ceiling``, through a first-order lag ``tau_s``;
    its reports every REPORT_S (some lost, duplicated or swapped) go to the detector."""
    rng = np.random.default_rng(seed)
    mh = detector or MotorHealth(NOMINAL)
    hi = np.full(4, OMEGA_MAX) if ceiling is None else np.asarray(ceiling, dtype=float)
    lookback = latency_s + 0.5 * COMMAND_S if lookback_s is None else lookback_s  # as the loop
    found = []
    omega = np.zeros(4)
    target = np.zeros(4)
    applied = [(k * COMMAND_S + latency_s, k) for k in range(len(commands))
               if k not in (lost_setpoints or set())]
    sent = next_applied = 0
    held_back = None
    steps = round(len(commands) * COMMAND_S / PHYSICS_S)
    for step in range(1, steps + 1):
        t = round(step * PHYSICS_S, 9)
        while sent < len(commands) and sent * COMMAND_S <= t - PHYSICS_S + 1e-9:
            mh.command(sent * COMMAND_S, commands[sent])
            sent += 1
        while next_applied < len(applied) and applied[next_applied][0] <= t - PHYSICS_S + 1e-9:
            target = np.minimum(commands[applied[next_applied][1]], hi)
            next_applied += 1
        a = 1.0 if tau_s <= 0 else 1.0 - math.exp(-PHYSICS_S / tau_s)
        omega = np.minimum(omega + (target - omega) * a, hi)
        if step % round(REPORT_S / PHYSICS_S) == 0 and rng.random() >= loss:
            report = (t, omega.copy())
            if reorder and held_back is None and rng.random() < 0.2:
                held_back = report  # delivered after the next one (then ignored as old)
                continue
            found += mh.report(*report, lookback_s=lookback)
            if rng.random() < 0.05:
                found += mh.report(*report, lookback_s=lookback)  # duplicated
            if held_back is not None:
                found += mh.report(*held_back, lookback_s=lookback)
                held_back = None
    return mh, found


# ---- never on a healthy rotor ------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(3))
def test_a_healthy_aggressive_flight_without_lag_gives_no_evidence(seed):
    mh, found = fly(aggressive_commands(np.random.default_rng(seed), 300), seed=seed)
    assert found == [] and mh.evidence_reports == 0 and mh.reports > 1000


@pytest.mark.parametrize("tau_s", [0.01, 0.03, 0.08, 0.2])
def test_motor_lag_never_triggers_it(tau_s):
    # lag makes the reports fall behind by up to the whole step (evidence), but they keep moving
    # (lookback 0: each report is compared with the newest command only, the strictest case)
    mh, found = fly(aggressive_commands(np.random.default_rng(1), 300), tau_s=tau_s, lookback_s=0.0)
    assert found == [] and mh.evidence_reports > 0


@pytest.mark.parametrize(("latency_s", "lookback_s"), [(0.03, None), (0.03, 0.0), (0.08, None)])
def test_latency_never_triggers_it_even_when_underestimated(latency_s, lookback_s):
    # lookback 0: the detector compares with the newest command while the vehicle still applies
    # the previous one; those reports equal a command sent, so they are no evidence
    mh, found = fly(aggressive_commands(np.random.default_rng(2), 300), latency_s=latency_s,
                    lookback_s=lookback_s, tau_s=0.0)
    assert found == [], found


def test_lossy_duplicated_reordered_reports_and_lag_never_trigger_it():
    for seed in range(3):
        _, found = fly(aggressive_commands(np.random.default_rng(seed), 300), tau_s=0.05,
                       latency_s=0.02, loss=0.2, reorder=True, seed=seed)
        assert found == []


def test_lost_setpoints_holding_an_old_command_do_not_trigger_it():
    cmds = np.tile(np.linspace(230.0, 390.0, 40)[:, None], (1, 4))  # a steady climb of commands
    lost = set(range(10, 18))  # 0.8 s of setpoints lost: the vehicle holds the 10th
    mh, found = fly(cmds, lost_setpoints=lost, lookback_s=COMMAND_S)
    assert found == [] and mh.evidence_reports == 0


# ---- found when it is there --------------------------------------------------------------------
def test_a_rotor_saturating_at_70_percent_is_found_within_four_reports():
    cmds = np.tile([300.0, 300.0, 300.0, 300.0], (10, 1))
    ceiling = [280.0, OMEGA_MAX, OMEGA_MAX, OMEGA_MAX]
    mh, found = fly(cmds, ceiling=ceiling, lookback_s=0.0)
    assert len(found) == 1
    d = found[0]
    assert (d.rotor, d.fraction, d.ceiling_rad_s) == (1, 0.7, 280.0)
    # first evidence at the first report, found once the run spans persist_s (0.06 s)
    assert d.first_evidence_t_s == pytest.approx(REPORT_S)
    assert d.t_s - d.first_evidence_t_s == pytest.approx(MotorHealthConfig().persist_s)
    assert mh.limit_rad_s.tolist() == [280.0, OMEGA_MAX, OMEGA_MAX, OMEGA_MAX]


def test_with_lag_it_is_found_once_the_speed_stops_rising_at_the_ceiling():
    cmds = np.tile([226.0, 226.0, 360.0, 226.0], (12, 1))
    cmds[:3] = 226.0  # hover first, then rotor 3 asked for 360 while it keeps 65 %
    _, found = fly(cmds, ceiling=[OMEGA_MAX, OMEGA_MAX, 260.0, OMEGA_MAX], tau_s=0.05)
    # the lagged speed creeps up to the ceiling: found within the flatness below it (a slight
    # underestimate, on the safe side)
    assert [d.rotor for d in found] == [3]
    assert 0.65 - MotorHealthConfig().flat_fraction <= found[0].fraction <= 0.65
    assert found[0].t_s < 0.3 + 0.4  # fault asked for at 0.3 s; lag ~3τ, then persist_s


def test_on_a_lossy_link_it_is_still_found_in_bounded_time():
    cmds = np.tile([330.0, 330.0, 330.0, 330.0], (15, 1))
    _, found = fly(cmds, ceiling=[OMEGA_MAX, 280.0, OMEGA_MAX, OMEGA_MAX], latency_s=0.02,
                   loss=0.2, seed=4)
    assert [(d.rotor, d.fraction) for d in found] == [(2, 0.7)]
    assert found[0].t_s <= 0.5


def test_a_dead_rotor_is_found_at_zero():
    _, found = fly(np.tile(226.0, (6, 4)), ceiling=[OMEGA_MAX, OMEGA_MAX, OMEGA_MAX, 0.0], lookback_s=0.0)
    assert [(d.rotor, d.fraction) for d in found] == [(4, 0.0)]


def test_a_fault_is_latched_and_only_a_further_loss_is_reported_again():
    mh = MotorHealth(NOMINAL)
    cmds = np.tile(320.0, (8, 4))
    _, first = fly(cmds, ceiling=[280.0, OMEGA_MAX, OMEGA_MAX, OMEGA_MAX], lookback_s=0.0, detector=mh)
    assert [d.fraction for d in first] == [0.7]
    for ceiling, expected in ((280.0, []), (200.0, [0.5])):  # the same level again; a further loss
        known = MotorHealth(NOMINAL)
        known.limit_rad_s[0] = 280.0
        _, found = fly(cmds, ceiling=[ceiling, OMEGA_MAX, OMEGA_MAX, OMEGA_MAX], lookback_s=0.0,
                       detector=known)
        assert [d.fraction for d in found] == expected


def test_a_fault_never_asked_for_is_invisible():
    # the documented limit: a rotor is only seen saturating when the command exceeds what is left
    _, found = fly(np.tile(226.0, (20, 4)), ceiling=[280.0, OMEGA_MAX, OMEGA_MAX, OMEGA_MAX])
    assert found == []


# ---- bad input -----------------------------------------------------------------------------------
def test_non_finite_malformed_and_old_reports_are_ignored():
    mh = MotorHealth(NOMINAL)
    mh.command(0.0, [300.0] * 4)
    mh.command(0.05, [math.nan] * 4)
    mh.command(0.06, [300.0] * 3)
    for t, w in [(0.02, [math.nan] * 4), (0.04, [280.0] * 3), (math.inf, [280.0] * 4)]:
        assert mh.report(t, w) == []
    assert mh.reports == 0
    assert mh.report(0.02, [280.0, 300.0, 300.0, 300.0]) == []
    assert mh.report(0.02, [280.0, 300.0, 300.0, 300.0]) == [] and mh.reports == 1
    mh.pause()
    assert mh.report(0.04, [280.0, 300.0, 300.0, 300.0]) == [] and mh.evidence_reports == 1  # no commands


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"margin_fraction": 0.0}, "margin_fraction"), ({"flat_fraction": 0.05}, "flat_fraction"),
    ({"persist_s": math.nan}, "persist_s"), ({"min_reports": 1}, "min_reports")])
def test_bad_thresholds_are_rejected_naming_the_field(kwargs, field):
    with pytest.raises(ParamsError, match=field):
        MotorHealthConfig(**kwargs)


def test_bad_nominal_speeds_are_rejected():
    with pytest.raises(ParamsError, match="omega_max"):
        MotorHealth([400.0, 400.0, 0.0, 400.0])
