"""FlightRecord: per-step series that stay small over a long flight and read back as arrays;
TickRecorder: the state bounds record."""

from __future__ import annotations

import tracemalloc
from types import SimpleNamespace

import numpy as np

from flight_logs.topics import NMPC_SOLVER_STATS, NMPC_STATE_BOUNDS
from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.output import OutputMode, command_from_result
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.model import PHI, Z, hover_state, virtual_inputs
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.params import VehicleParams

P = VehicleParams()


def _step(record: FlightRecord, k: int) -> None:
    x = hover_state((0.01 * k, 0.0, 1.0))
    omega = np.full(4, P.hover_omega_rad_s)
    result = ControlResult(omega, virtual_inputs(omega, P), SolveStatus.OK, 0.5, 1, None)
    record.add_step(0.1 * k, Estimate(100.0 + 0.1 * k, x, np.zeros(12), True, ""),
                    np.array([0.0, 0.0, 1.0, 0.0]), result, 0.5 + 0.001 * k, False)


def test_a_ten_minute_flight_at_10_hz_keeps_its_steps_in_well_under_a_megabyte():
    record = FlightRecord(P)
    for k in range(100):  # warm the allocator and the array growth
        _step(record, k)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for k in range(100, 6100):  # 6 000 steps = 10 min at 10 Hz
        _step(record, k)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 1_000_000  # ~130 B a step; a list of small arrays took ~540 B a step
    assert record.steps == 6100


def test_the_series_read_back_as_arrays_one_row_a_step():
    record = FlightRecord(P)
    for k in range(5):
        _step(record, k)
    refs = np.asarray(record.references).reshape(-1, 4)
    errs = np.asarray(record.errors).reshape(-1, 4)
    assert refs.shape == (5, 4) and np.allclose(refs[:, 2], 1.0)
    assert np.allclose(errs[:, 0], 0.01 * np.arange(5))  # x of the estimate minus the reference
    assert np.allclose(np.asarray(record.commanded).reshape(-1, 4), P.hover_omega_rad_s)
    assert list(record.solve_ms[-2:]) == [0.503, 0.504] and len(record.times_s) == 5
    s = record.summary("test")
    assert s["steps"] == 5 and s["solve_ms"]["max"] == 0.504 and abs(s["rmse"]["x"] - 0.02449) < 1e-4


def _prediction_omega(result: ControlResult) -> list:
    from nmpc_offboard.offboard.flightrecord import NMPC_PREDICTION, TickRecorder
    from tests.support.fake_vehicle import ListRecorder

    recorder = ListRecorder()
    x = hover_state((0.0, 0.0, 1.0))
    TickRecorder(recorder).step(7, Estimate(1.0, x, np.zeros(12), True, ""), np.zeros((11, 4)), result,
                                0.1, SimpleNamespace(kind="control"))
    [payload] = [p for t, p, _ in recorder.json if t == NMPC_PREDICTION]
    return payload["omega_rad_s"]


def test_the_prediction_record_carries_the_plan_or_else_the_applied_input():
    omega = np.full(4, P.hover_omega_rad_s)
    pred = np.tile(hover_state((0.0, 0.0, 1.0)), (11, 1))
    without = ControlResult(omega, virtual_inputs(omega, P), SolveStatus.OK, 0.5, 1, pred)
    assert _prediction_omega(without) == [omega.tolist()]
    plan = np.outer(np.arange(10.0), np.ones(4)) + 200.0
    with_plan = ControlResult(omega, virtual_inputs(omega, P), SolveStatus.OK, 0.5, 1, pred,
                              omega_plan_rad_s=plan)
    assert _prediction_omega(with_plan) == plan.tolist()


class _Json:
    """A recorder double that keeps what ``write_json`` gets, by topic."""

    def __init__(self) -> None:
        self.json: dict[str, list[tuple[int, dict]]] = {}

    def write_json(self, topic, payload, log_time_ns, schema_name=None, schema=None):
        self.json.setdefault(topic, []).append((log_time_ns, payload))

    def write_pose(self, *args): ...

    def write_poses(self, *args): ...


def _bounded_step(log: TickRecorder, log_ns: int, bounds) -> None:
    omega = np.full(4, P.hover_omega_rad_s)
    pred = np.tile(hover_state((0.0, 0.0, 1.0)), (3, 1))
    result = ControlResult(omega, virtual_inputs(omega, P), SolveStatus.OK, 0.5, 1, pred,
                           state_bounds=bounds)
    command = command_from_result(OutputMode.ROTORS, result, P)
    log.step(log_ns, Estimate(1.0, pred[0], np.zeros(12), True, ""), np.zeros((3, 4)), result, 0.1,
             command)


def test_the_state_bounds_are_written_when_new_and_once_a_second_with_free_sides_as_null():
    recorder = _Json()
    log = TickRecorder(recorder)
    lo, hi = np.full((2, 12), -np.inf), np.full((2, 12), np.inf)
    lo[:, PHI], hi[:, PHI] = -0.5, 0.5
    for k in range(12):  # 10 Hz in log time: new at k = 0, repeated at k = 10 (1 s later)
        _bounded_step(log, k * 100_000_000, (lo, hi))
    tighter = (lo + 0.1, hi - 0.1)
    _bounded_step(log, 1_200_000_000, tighter)
    written = recorder.json[NMPC_STATE_BOUNDS]
    assert [t for t, _ in written] == [0, 1_000_000_000, 1_200_000_000]
    first = written[0][1]
    assert first["lo"][0][PHI] == -0.5 and first["hi"][1][PHI] == 0.5
    assert first["lo"][0][Z] is None and first["hi"][0][Z] is None  # free sides
    assert np.isclose(written[2][1]["hi"][0][PHI], 0.4)
    assert len(recorder.json[NMPC_SOLVER_STATS]) == 13  # one a step, as before


def test_controllers_without_state_bounds_write_none():
    recorder = _Json()
    _bounded_step(TickRecorder(recorder), 0, None)
    assert NMPC_STATE_BOUNDS not in recorder.json
