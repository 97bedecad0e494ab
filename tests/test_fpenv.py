"""codac must not leave the process in its upward rounding mode (it does on import)."""

import subprocess
import sys

from conftest import child_env

from nmpc_offboard.fpenv import CODAC_ROUNDING, current_rounding, interval_rounding


def test_round_to_nearest_survives_importing_and_using_codac():
    from nmpc_offboard.intervals import contract_virtual_inputs
    from nmpc_offboard.params import VehicleParams

    nearest = 0  # FE_TONEAREST
    assert current_rounding() == nearest
    contract_virtual_inputs(VehicleParams(), 3)
    assert current_rounding() == nearest


def test_interval_rounding_switches_only_inside_the_block():
    with interval_rounding():
        assert current_rounding() == CODAC_ROUNDING
    assert current_rounding() == 0


def test_a_fresh_process_that_loads_the_intervals_module_rounds_to_nearest():
    code = ("import nmpc_offboard.intervals, nmpc_offboard.fpenv as f; "
            "assert f.current_rounding() == 0; assert 0.1 + 0.2 == 0.30000000000000004; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], env=child_env(), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
