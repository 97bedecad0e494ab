"""codac must not leave the process in its upward rounding mode (it does on import)."""

import subprocess
import sys

from nmpc_offboard.intervals.codac_env import CODAC_MODE, codac_rounding, rounding_mode
from tests.support.processes import child_env

NEAREST = 0  # FE_TONEAREST


def test_round_to_nearest_survives_importing_and_using_codac():
    from nmpc_offboard.intervals.contractors import contract_virtual_inputs
    from nmpc_offboard.params import VehicleParams

    assert rounding_mode() == NEAREST
    contract_virtual_inputs(VehicleParams(), 3)
    assert rounding_mode() == NEAREST


def test_codac_rounding_switches_only_inside_the_block():
    with codac_rounding():
        assert rounding_mode() == CODAC_MODE
    assert rounding_mode() == NEAREST


def test_a_fresh_process_that_loads_the_intervals_module_rounds_to_nearest():
    code = ("import nmpc_offboard.intervals.contractors, nmpc_offboard.intervals.codac_env as f; "
            "assert f.rounding_mode() == 0; assert 1 / 3 == 0.3333333333333333; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], env=child_env(), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
