"""Fast backends (nmpc_offboard.control.solvers): same problem, same answers as IPOPT; bounds; the
generated-C cache and its no-compiler fallback; ``bench --json``. Behaviour, not speed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from nmpc_offboard.control.interface import SolveStatus
from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
from nmpc_offboard.control.ocp import build_problem, default_state_bounds, rotor_square_bounds
from nmpc_offboard.control.solvers import codegen
from nmpc_offboard.control.solvers.fatrop import FatropBackend
from nmpc_offboard.control.solvers.ipopt import IpoptBackend
from nmpc_offboard.control.solvers.layout import build_layout
from nmpc_offboard.control.solvers.rti import RtiBackend, RtiOptions, _cache_key_parts
from nmpc_offboard.model import DZ, PHI, THETA, Z, hover_state, hover_virtual_input
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.reference import fast_figure_eight_reference
from nmpc_offboard.sim.closed_loop import run_closed_loop
from tests.support.processes import REPO_ROOT, child_env

HORIZON = 6
COMPILE_HORIZON = 3
FAST_CFLAGS = ("-O1", "-fPIC", "-shared")  # the tests check behaviour; -O3 only costs time
PARAMS = VehicleParams()
W_SCALE = float(np.max(PARAMS.omega_max) ** 2)


def _problem(horizon: int = HORIZON, **config):
    d = build_problem(NmpcConfig(horizon=horizon, **config), PARAMS)
    x0 = hover_state((0.0, 0.0, 1.0))
    ref = np.zeros((horizon + 1, 4))
    ref[:, 0], ref[:, 2], ref[:, 3] = 0.6, 1.3, 0.2  # a step in x, z and heading (columns x, y, z, ψ)
    p = d.pack_parameters(x0, ref, hover_virtual_input(PARAMS))
    w_lo, w_hi = rotor_square_bounds(PARAMS, horizon)
    x_lo, x_hi = default_state_bounds(d.config)
    lbz, ubz = d.bounds(w_lo, w_hi, x_lo, x_hi)
    z0 = d.pack(np.tile(x0, (horizon + 1, 1)), np.full((horizon, 4), PARAMS.hover_omega_rad_s**2))
    return d, p, lbz, ubz, z0


@pytest.fixture(scope="module")
def problem():
    return _problem()


@pytest.fixture(scope="module")
def ipopt_solution(problem):
    d, p, lbz, ubz, z0 = problem
    d_tight = build_problem(NmpcConfig(horizon=HORIZON, tol=1e-10, max_iter=500), PARAMS)
    sol = IpoptBackend(d_tight).solve(p, lbz, ubz, z0, None, None)
    assert sol.success, sol.status
    return sol


@pytest.fixture(scope="module")
def compiled_cache(tmp_path_factory):
    """One cache directory for the test run's compilations (each variant compiled once)."""
    if codegen.find_compiler() is None:
        pytest.skip("no C compiler (gcc/cc) on this machine: generated-C tests need one")
    return tmp_path_factory.mktemp("nmpc-cache")


@pytest.fixture(scope="module")
def compiled_backends(compiled_cache):
    """(description, {qp: first compiled backend}, logged lines), built once per test run."""
    mp = pytest.MonkeyPatch()
    mp.setenv(codegen.CACHE_ENV, str(compiled_cache))
    mp.delenv("CC", raising=False)
    d = _problem(COMPILE_HORIZON)[0]
    lines: list[str] = []
    built = {qp: RtiBackend(d, RtiOptions(qp=qp, compiled=True, cflags=FAST_CFLAGS),
                            log=lines.append) for qp in ("hpipm", "condensed")}
    yield d, built, lines
    mp.undo()


def _first_input(z, d):
    return d.unpack(z)[1][0]


@pytest.mark.parametrize("qp", ["hpipm", "condensed"])
def test_rti_full_sqp_converges_to_the_ipopt_solution(problem, ipopt_solution, qp):
    d, p, lbz, ubz, z0 = problem
    sol = RtiBackend(d, RtiOptions(qp=qp, max_sqp_iter=100)).solve(p, lbz, ubz, z0, None, None)
    assert sol.success and sol.status == "sqp_converged", sol.status
    np.testing.assert_allclose(_first_input(sol.z, d) / W_SCALE,
                               _first_input(ipopt_solution.z, d) / W_SCALE, atol=1e-4)
    assert sol.cost == pytest.approx(ipopt_solution.cost, rel=1e-5)
    assert sol.max_residual < 1e-8


def test_fatrop_solves_the_same_problem_as_ipopt(problem, ipopt_solution):
    d, p, lbz, ubz, z0 = problem
    sol = FatropBackend(d, max_iter=100).solve(p, lbz, ubz, z0, None, None)
    assert sol.success, sol.status
    np.testing.assert_allclose(_first_input(sol.z, d) / W_SCALE,
                               _first_input(ipopt_solution.z, d) / W_SCALE, atol=1e-3)
    assert sol.cost == pytest.approx(ipopt_solution.cost, rel=1e-4)


def test_stagewise_cost_equals_the_description_cost_on_feasible_points(problem):
    """The moved slew coupling changes the sparsity, not the value (P_i = W_{i-1})."""
    d, p, *_ = problem
    layout = build_layout(d)
    hess_v, hess_z, b_z = (np.asarray(m) for m in layout.cost_terms()(p))
    rng = np.random.default_rng(1)
    z = rng.normal(size=d.n_z)
    z[d.w_index] = rng.uniform(0.0, W_SCALE, size=d.w_index.shape)
    v = layout.to_v(z)
    v[layout.v_p[0]] = 0.0  # P_0 carries no cost
    assert 0.5 * v @ hess_v @ v == pytest.approx(0.5 * z @ hess_z @ z, rel=1e-10)
    assert np.linalg.eigvalsh(hess_v).min() > -1e-9  # every stage stays convex
    np.testing.assert_allclose(layout.to_z(layout.to_v(z)), z)


@pytest.mark.parametrize("backend", ["rti", "rti-dense", "fatrop"])
def test_closed_loop_tracking_matches_ipopt(backend):
    mission = fast_figure_eight_reference()
    runs = {}
    for name in ("ipopt", backend):
        ctrl = Nmpc(NmpcConfig(horizon=HORIZON, backend=name))
        runs[name] = run_closed_loop(ctrl, mission, "deterministic", duration_s=3.0)
    ref, got = runs["ipopt"].summary(), runs[backend].summary()
    assert got["rmse_pos"] == pytest.approx(ref["rmse_pos"], rel=0.02)
    assert got["rotor_bound_violations"] == 0 and got["state_bound_violations"] == 0
    assert got["fallbacks"] == 0


@pytest.mark.parametrize("qp", ["hpipm", "condensed"])
def test_rti_respects_rotor_and_state_bounds(qp):
    """A degraded rotor and a tight tilt/floor box: the plan stays inside both."""
    d, p, lbz, ubz, z0 = _problem(max_tilt_rad=0.15, z_floor_m=0.95)
    faulty = PARAMS.with_fault(2, 0.6)
    w_lo, w_hi = rotor_square_bounds(faulty, HORIZON)
    x_lo, x_hi = default_state_bounds(d.config)
    lbz, ubz = d.bounds(w_lo, w_hi, x_lo, x_hi)
    z0 = np.clip(z0, lbz, ubz)
    backend = RtiBackend(d, RtiOptions(qp=qp))
    sol = backend.solve(p, lbz, ubz, z0, None, None)
    assert sol.success
    states, w = d.unpack(sol.z)
    assert np.all(w >= w_lo - 1e-6 * W_SCALE) and np.all(w <= w_hi + 1e-6 * W_SCALE)
    assert np.max(w[:, 1]) <= (0.6 * PARAMS.omega_max[1]) ** 2 * (1 + 1e-6)
    assert np.all(np.abs(states[1:, [PHI, THETA]]) <= 0.15 + 1e-5)
    assert np.all(states[1:, Z] >= 0.95 - 1e-5)
    # The bounds were active: without them the plan tilts further (else the test proves nothing).
    d_free, *args = _problem()
    free = RtiBackend(d_free, RtiOptions(qp=qp)).solve(*args, None, None)
    assert np.max(np.abs(d_free.unpack(free.z)[0][1:, [PHI, THETA]])) > 0.15


def test_infeasible_qp_is_a_status_and_the_controller_falls_back():
    ctrl = Nmpc(NmpcConfig(horizon=HORIZON, backend="rti"))
    x = hover_state((0.0, 0.0, 1.0))
    ref = np.tile([0.0, 0.0, 1.0, 0.0], (HORIZON + 1, 1))
    assert not ctrl.step(0.0, x, ref).status.is_fallback
    lo, hi = default_state_bounds(ctrl.config)
    lo[:, Z] = 50.0  # unreachable in 0.1 s
    lo[:, DZ], hi[:, DZ] = -0.1, 0.1
    ctrl.set_state_bounds(lo, hi)
    res = ctrl.step(0.1, x, ref)
    assert res.status is SolveStatus.FALLBACK_RELAXED and res.status.is_fallback  # QP re-solved
    assert "qp_failed" in res.info["fallback_reason"]  # ...without the state bounds
    assert np.all(res.omega_rad_s <= PARAMS.omega_max) and np.all(np.isfinite(res.omega_rad_s))


def test_rti_runs_one_qp_per_step_after_start_up_and_resolves_after_a_jump(problem):
    d, p, lbz, ubz, z0 = problem
    backend = RtiBackend(d, RtiOptions(qp="hpipm"))
    first = backend.solve(p, lbz, ubz, z0, None, None)
    assert first.status == "sqp_converged" and first.iterations > 1
    again = backend.solve(p, lbz, ubz, first.z, first.lam_x, first.lam_g)
    assert again.status == "rti" and again.iterations == 1
    jumped = p.copy()
    ref = jumped[d.p_slices["reference"]].reshape(-1, 4)
    ref[:, 0] += 2.0
    jumped[d.p_slices["reference"]] = ref.ravel()
    assert backend.solve(jumped, lbz, ubz, first.z, first.lam_x, first.lam_g).iterations > 1


def test_compiled_steps_match_the_interpreted_ones(compiled_backends):
    d, built, _ = compiled_backends
    _, p, lbz, ubz, z0 = _problem(COMPILE_HORIZON)
    for qp, backend in built.items():
        assert backend.compiled, backend.build_info
        interpreted = RtiBackend(d, RtiOptions(qp=qp)).solve(p, lbz, ubz, z0, None, None)
        compiled = backend.solve(p, lbz, ubz, z0, None, None)
        assert compiled.status == interpreted.status == "sqp_converged"
        np.testing.assert_allclose(compiled.z / np.maximum(1.0, np.abs(interpreted.z)),
                                   interpreted.z / np.maximum(1.0, np.abs(interpreted.z)),
                                   atol=1e-7)


def test_second_build_loads_the_cache_without_compiling(compiled_backends, compiled_cache,
                                                        monkeypatch):
    d, built, lines = compiled_backends
    assert any(line.startswith("compiling rti_hpipm") for line in lines)
    assert any(line.startswith("compiled rti_condensed_fused in ") for line in lines)
    monkeypatch.setenv(codegen.CACHE_ENV, str(compiled_cache))
    before = sorted(p.name for p in compiled_cache.iterdir())
    again: list[str] = []
    backend = RtiBackend(d, RtiOptions(qp="hpipm", compiled=True, cflags=FAST_CFLAGS),
                         log=again.append)
    assert backend.compiled and not backend.build_info.compiled
    assert backend.build_info.reason == "cache hit" and again == []
    assert sorted(p.name for p in compiled_cache.iterdir()) == before


def test_a_cache_hit_never_builds_the_symbolic_step(compiled_backends, compiled_cache, monkeypatch):
    """The step is loaded by name (rti.STEP_NAMES): a warm start-up skips its CasADi build."""
    from nmpc_offboard.control.solvers import rti

    d, _, _ = compiled_backends
    monkeypatch.setenv(codegen.CACHE_ENV, str(compiled_cache))
    built: list[str] = []
    real_build = rti.build_step_function

    def counting_build(description, options):
        fn = real_build(description, options)
        built.append(fn.name())
        return fn

    monkeypatch.setattr(rti, "build_step_function", counting_build)
    for qp in ("hpipm", "condensed"):
        backend = RtiBackend(d, RtiOptions(qp=qp, compiled=True, cflags=FAST_CFLAGS))
        assert backend.compiled and backend.build_info.reason == "cache hit"
    assert built == []
    for qp, name in rti.STEP_NAMES.items():  # the names are those the builders give
        assert RtiBackend(d, RtiOptions(qp=qp))._step.name() == name
    assert built == ["rti_hpipm", "rti_condensed"]
    with pytest.raises(ValueError):  # a builder whose function is not the named one
        env = {"CC": "gcc", codegen.CACHE_ENV: str(compiled_cache)}
        codegen.compile_cached(lambda: real_build(d, RtiOptions(qp="hpipm")), name="rti_condensed",
                               key_parts=["changed"], env=env)


def test_a_changed_model_or_configuration_gets_its_own_library(tmp_path):
    descriptions = {
        "nominal": build_problem(NmpcConfig(horizon=COMPILE_HORIZON), PARAMS),
        "heavier": build_problem(NmpcConfig(horizon=COMPILE_HORIZON), PARAMS.replace(mass_kg=0.8)),
        "euler": build_problem(NmpcConfig(horizon=COMPILE_HORIZON, discretisation="euler"), PARAMS),
    }
    keys = {}
    for name, d in descriptions.items():
        out = tmp_path / name
        out.mkdir()
        source = codegen.generate_source(RtiBackend(d, RtiOptions(qp="hpipm"))._step, out)
        assert "nmpc_fix" in source.read_text()  # the HPIPM argument patch was applied
        keys[name] = codegen.library_key(source.read_text(), "gcc", FAST_CFLAGS, ())
    assert len(set(keys.values())) == 3
    parts = {name: _cache_key_parts(d, RtiOptions(qp="auto")) for name, d in descriptions.items()}
    assert len({tuple(v) for v in parts.values()}) == 3
    assert codegen.library_key("x", "gcc", FAST_CFLAGS, ()) != codegen.library_key(
        "x", "gcc", ("-O3",), ())


def test_missing_compiler_falls_back_to_the_interpreted_step(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "cache"))
    d, p, lbz, ubz, z0 = _problem(COMPILE_HORIZON)
    lines: list[str] = []
    backend = RtiBackend(d, RtiOptions(qp="hpipm", compiled=True), log=lines.append)
    assert not backend.compiled
    assert "not found" in backend.build_info.reason
    assert len(lines) == 1 and "interpreted" in lines[0]
    sol = backend.solve(p, lbz, ubz, z0, None, None)
    assert sol.success and sol.status == "sqp_converged"
    assert not (tmp_path / "cache").exists()


def test_a_failing_compiler_falls_back_too(monkeypatch, tmp_path):
    fake = tmp_path / "cc"
    fake.write_text("#!/bin/sh\necho 'cc: internal error' >&2\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "cache"))
    d = _problem(COMPILE_HORIZON)[0]
    backend = RtiBackend(d, RtiOptions(qp="condensed", compiled=True), log=lambda _m: None)
    assert not backend.compiled
    assert "exited with 3" in backend.build_info.reason
    assert not list((tmp_path / "cache").glob("*.so"))


def test_bench_json_prints_one_object_with_the_fields():
    cmd = [sys.executable, "-m", "nmpc_offboard", "bench", "--json", "--horizon", "4",
           "--backend", "rti", "--mission", "default", "--duration", "0.5",
           "--baseline-horizon", "4"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=child_env(), cwd=REPO_ROOT,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("\n") == 1
    report = json.loads(done.stdout)
    assert set(report) == {"machine", "baseline", "results"}
    assert {"cpu", "cores", "python", "casadi"} <= set(report["machine"])
    assert set(report["baseline"]) == {"backend", "horizon", "median_ms", "p99_ms", "rmse_pos"}
    assert report["baseline"]["backend"] == "opti-cold" and report["baseline"]["horizon"] == 4
    (row,) = report["results"]
    assert {"backend", "horizon", "median_ms", "p90_ms", "p99_ms", "max_ms", "rmse_pos",
            "rmse_pos_rel_diff", "violations", "speedup_vs_baseline", "default"} <= set(row)
    assert row["backend"] == "rti" and row["horizon"] == 4 and row["violations"] == 0
    assert row["median_ms"] <= row["p90_ms"] <= row["p99_ms"] <= row["max_ms"]
    assert row["default"] is False  # flying's default is rti-c (ocp.FLY_BACKEND), not rti
    assert done.stderr == ""


def test_bench_rejects_an_unknown_backend_in_one_line():
    cmd = [sys.executable, "-m", "nmpc_offboard", "bench", "--backend", "warp-drive"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=child_env(), cwd=REPO_ROOT,
                          timeout=60, check=False)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "warp-drive" in done.stderr


def test_compiler_lookup_honours_cc(tmp_path):
    assert codegen.find_compiler({"CC": str(tmp_path / "missing")}) is None
    if shutil.which("gcc") is not None:
        assert codegen.find_compiler({}) == shutil.which("gcc")
        assert codegen.find_compiler({"CC": "gcc"}) == shutil.which("gcc")


def test_backends_use_the_description_dynamics_including_the_bias_term():
    """The prediction comes from the description's g (here with an acceleration bias), not
    from a re-derived model: RTI and fatrop still agree with IPOPT."""
    d, _, lbz, ubz, z0 = _problem(offset_free=True)
    x0 = hover_state((0.0, 0.0, 1.0))
    ref = np.tile([0.3, 0.0, 1.0, 0.0], (HORIZON + 1, 1))
    p = d.pack_parameters(x0, ref, hover_virtual_input(PARAMS), bias_m_s2=np.array([0.5, -0.3, 0.8]))
    tight = build_problem(NmpcConfig(horizon=HORIZON, offset_free=True, tol=1e-10, max_iter=500),
                          PARAMS)
    want = IpoptBackend(tight).solve(p, lbz, ubz, z0, None, None)
    for backend in (RtiBackend(d, RtiOptions(qp="hpipm", max_sqp_iter=100)),
                    RtiBackend(d, RtiOptions(qp="condensed", max_sqp_iter=100)),
                    FatropBackend(d, max_iter=100)):
        got = backend.solve(p, lbz, ubz, z0, None, None)
        assert got.success and got.max_residual < 1e-6
        np.testing.assert_allclose(_first_input(got.z, d) / W_SCALE,
                                   _first_input(want.z, d) / W_SCALE, atol=1e-3)


def test_fatrop_iteration_cap_is_a_status_not_an_error(problem):
    d, p, lbz, ubz, z0 = problem
    sol = FatropBackend(d, max_iter=2).solve(p, lbz, ubz, z0, None, None)
    assert not sol.success and sol.hit_limit, sol.status
    assert sol.iterations <= 3 and np.all(np.isfinite(sol.z))


def test_build_messages_reach_the_log_as_warnings(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "cache"))
    with caplog.at_level("WARNING", logger="nmpc_offboard.control.solvers"):
        Nmpc(NmpcConfig(horizon=COMPILE_HORIZON, backend="rti-c"))
    (record,) = [r for r in caplog.records if r.name == "nmpc_offboard.control.solvers"]
    assert record.levelname == "WARNING" and "not found" in record.getMessage()


def test_rti_reconverges_when_a_rotor_fault_changes_the_bounds():
    """A rotor at 40 % (below hover speed) changes the rotor bounds and relaxes λ_ψ: one QP from
    the old solution flew 3.8 m away; the iteration must re-converge as after a reference jump."""
    from nmpc_offboard.reference import hover_reference

    nmpc = Nmpc(NmpcConfig(backend="rti-dense"), VehicleParams())  # rti-c's QP form, interpreted
    r = run_closed_loop(nmpc, hover_reference((0.0, 0.0, 1.0), duration_s=3.0), "deterministic",
                        faults=[(0.5, 3, 0.4)])
    s = r.summary()
    assert s["fallbacks"] == 0 and s["rotor_bound_violations"] == 0
    assert s["rmse_pos"] < 0.01


CLIMB_EVENTS = ((1.0, 2, 2.5), (1.0, 0, 1.0))  # (t, column, value): z 1 → 2.5 m and x 0 → 1 m


@pytest.mark.parametrize("backend", ["rti-dense", "rti"])  # rti-c's QP forms, interpreted
@pytest.mark.parametrize("faults", [[], [(0.5, 3, 0.75)]], ids=["healthy", "rotor3-75pct"])
def test_rti_tracks_like_ipopt_on_a_climb_that_rides_the_tilt_bound(backend, faults):
    """With the paper's ±π/2 the climb brakes at 90° pitch, where one Gauss-Newton QP per step
    stopped converging (the plan's dynamics gap grew to 1-6, the vehicle was lost; two failed
    QPs with rotor 3 at 75 %). The step's own gap now triggers a full SQP for that step."""
    from nmpc_offboard.reference import StepEvent, step_sequence

    climb = step_sequence("climb", (0.0, 0.0, 1.0, 0.0),
                          [StepEvent(*e) for e in CLIMB_EVENTS], 4.0, 0.8)
    ipopt = run_closed_loop(Nmpc(NmpcConfig(), PARAMS), climb, "deterministic", faults=faults)
    r = run_closed_loop(Nmpc(NmpcConfig(backend=backend), PARAMS), climb, "deterministic",
                        faults=faults)
    s, ref = r.summary(), ipopt.summary()
    assert np.max(np.abs(ipopt.x[:, THETA])) > 1.5  # the case really rides the bound
    assert s["fallbacks"] == 0 and s["rotor_bound_violations"] == 0
    assert s["rmse_pos"] == pytest.approx(ref["rmse_pos"], rel=0.02)
    assert max(r.iterations) > 1  # the re-convergence ran



def test_an_rti_flight_does_not_depend_on_the_flight_before():
    """The RTI remembers the last window and bounds to detect jumps and faults; on a cold start
    it used not to record them, so a flight's second step was compared with the previous
    flight's last (a faulted one: a spurious full SQP, and near 90° pitch 0.24 m instead of
    0.10 m of RMSE on the same mission)."""
    from nmpc_offboard.reference import hover_reference, step_reference

    fault = [(0.5, 3, 0.75)]
    used = Nmpc(NmpcConfig(backend="rti-dense"), PARAMS)
    run_closed_loop(used, hover_reference((0.0, 0.0, 1.0), duration_s=1.0), "deterministic",
                    faults=fault)
    used.reset()
    again = run_closed_loop(used, step_reference(duration_s=3.0), "deterministic", faults=fault)
    fresh = run_closed_loop(Nmpc(NmpcConfig(backend="rti-dense"), PARAMS),
                            step_reference(duration_s=3.0), "deterministic", faults=fault)
    assert np.array_equal(again.iterations, fresh.iterations)
    assert np.array_equal(again.fine_x, fresh.fine_x)


def test_a_compiler_rejecting_march_native_builds_portable_code(monkeypatch, tmp_path):
    """-march=native is dropped, not the compiled step, when the compiler refuses it."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("no gcc on this machine")
    fake = tmp_path / "cc"
    fake.write_text("#!/bin/sh\nfor a in \"$@\"; do [ \"$a\" = -march=native ] && "
                    "{ echo 'cc: unknown target' >&2; exit 1; }; done\n"
                    f"exec {gcc} \"$@\"\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "cache"))
    d, p, lbz, ubz, z0 = _problem(COMPILE_HORIZON)
    lines: list[str] = []
    flags = ("-O1", codegen.NATIVE_FLAG, "-fPIC", "-shared")
    backend = RtiBackend(d, RtiOptions(qp="hpipm", compiled=True, cflags=flags), log=lines.append)
    assert backend.compiled and backend.build_info.reason == "compiled"
    assert any("retrying without -march=native" in line for line in lines)
    sol = backend.solve(p, lbz, ubz, z0, None, None)
    assert sol.success


def test_fused_ordinary_steps_fly_as_the_step_by_parts():
    """Twin check: the one-call step (solvers/fused.py) flies the closed loop the step by parts
    flies, and leaves the start-up and a reference jump to the full SQP."""
    from nmpc_offboard.reference import step_reference

    runs, used = {}, {}
    for mode in ("parts", "fused"):
        controller = Nmpc(NmpcConfig(horizon=HORIZON, backend="rti"), PARAMS)
        backend = controller._backend
        calls = []
        if mode == "parts":
            backend.step_fused = None
        else:
            original = backend.step_fused

            def counted(*args, original=original, calls=calls):
                out = original(*args)
                calls.append(out is not None)
                return out

            backend.step_fused = counted
        runs[mode] = run_closed_loop(controller, step_reference("x", 1.0, t_step_s=1.0),
                                     "deterministic", duration_s=3.0)
        used[mode] = calls
    parts, fused = runs["parts"], runs["fused"]
    assert list(parts.status) == list(fused.status)
    np.testing.assert_allclose(fused.x, parts.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fused.omega_commanded, parts.omega_commanded, rtol=1e-9, atol=1e-6)
    assert sum(used["fused"]) >= len(fused.t) // 2  # most steps are ordinary
    assert not all(used["fused"])  # the 1 m step of the reference is a jump: by parts
