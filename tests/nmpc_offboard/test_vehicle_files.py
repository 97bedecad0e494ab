"""The airframe files of docs/vehicles: they load, say what their sources say, and fly — the paper
mission in-process and a hover on the stub process — with the X geometry."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

import nmpc_offboard
from nmpc_offboard.cli import main
from nmpc_offboard.params import FRD_POSITIONS_KEY, VehicleParams, load_params
from tests.support.px4_sitl import MavlinkSocket

try:  # Algorithm 1's module before and after the package layout (intervals/contractors.py)
    from nmpc_offboard.intervals import contractors as intervals
except ImportError:
    from nmpc_offboard import intervals  # type: ignore[no-redef]

REPO_ROOT = Path(nmpc_offboard.__file__).resolve().parent.parent
VEHICLES = REPO_ROOT / "docs" / "vehicles"
SIH = VEHICLES / "px4_sih_quadx.toml"
X500 = VEHICLES / "px4_x500.toml"
ARDUPILOT_QUAD = VEHICLES / "ardupilot_sitl_quad.toml"


def test_sih_file_has_px4_sih_values():
    p = load_params(SIH)
    assert (p.mass_kg, p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2) == (1.0, 0.025, 0.025, 0.030)
    for w_max in p.omega_max_rad_s:
        assert p.thrust_coeff_n_s2 * w_max**2 == pytest.approx(5.0, rel=1e-12)  # SIH_T_MAX
        assert p.drag_coeff_nm_s2 * w_max**2 == pytest.approx(0.1, rel=1e-12)  # SIH_Q_MAX
    # FRD (±0.2, ±0.2) in PX4's quad-X order, FLU here; KM signs +, +, −, −.
    assert p.rotor_positions_flu_m == ((0.2, -0.2), (-0.2, 0.2), (0.2, 0.2), (-0.2, -0.2))
    assert p.rotor_spin == (1, 1, -1, -1) and not p.is_paper_layout
    assert p.hover_thrust_n / p.max_thrust_n == pytest.approx(0.4905)


def test_x500_file_has_the_gz_model_values():
    p = load_params(X500)
    assert p.mass_kg == pytest.approx(2.0 + 4 * 0.016077, abs=1e-4)
    assert p.thrust_coeff_n_s2 * 1000.0**2 == pytest.approx(8.54858)  # motorConstant × 1000²
    assert p.drag_coeff_nm_s2 == pytest.approx(0.016 * p.thrust_coeff_n_s2)  # momentConstant
    assert p.omega_min_rad_s == (150.0,) * 4  # SIM_GZ_EC_MIN
    radius = [math.hypot(x, y) for x, y in p.rotor_positions_flu_m]
    assert radius == pytest.approx([0.174 * math.sqrt(2.0)] * 4)  # 492 mm diagonal ("500")
    assert p.hover_thrust_n / p.max_thrust_n == pytest.approx(0.592, abs=1e-3)


def test_ardupilot_quad_file_has_the_sitl_models_values():
    p = load_params(ARDUPILOT_QUAD)
    assert (p.mass_kg, p.ixx_kg_m2, p.iyy_kg_m2, p.izz_kg_m2) == (3.0, 0.023, 0.023, 0.046)
    radius = [math.hypot(x, y) for x, y in p.rotor_positions_flu_m]
    assert radius == pytest.approx([0.35 / 2] * 4)  # diagonal_size 0.35 m
    assert p.hover_thrust_n / p.max_thrust_n == pytest.approx(0.39, abs=1e-3)  # MOT_THST_HOVER
    assert p.rotor_spin == (1, 1, -1, -1)
    assert intervals.check_hover(p).feasible


@pytest.mark.parametrize("path", [SIH, X500], ids=["sih", "x500"])
def test_airframe_hovers_within_its_rotor_limits(path):
    p = load_params(path)
    assert intervals.check_hover(p).feasible
    assert 1.5 < intervals.max_torque_free_thrust_n(p) / p.hover_thrust_n < 2.1


def test_readme_documents_every_key():
    text = (VEHICLES / "README.md").read_text()
    keys = [f.name for f in dataclasses.fields(VehicleParams)] + [FRD_POSITIONS_KEY]
    missing = [k for k in keys if f"`{k}`" not in text]
    assert missing == []


def _simulate(capsys, *args: str) -> dict:
    assert main(["simulate", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_paper_mission_on_the_sih_quad_x(capsys):
    """Predictor, allocation and plant with the X geometry. Measured (2026-12-18): position
    RMSE 1.5 mm, ψ 4.0 mrad (the OS4 default: 0.9 mm, 0.5 mrad)."""
    s = _simulate(capsys, "--params", str(SIH))
    assert s["steps"] == 200 and not s["diverged"]
    assert s["fallbacks"] == 0 and s["rotor_bound_violations"] == 0
    assert s["rmse_pos"] < 0.01
    assert s["rmse"]["psi"] < 0.03
    assert max(s["max_abs_error"][k] for k in ("x", "y", "z")) < 0.05


def test_paper_mission_start_on_the_x500(capsys):
    s = _simulate(capsys, "--params", str(X500), "--duration", "6")
    assert s["fallbacks"] == 0 and s["rotor_bound_violations"] == 0
    assert s["rmse_pos"] < 0.02


def _free_port() -> int:
    with MavlinkSocket(0) as probe:
        return probe.sock.getsockname()[1]


def _wait_for(link: MavlinkSocket, name: str, timeout_s: float, latest: dict, predicate=None):
    """The first ``name`` within ``timeout_s`` (simulated time is lockstep: wall-time bound)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for m in link.recv(0.05):
            latest[m.get_type()] = m
            if m.get_type() == name and (predicate is None or predicate(m)):
                return m
    raise AssertionError(f"no {name} from the stub within {timeout_s} s")


@pytest.mark.sitl
def test_stub_process_hovers_the_sih_quad_x():
    """``sitl-stub --params px4_sih_quadx.toml`` in lockstep: arm, OFFBOARD with body rates +
    thrust (SET_ATTITUDE_TARGET, type_mask 128, thrust 0..1 of 4bΩ_max²; the stub's rate loop
    allocates with the X's M), hold 1 m. Only pymavlink and a socket: no codec module."""
    p = load_params(SIH)
    port = _free_port()
    env = dict(os.environ, MAVLINK20="1",
               PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    latest: dict = {}
    with MavlinkSocket(port) as link:
        proc = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--udp", f"127.0.0.1:{port}",
                                 "--lockstep", "--params", str(SIH)], cwd=REPO_ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            _wait_for(link, "HEARTBEAT", 20.0, latest)
            _wait_for(link, "LOCAL_POSITION_NED", 5.0, latest)
            vehicle = link.peer
            assert vehicle is not None

            def command(cmd: int, *params: float) -> int:
                args = [*params, *([0.0] * (7 - len(params)))]
                link.send(mavlink2.MAVLink_command_long_message(1, 1, cmd, 0, *args), vehicle)
                return _wait_for(link, "COMMAND_ACK", 5.0, latest, lambda m: m.command == cmd).result

            assert command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink2.MAV_RESULT_ACCEPTED
            t_ms = latest["SYSTEM_TIME"].time_boot_ms if "SYSTEM_TIME" in latest else 0
            heights, tilts = [], []
            for step in range(60):
                if step == 3:  # between steps: the lockstep stub waits for the next setpoint
                    assert command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink2.MAV_RESULT_ACCEPTED
                lp = latest["LOCAL_POSITION_NED"]
                thrust_n = p.hover_thrust_n * (1.0 + 0.6 * (1.0 + lp.z) + 0.6 * lp.vz)
                link.send(mavlink2.MAVLink_set_attitude_target_message(
                    t_ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                    thrust_n / p.max_thrust_n), vehicle)
                marker = _wait_for(link, "SYSTEM_TIME", 5.0, latest,
                                   lambda m, t=t_ms: m.time_boot_ms > t)
                t_ms = marker.time_boot_ms
                heights.append(-latest["LOCAL_POSITION_NED"].z)
                att = latest["ATTITUDE"]
                tilts.append(max(abs(att.roll), abs(att.pitch)))
            assert latest["HEARTBEAT"].custom_mode == 6 << 16  # PX4's OFFBOARD
            assert max(abs(h - 1.0) for h in heights[-10:]) < 0.1
            assert max(tilts) < 0.05
        finally:
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
