"""The airframe files of docs/vehicles: they load, say what their sources say, and fly — the paper
mission in-process and a hover on the stub process — with the X geometry."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from nmpc_offboard import intervals
from nmpc_offboard.cli import main
from nmpc_offboard.codec import mavlink2, px4_custom_mode, rates_setpoint_msg
from nmpc_offboard.params import FRD_POSITIONS_KEY, VehicleParams, load_params
from nmpc_offboard.setpoints import RatesThrust, SetpointScales
from nmpc_offboard.transport import UdpLink
from tests.conftest import REPO_ROOT, free_udp_port, stub
from tests.sitl_helpers import UdpClient

VEHICLES = REPO_ROOT / "docs" / "vehicles"
SIH = VEHICLES / "px4_sih_quadx.toml"
X500 = VEHICLES / "px4_x500.toml"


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


@pytest.mark.sitl
def test_stub_process_hovers_the_sih_quad_x():
    """``sitl-stub --params px4_sih_quadx.toml`` in lockstep: arm, OFFBOARD with body rates +
    thrust (the stub's rate loop allocates with the X's M), hold 1 m."""
    p = load_params(SIH)
    scales = SetpointScales.from_params(p)
    port = free_udp_port()
    with UdpLink.listen(("127.0.0.1", port)) as link, \
            stub("--udp", f"127.0.0.1:{port}", "--lockstep", "--params", str(SIH)):
        gcs = UdpClient(link)
        gcs.wait_for("HEARTBEAT", 20.0)
        gcs.wait_for("LOCAL_POSITION_NED", 5.0)
        gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [1]))
        assert gcs.wait_for("COMMAND_ACK", 5.0).result == mavlink2.MAV_RESULT_ACCEPTED
        t_ms = gcs.latest["SYSTEM_TIME"].time_boot_ms if "SYSTEM_TIME" in gcs.latest else 0
        heights, tilts = [], []
        for step in range(60):
            if step == 3:
                gcs.send(gcs.codec.command_long(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, [1, 6, 0]))
            lp = gcs.latest["LOCAL_POSITION_NED"]
            thrust = p.hover_thrust_n * (1.0 + 0.6 * (1.0 + lp.z) + 0.6 * lp.vz)
            gcs.send(rates_setpoint_msg(RatesThrust(np.zeros(3), thrust), scales))
            marker = gcs.wait_for("SYSTEM_TIME", 5.0, lambda m, t=t_ms: m.time_boot_ms > t)
            t_ms = marker.time_boot_ms
            heights.append(-gcs.latest["LOCAL_POSITION_NED"].z)
            att = gcs.latest["ATTITUDE"]
            tilts.append(max(abs(att.roll), abs(att.pitch)))
        assert gcs.latest["HEARTBEAT"].custom_mode == px4_custom_mode(6)
        assert max(abs(h - 1.0) for h in heights[-10:]) < 0.1
        assert max(tilts) < 0.05
