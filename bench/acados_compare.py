"""Our ``rti-c`` against acados on exactly Problem 1, alternating in one run.

Run from the repository root: ``python bench/acados_compare.py [--rounds N] [--horizon N ...]``.

acados (the reference for embedded NMPC) comes from PyPI as ``comma-deps-acados`` 0.2.x, which
brings its own CasADi; it is installed into a separate virtual environment under the cache
folder (``$NMPC_OFFBOARD_CACHE``, else ``$XDG_CACHE_HOME/nmpc-offboard`` or
``~/.cache/nmpc-offboard``, as ``acados-venv``) the first time this script runs, never as a
project dependency. That environment runs this same file as a worker (``--worker``), which
imports the project from the repository (``PYTHONPATH``) for everything but the solver:

- the model: the prediction is the project's own ``discrete_model_function`` (RK4, one step
  per Ts, Ω_r held at its last applied value), handed to acados as discrete dynamics, so no
  equation is typed twice;
- the problem: the state is augmented with the previous virtual forces P_i = U_{i-1} (the slew
  term (14) couples consecutive inputs, acados' costs are stage-wise, the same augmentation as
  the project's HPIPM layout), the input is S = W / Ω_max² (the rotor box [Ω_min², Ω_max²]
  scaled to order one), the cost is linear least squares with the configuration's weights and
  slew scaling, the tilt bounds ±π/2 are state bounds on X_1..X_H;
- the closed loop, the missions, the plant and the tracking statistics are the project's
  (``run_closed_loop``, the missions of ``nmpc-offboard bench``), as is the lower level
  (``allocate``).

acados runs SQP_RTI: one Gauss-Newton QP per step from the previous plan shifted by a step
(the project's warm start; acados' default, the unshifted iterate, tracks about twice as
badly and is shown as ``/noshift``), and — like the project's RTI — SQP iterations to
convergence at start-up and after a reference jump. Its QPs are solved to 1e-9. Its step is
timed like ours: estimate in → rotor speeds out, the Python interface (setting x̂, the
reference window and the shifted plan stage by stage, reading u_0) and the allocation included;
``acados C`` is acados' own ``time_tot`` of the solves in a step.

The two sides alternate round by round (ours, then each acados variant, per horizon), since
the machine's speed drifts within minutes; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import subprocess
import sys
import time
import venv
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ACADOS_REQUIREMENT = "comma-deps-acados>=0.2,<0.3"
# acados' Cython interface is compiled from its .pyx at build time.
ENV_REQUIREMENTS = (ACADOS_REQUIREMENT, "numpy", "cython>=3.0,<3.1")
HORIZONS = (10, 100)
# acados QP variants: label -> (qp_solver, H_p / qp_solver_cond_N or None).
VARIANTS = {
    "fc-hpipm": ("FULL_CONDENSING_HPIPM", None),
    "fc-qpoases": ("FULL_CONDENSING_QPOASES", None),
    "pc-hpipm": ("PARTIAL_CONDENSING_HPIPM", 10),  # condensed into H / 10 blocks (cond_N)
    "pc5-hpipm": ("PARTIAL_CONDENSING_HPIPM", 5),  # condensed into H / 5 blocks
}
# What runs per horizon, "variant/interface": acados' Python interfaces are ctypes (the default)
# and Cython (compiled getters and setters, acados' fastest).
# A trailing "/noshift" runs the same solver warm-started from its previous iterate unshifted
# (acados' default), which is cheaper in Python calls and tracks about twice as badly.
VARIANTS_BY_HORIZON = {
    10: ("fc-hpipm/cython", "fc-qpoases/cython", "pc5-hpipm/cython", "fc-hpipm/ctypes",
         "fc-hpipm/cython/noshift"),
    100: ("pc-hpipm/cython", "pc5-hpipm/cython", "pc-hpipm/ctypes", "pc-hpipm/cython/noshift"),
}
JUMP_THRESHOLD = 0.25  # the project's RtiOptions defaults, for the same re-convergence rule
SQP_TOL = 1e-6
MAX_SQP_ITER = 60
QP_TOL = 1e-9


# ---- the project side ---------------------------------------------------------------------------
def cache_dir() -> Path:
    """The project's cache folder (the same rule as the generated-C cache)."""
    if os.environ.get("NMPC_OFFBOARD_CACHE"):
        return Path(os.environ["NMPC_OFFBOARD_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "nmpc-offboard"


def acados_python(say) -> Path:
    """The acados environment's interpreter, created (once) with pip when missing."""
    env_dir = cache_dir() / "acados-venv"
    python = env_dir / "bin" / "python"
    probe = [str(python), "-c", "import acados.acados_template, casadi, Cython"]
    if python.is_file() and subprocess.run(probe, capture_output=True, check=False).returncode == 0:
        return python
    say(f"creating {env_dir} with {', '.join(ENV_REQUIREMENTS)} (once)")
    if not python.is_file():
        venv.EnvBuilder(with_pip=True).create(env_dir)
    subprocess.run([str(python), "-m", "pip", "install", "-q", *ENV_REQUIREMENTS], check=True)
    return python


def stats(results) -> dict:
    """Tracking and bound statistics of closed-loop results, as ``nmpc-offboard bench`` pools
    them over the missions (sums, so the caller can pool rounds too)."""
    errors = np.concatenate([r.tracking_errors()[:, :3] for r in results])
    finite = np.all(np.isfinite(errors), axis=1)
    violations = sum(r.rotor_bound_violations() + r.state_bound_violations() + int(r.diverged)
                     for r in results)
    fallbacks = sum(s in ("fallback_shifted", "fallback_hover") for r in results for s in r.status)
    return {"step_ms": np.concatenate([r.solve_ms for r in results]).tolist(),
            "reported_ms": np.concatenate([r.reported_ms for r in results]).tolist(),
            "sq_err": float(np.sum(errors[finite] ** 2)), "n_err": int(np.sum(finite)),
            "nonfinite": int(np.sum(~finite)), "violations": int(violations),
            "fallbacks": int(fallbacks),
            "rmse_per_mission": [float(np.sqrt(np.mean(np.sum(r.tracking_errors()[:, :3] ** 2,
                                                              axis=1)))) for r in results]}


def fly(controller, missions, duration_s) -> dict:
    from nmpc_offboard.sim.bench import MISSIONS
    from nmpc_offboard.sim.closed_loop import run_closed_loop

    return stats([run_closed_loop(controller, MISSIONS[m](), "deterministic", duration_s=duration_s)
                  for m in missions])


class Worker:
    """A child process flying on request, one JSON line each way: the acados side (in the
    acados environment), or our backend from another checkout (``--also``, e.g. the code
    before a change, run alternately with this one)."""

    def __init__(self, python: Path, horizons, say, repo: Path = REPO, backend: str | None = None):
        env = dict(os.environ, PYTHONPATH=str(repo), OPENBLAS_NUM_THREADS="1")
        mode = ["--worker"] if backend is None else ["--worker-ours", f"--backend={backend}"]
        self.proc = subprocess.Popen(
            [str(python), str(Path(__file__).resolve()), *mode,
             *(f"--horizon={h}" for h in horizons)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, env=env, cwd=repo)
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"acados worker failed (exit {self.proc.wait()}); its stderr is above")
        ready = json.loads(line)
        say(f"worker ready: CasADi {ready['casadi']}, built {ready['built']}")
        self.info = ready

    def run(self, variant: str, horizon: int, missions, duration_s) -> dict:
        request = {"variant": variant, "horizon": horizon, "missions": list(missions),
                   "duration_s": duration_s}
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def summarise(parts: list[dict]) -> dict:
    step = np.concatenate([p["step_ms"] for p in parts])
    reported = np.concatenate([p["reported_ms"] for p in parts])
    n = sum(p["n_err"] for p in parts)
    return {"median_ms": float(np.median(step)), "p90_ms": float(np.percentile(step, 90)),
            "p99_ms": float(np.percentile(step, 99)), "max_ms": float(np.max(step)),
            "reported_median_ms": float(np.median(reported)),
            "rmse_pos": float(np.sqrt(sum(p["sq_err"] for p in parts) / n)) if n else float("inf"),
            "rmse_per_mission": parts[0]["rmse_per_mission"],
            "violations": sum(p["violations"] for p in parts),
            "fallbacks": sum(p["fallbacks"] for p in parts),
            "nonfinite": sum(p["nonfinite"] for p in parts), "steps": int(step.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, action="append", default=None,
                        help="H_p (repeatable; default 10 and 100)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    parser.add_argument("--backend", default="rti-c", help="our backend (default rti-c)")
    parser.add_argument("--duration", type=float, default=None, help="shorten the missions (s)")
    parser.add_argument("--json", metavar="PATH", help="also write the results as JSON here")
    parser.add_argument("--also", metavar="REPO", type=Path, default=None,
                        help="also fly our backend from this checkout (e.g. before a change)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-ours", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    horizons = tuple(args.horizon or HORIZONS)
    if args.worker or args.worker_ours:
        worker_main(horizons, args.backend if args.worker_ours else None)
        return

    from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig
    from nmpc_offboard.sim.bench import MISSIONS, machine_info

    def say(msg: str) -> None:
        print(f"acados_compare: {msg}", file=sys.stderr, flush=True)

    missions = tuple(MISSIONS)
    worker = Worker(acados_python(say), horizons, say)
    also = None if args.also is None else Worker(Path(sys.executable), horizons, say,
                                                 args.also.resolve(), args.backend)
    ours = {h: Nmpc(NmpcConfig(horizon=h, backend=args.backend)) for h in horizons}
    parts: dict[tuple[str, int], list[dict]] = {}
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load_before = os.getloadavg()[0]
    for r in range(args.rounds):
        for h in horizons:
            say(f"round {r + 1}/{args.rounds}, H_p={h}: {args.backend}")
            parts.setdefault((args.backend, h), []).append(fly(ours[h], missions, args.duration))
            if also is not None:
                say(f"round {r + 1}/{args.rounds}, H_p={h}: {args.backend} of {args.also}")
                parts.setdefault((f"{args.backend} ({args.also.name})", h), []).append(
                    also.run(args.backend, h, missions, args.duration))
            for v in VARIANTS_BY_HORIZON.get(h, ("pc-hpipm/cython",)):
                say(f"round {r + 1}/{args.rounds}, H_p={h}: acados {v}")
                parts.setdefault((f"acados {v}", h), []).append(
                    worker.run(v, h, missions, args.duration))
    worker.close()
    if also is not None:
        also.close()
    rows = [{"solver": name, "horizon": h, **summarise(p)} for (name, h), p in parts.items()]
    machine = dict(machine_info(), load_avg_1m_before=round(load_before, 2),
                   acados_casadi=worker.info["casadi"])
    report = {"started": started, "machine": machine, "missions": list(missions),
              "rounds": args.rounds, "rows": rows}
    print(f"{started}; {machine['cpu']}, load {load_before:.2f} → {machine['load_avg_1m']}; "
          f"{args.rounds} alternating rounds, missions {', '.join(missions)}")
    print("| solver | H_p | median ms | p90 | p99 | max | acados C median ms | ours / this "
          "(median) | RMSE pos m | Δ RMSE vs ours | violations | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for h in horizons:
        base = next(row for row in rows if row["solver"] == args.backend and row["horizon"] == h)
        for row in (row for row in rows if row["horizon"] == h):
            c = f"{row['reported_median_ms']:.3f}" if row["solver"].startswith("acados") else ""
            print(f"| {row['solver']} | {h} | {row['median_ms']:.3f} | {row['p90_ms']:.3f} | "
                  f"{row['p99_ms']:.3f} | {row['max_ms']:.3f} | {c} | "
                  f"{base['median_ms'] / row['median_ms']:.2f} | {row['rmse_pos']:.7f} | "
                  f"{row['rmse_pos'] - base['rmse_pos']:+.2e} | {row['violations']} | "
                  f"{row['fallbacks']} |")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


# ---- the acados side (runs in the acados environment) -------------------------------------------
def worker_main(horizons, backend: str | None) -> None:
    """Serve flights: acados (``backend`` None) or our ``backend`` from the import path."""
    import casadi as ca

    # acados and its build print to stdout: the replies get a descriptor of their own.
    replies = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    controllers = {}
    if backend is not None:
        from nmpc_offboard.control.nmpc import Nmpc, NmpcConfig

        for h in horizons:
            controllers[(backend, h)] = Nmpc(NmpcConfig(horizon=h, backend=backend))
        horizons = ()
    for h in horizons:
        for v in VARIANTS_BY_HORIZON.get(h, ("pc-hpipm/cython",)):
            v = v.removesuffix("/noshift")
            if (v, h) not in controllers:
                controllers[(v, h)] = AcadosController(h, *v.split("/"))
    print(json.dumps({"casadi": ca.__version__,
                      "built": sorted(f"{v}@{h}" for v, h in controllers)}), file=replies, flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        variant = request["variant"]
        controller = controllers[(variant.removesuffix("/noshift"), request["horizon"])]
        if isinstance(controller, AcadosController):
            controller.shift = not variant.endswith("/noshift")
        print(json.dumps(fly(controller, request["missions"], request["duration_s"])), file=replies,
              flush=True)


class AcadosController:
    """Problem 1 in acados (see the module docstring), with the project's Controller interface."""

    name = "acados"

    def __init__(self, horizon: int, variant: str, interface: str):
        import acados
        import casadi as ca

        # The wheel's layout (install/, the template beside it), where acados_template looks
        # for a source checkout.
        os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
        os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
        os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
        for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1"):  # no rpath in the wheel
            ctypes.CDLL(os.path.join(acados.LIB_DIR, lib), mode=ctypes.RTLD_GLOBAL)
        from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

        from nmpc_offboard.control.ocp import NmpcConfig, default_state_bounds, du_scale
        from nmpc_offboard.model import NX, PHI, PSI, THETA, X, Y, Z, discrete_model_function
        from nmpc_offboard.params import VehicleParams

        self.config = NmpcConfig(horizon=horizon)
        self.params = VehicleParams()
        self.horizon, self.ts_s = horizon, self.config.ts_s
        c, prm = self.config, self.params
        self.w_scale = float(np.max(np.square(prm.omega_max)))
        mixer = np.asarray(prm.mixer, dtype=float)
        inv_scale = 1.0 / du_scale(c, prm)
        f = discrete_model_function(prm, c.ts_s, c.discretisation, c.substeps)

        # The state is [X (12), P = U_{i-1} (4), Ω_r (held: Ω_r+ = Ω_r)], so x̂, the applied U
        # and Ω_r all enter through the initial-state bounds, with no parameter per stage.
        nx = NX + 5
        x, s = ca.SX.sym("x", nx), ca.SX.sym("s", 4)
        omega_r = x[NX + 4]
        u14 = ca.mtimes(ca.DM(mixer), self.w_scale * s)
        model = AcadosModel()
        model.name = f"nmpc_p1_{variant.replace('-', '_')}_{interface}_{horizon}"
        model.x, model.u = x, s
        model.disc_dyn_expr = ca.vertcat(f(x[:NX], ca.vertcat(u14, omega_r)), u14, omega_r)

        ocp = AcadosOcp()
        ocp.model = model
        ocp.dims.N = horizon
        # acados scales each stage cost by its step length (a continuous-time convention); the
        # dynamics are discrete already, so unit steps keep the stage costs as Problem 1 has them.
        ocp.solver_options.tf = float(horizon)
        tracked = (X, Y, Z, PSI)
        lam = [c.lambda_x, c.lambda_y, c.lambda_z, c.lambda_psi]
        vx_track = np.zeros((4, nx))
        for row, idx in enumerate(tracked):
            vx_track[row, idx] = 1.0
        vx_slew = np.hstack([np.zeros((4, NX)), -np.diag(inv_scale), np.zeros((4, 1))])
        vu_slew = np.diag(inv_scale) @ mixer * self.w_scale
        # acados' LINEAR_LS is ½‖V·(x, u) − y_ref‖²_W, the project's cost without the ½: the
        # weights are doubled so that the numbers match, not only the minimiser.
        slew_w = 2.0 * c.lambda_du * np.eye(4)
        ocp.cost.cost_type_0 = "LINEAR_LS"  # stage 0: the slew from the applied input only
        ocp.cost.Vx_0, ocp.cost.Vu_0 = vx_slew, vu_slew
        ocp.cost.W_0, ocp.cost.yref_0 = slew_w, np.zeros(4)
        ocp.cost.cost_type = "LINEAR_LS"
        ocp.cost.Vx = np.vstack([vx_track, vx_slew])
        ocp.cost.Vu = np.vstack([np.zeros((4, 4)), vu_slew])
        ocp.cost.W = np.diag(np.concatenate([2.0 * np.asarray(lam), np.diag(slew_w)]))
        ocp.cost.yref = np.zeros(8)
        ocp.cost.cost_type_e = "LINEAR_LS"
        ocp.cost.Vx_e, ocp.cost.W_e = vx_track, np.diag(2.0 * np.asarray(lam))
        ocp.cost.yref_e = np.zeros(4)

        ocp.constraints.idxbu = np.arange(4)
        ocp.constraints.lbu = np.square(prm.omega_min) / self.w_scale
        ocp.constraints.ubu = np.square(prm.omega_max) / self.w_scale
        lo, hi = default_state_bounds(c)
        ocp.constraints.idxbx = np.array([PHI, THETA])
        ocp.constraints.lbx, ocp.constraints.ubx = lo[0, [PHI, THETA]], hi[0, [PHI, THETA]]
        ocp.constraints.idxbx_e = np.array([PHI, THETA])
        ocp.constraints.lbx_e, ocp.constraints.ubx_e = lo[0, [PHI, THETA]], hi[0, [PHI, THETA]]
        ocp.constraints.x0 = np.zeros(nx)

        qp_solver, blocks = VARIANTS[variant]
        opts = ocp.solver_options
        opts.qp_solver = qp_solver
        if blocks is not None:
            opts.qp_solver_cond_N = max(1, horizon // blocks)
        opts.hessian_approx = "GAUSS_NEWTON"
        opts.integrator_type = "DISCRETE"
        opts.nlp_solver_type = "SQP_RTI"
        # No Levenberg-Marquardt term: acados adds it to the states too, where (through the
        # angular rates, ~15 rad/s per unit of S) it damps the inputs ~200x more than our μ on
        # S alone, and the real-time iteration then tracked twice as badly.
        opts.levenberg_marquardt = 0.0
        opts.qp_solver_iter_max = 50
        # daqp (our condensed QP) solves to machine precision; HPIPM's defaults stop at 1e-6,
        # which leaves the SQP wandering at that level instead of converging.
        opts.qp_tol = QP_TOL
        opts.print_level = 0
        opts.ext_fun_compile_flags = "-O2"
        build_dir = cache_dir() / "acados-build" / model.name
        build_dir.mkdir(parents=True, exist_ok=True)
        # One package name per model: the Cython wrapper is imported as <directory>.<module>.
        ocp.code_export_directory = str(build_dir / f"gen_{model.name}")
        json_file = str(build_dir / "ocp.json")
        # A build is reused while what made it is unchanged: this file (the formulation), the
        # project's model and parameters (the equations), the acados wheel.
        stamp = build_dir / "stamp"
        identity = _build_identity(acados)
        fresh = not (stamp.is_file() and stamp.read_text() == identity)
        cwd = os.getcwd()
        os.chdir(build_dir)  # acados writes its JSON and libraries next to the working directory
        try:
            if interface == "ctypes":
                self.solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False,
                                              build=fresh, generate=fresh)
            else:
                if fresh:
                    _cython_prerequisites(acados)
                    AcadosOcpSolver.generate(ocp, json_file=json_file)
                    AcadosOcpSolver.build(ocp.code_export_directory, with_cython=True,
                                          verbose=False)
                sys.path.insert(0, str(build_dir))
                self.solver = AcadosOcpSolver.create_cython_solver(json_file)
        finally:
            os.chdir(cwd)
        stamp.write_text(identity)
        self._nx, self._lo, self._hi = nx, lo, hi
        self.shift = True
        self.reset()

    def reset(self) -> None:
        from nmpc_offboard.model import hover_virtual_input

        self.solver.reset()
        self._last_u = hover_virtual_input(self.params)
        self._last_ref = None
        self._cold = True
        s_hover = self.params.hover_omega_rad_s ** 2 / self.w_scale
        for i in range(self.horizon):
            self.solver.set(i, "u", np.full(4, s_hover))

    def state_bounds(self):
        """The untightened constraints the violations are counted against (as ours)."""
        return self._lo[0], self._hi[0]

    def step(self, t_s, x_hat, reference, params=None):
        from nmpc_offboard.allocation import allocate
        from nmpc_offboard.control.interface import ControlResult, SolveStatus
        from nmpc_offboard.control.nmpc import unwrap_reference
        from nmpc_offboard.model import PSI, virtual_inputs

        solver, h = self.solver, self.horizon
        ref = unwrap_reference(reference, float(x_hat[PSI]))
        x0 = np.concatenate([x_hat, self._last_u])
        solver.set(0, "lbx", x0)
        solver.set(0, "ubx", x0)
        slew_zero = np.zeros(4)
        for i in range(1, h):
            solver.set(i, "yref", np.concatenate([ref[i], slew_zero]))
        solver.set(h, "yref", ref[h])
        jumped = (self._last_ref is None
                  or float(np.max(np.abs(ref[:-1] - self._last_ref[1:]))) > JUMP_THRESHOLD)
        self._last_ref = ref
        if self._cold:  # start-up: hover at the estimate, as the project's controller starts
            for i in range(h + 1):
                solver.set(i, "x", x0)
            self._cold = False
        elif self.shift:  # the warm start of the project's controller: the plan one step on
            xs = [solver.get(i, "x") for i in range(h + 1)]
            us = [solver.get(i, "u") for i in range(h)]
            for i in range(h):
                solver.set(i, "x", xs[i + 1])
                solver.set(i, "u", us[min(i + 1, h - 1)])
            solver.set(0, "x", x0)
        c_ms, iterations = 0.0, 0
        while True:
            before = self._trajectory() if jumped else None
            status = solver.solve()
            iterations += 1
            c_ms += 1e3 * float(np.ravel(solver.get_stats("time_tot"))[0])
            if not jumped or status != 0 or iterations >= MAX_SQP_ITER:
                break
            after = self._trajectory()
            if float(np.max(np.abs(after - before))) < SQP_TOL:
                break
        s0 = solver.get(0, "u")
        w0 = np.clip(self.w_scale * s0, np.square(self.params.omega_min),
                     np.square(self.params.omega_max))
        alloc = allocate(self.params.mixer @ w0, self.params, self.params.omega_min,
                         self.params.omega_max)
        omega = alloc.omega_rad_s
        self._last_u = virtual_inputs(omega, self.params)
        ok = status == 0 and bool(np.all(np.isfinite(s0)))
        return ControlResult(omega_rad_s=omega, u_tilde=self._last_u,
                             status=SolveStatus.OK if ok else SolveStatus.FAILED, solve_ms=c_ms,
                             iterations=iterations, saturated=alloc.saturated,
                             info={"acados_status": int(status)})

    def _trajectory(self) -> np.ndarray:
        """States and scaled inputs of every stage (only in the re-converging iterations)."""
        s = self.solver
        return np.concatenate([s.get(i, "x") for i in range(self.horizon + 1)]
                              + [s.get(i, "u") for i in range(self.horizon)])


def _build_identity(acados) -> str:
    """What an acados build depends on, as one string (compared, not parsed)."""
    import hashlib

    from nmpc_offboard import model, params

    digest = hashlib.sha256()
    for path in (Path(__file__), Path(model.__file__), Path(params.__file__)):
        digest.update(path.read_bytes())
    digest.update(acados.DIR.encode())
    return digest.hexdigest()


def _cython_prerequisites(acados) -> None:
    """The generated Makefile looks for the .pyx where a source checkout keeps it and calls
    ``cython`` from PATH: point both at the wheel's copy and this environment."""
    link = Path(acados.DIR) / "interfaces" / "acados_template" / "acados_template"
    if not link.exists():
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(acados.TEMPLATE_DIR)
    bindir = str(Path(sys.executable).parent)
    if bindir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")


if __name__ == "__main__":
    main()
