"""The layering contracts of pyproject.toml hold, and they do catch a violating import."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.processes import REPO_ROOT, child_env

PACKAGES = ("nmpc_offboard", "sitl_stub", "flight_logs")


def _lint(root: Path) -> subprocess.CompletedProcess:
    lint = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    env = child_env()
    env["PYTHONPATH"] = str(root)  # the copy's packages, not the installed ones
    return subprocess.run([lint, "--config", str(root / "pyproject.toml"), "--no-cache"], cwd=root,
                          env=env, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def tree_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("layering")
    for name in PACKAGES:
        shutil.copytree(REPO_ROOT / name, root / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.mcap"))
    shutil.copy(REPO_ROOT / "pyproject.toml", root / "pyproject.toml")
    return root


def test_the_contracts_hold_on_the_tree(tree_copy: Path) -> None:
    result = _lint(tree_copy)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(("module", "line", "contract"), [
    ("nmpc_offboard/control/nmpc.py", "import nmpc_offboard.mavlink.codec",
     "Numerics never touch MAVLink"),
    ("nmpc_offboard/mavlink/codec.py", "import nmpc_offboard.offboard.loop", "is layered"),
    ("sitl_stub/physics.py", "import nmpc_offboard.control.nmpc", "The SITL stub takes only"),
    ("flight_logs/reader.py", "import nmpc_offboard.params", "flight_logs is a leaf"),
    ("nmpc_offboard/control/ocp.py", "import nmpc_offboard.live.scene", "Numerics never touch MAVLink"),
    ("nmpc_offboard/estimation/ekf.py", "import foxglove", "Numerics never touch MAVLink"),
    ("sitl_stub/vehicle.py", "import nmpc_offboard.live.publish", "The SITL stub takes only"),
    ("nmpc_offboard/live/scene.py", "import nmpc_offboard.offboard.loop", "is layered"),
])
def test_a_violating_import_breaks_its_contract(tree_copy: Path, tmp_path: Path, module: str, line: str,
                                                contract: str) -> None:
    root = tmp_path / "tree"
    shutil.copytree(tree_copy, root)
    path = root / module
    path.write_text(path.read_text() + f"\n{line}  # a violation\n")
    result = _lint(root)
    assert result.returncode != 0
    broken = result.stdout[result.stdout.index("Broken contracts"):]
    assert contract in broken
