"""Generated C for CasADi functions: compile once with the system compiler, cache, reload.

CasADi's virtual machine evaluates a fused NMPC step (linearisation + QP) in about a millisecond;
the same function as generated C compiled with ``-O3`` runs several times faster
(DESIGN.md §8). Compiling takes 5-50 s, so the shared library is cached under the user cache
directory, keyed by a hash of the generated source (which encodes the model, the parameters and
the configuration) plus the compiler and flags — or, when the caller gives ``key_parts`` (the
configuration, the parameters and a digest of the source files that build the function), by
those, which spares generating megabytes of C at every start: the second build of the same
controller loads the library in milliseconds. When no compiler works (none installed, ``CC``
pointing nowhere, a compile error) :func:`compile_cached` returns ``None`` and says why, and
the caller keeps the interpreted function — slower, same numbers.

This module is build infrastructure, not numerics: it runs subprocesses, touches the file system
and measures how long a compilation takes (through the injected ``clock``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

Log = Callable[[str], None]

CACHE_ENV = "NMPC_OFFBOARD_CACHE"
# -O1, not -O3: the condensed step is megabytes of straight-line C, and measured at H_p = 10 on
# a busy 2-core machine -O1 compiled in 9 s against 113 s for -O3 and ran 9 % slower
# (0.175 vs 0.161 ms); the HPIPM step's time is spent in the HPIPM library, not in this code.
NATIVE_FLAG = "-march=native"
DEFAULT_CFLAGS: tuple[str, ...] = ("-O1", NATIVE_FLAG, "-fPIC", "-shared")
COMPILE_TIMEOUT_S = 600.0
# Wall clock handed to backends that report their own solve time (numeric modules take time as
# an argument and never import ``time`` themselves).
DEFAULT_CLOCK: Callable[[], float] = time.perf_counter

# CasADi 3.8's generated HPIPM call copies a partly initialised ``d_ocp_qp_ipm_arg`` over the
# one HPIPM created: five fields (dual_gap_max, lam0_min, t0_min, t0_init, update_fact_exit)
# hold stack garbage and the solver returns "max iterations" on every call. The patch takes
# those fields from HPIPM's own defaults for the same mode.
_HPIPM_ARG_COPY = "memcpy(&myarg, &p->hpipm_options, sizeof(struct d_ocp_qp_ipm_arg));"
_HPIPM_ARG_FIX = (
    "d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) p->hpipm_options.mode, &myarg);\n"
    "    { struct d_ocp_qp_ipm_arg nmpc_fix = p->hpipm_options;\n"
    "      nmpc_fix.dual_gap_max = myarg.dual_gap_max; nmpc_fix.lam0_min = myarg.lam0_min;\n"
    "      nmpc_fix.t0_min = myarg.t0_min; nmpc_fix.t0_init = myarg.t0_init;\n"
    "      nmpc_fix.update_fact_exit = myarg.update_fact_exit; nmpc_fix.memsize = myarg.memsize;\n"
    "      memcpy(&myarg, &nmpc_fix, sizeof(struct d_ocp_qp_ipm_arg)); }"
)


@dataclass(frozen=True)
class BuildInfo:
    """What :func:`compile_cached` did, for logs and tests."""

    library: Path | None  # the shared library loaded, None when falling back
    compiled: bool  # True when this call ran the compiler (a cache miss)
    compile_s: float  # compiler wall time, 0 when the cache was hit
    reason: str  # one line: "cache hit", "compiled", or why the fallback was taken


def cache_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where libraries are kept: ``$NMPC_OFFBOARD_CACHE``, else ``$XDG_CACHE_HOME/nmpc-offboard``,
    else ``~/.cache/nmpc-offboard``."""
    env = os.environ if env is None else env
    if env.get(CACHE_ENV):
        return Path(env[CACHE_ENV])
    base = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "nmpc-offboard"


def find_compiler(env: Mapping[str, str] | None = None) -> str | None:
    """The C compiler to use: ``$CC`` if set (and only it), else ``gcc`` or ``cc`` on PATH."""
    env = os.environ if env is None else env
    requested = env.get("CC")
    if requested:
        return shutil.which(requested)
    return shutil.which("gcc") or shutil.which("cc")


def casadi_dirs() -> tuple[Path, Path]:
    """(include dir, library dir) of the installed CasADi, which ships HPIPM, BLASFEO, daqp."""
    root = Path(ca.__file__).resolve().parent
    return root / "include", root


def generate_source(fn: ca.Function, directory: Path, export: Sequence[str] = ()) -> Path:
    """Write ``fn`` as C into ``directory`` and apply the known fixes; returns the file.

    ``export`` names functions ``fn`` calls that the library exports too (loadable with
    :func:`casadi.external` by name); their code is generated once, shared with ``fn``.
    """
    name = f"{fn.name()}.c"
    cg = ca.CodeGenerator(name, {"with_header": False})
    cg.add(fn)
    for dependency in export:
        cg.add(fn.find_function(dependency))
    cg.generate(str(directory) + os.sep)
    path = directory / name
    source = path.read_text()
    if _HPIPM_ARG_COPY in source:
        source = source.replace(_HPIPM_ARG_COPY, _HPIPM_ARG_FIX)
    path.write_text(source)
    return path


def library_key(source: str, compiler: str, cflags: Sequence[str], libs: Sequence[str]) -> str:
    """Hash of everything the library depends on: source (model + configuration), compiler,
    flags, linked libraries, the CasADi version whose runtime headers the source includes, and
    the CPU (``-march=native`` code must not be loaded on another machine sharing the cache)."""
    digest = hashlib.sha256()
    for part in (source, compiler, " ".join(cflags), " ".join(libs), ca.__version__, _cpu_model()):
        digest.update(part.encode())
        digest.update(b"\0")
    return digest.hexdigest()[:24]


def source_digest(paths: Sequence[Path]) -> str:
    """Hash of source files (the code that builds a function is part of its identity)."""
    digest = hashlib.sha256()
    for path in sorted(paths):
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()


def compile_cached(
    fn: ca.Function | Callable[[], ca.Function],
    libs: Sequence[str] = (),
    log: Log | None = None,
    env: Mapping[str, str] | None = None,
    cflags: Sequence[str] = DEFAULT_CFLAGS,
    clock: Callable[[], float] = time.perf_counter,
    key_parts: Sequence[str] | None = None,
    name: str | None = None,
    export: Sequence[str] = (),
) -> tuple[ca.Function | None, BuildInfo]:
    """Load ``fn`` as compiled C, compiling it on a cache miss; ``(None, info)`` on any failure.

    ``libs`` are linked from CasADi's directory (e.g. ``("hpipm", "blasfeo")`` for an HPIPM
    call). ``log`` receives one line before a compilation starts (what and where) and one after
    (how long), so a first run says why it is slow.

    ``fn`` may be a builder of the function, with its ``name`` and ``key_parts``: on a cache hit
    it is then never called (building the RTI step symbolically is a third of a second of every
    start-up). A built function must carry that name (the library's symbol). ``export`` is
    passed to :func:`generate_source` (load those with ``casadi.external`` from
    ``info.library``).
    """
    say = log or (lambda _msg: None)
    if isinstance(fn, ca.Function):
        built, name = fn, fn.name()
    elif name is None or key_parts is None:
        raise ValueError("compile_cached: a builder needs its function's name and key_parts")
    else:
        built = None

    def function() -> ca.Function:
        nonlocal built
        if built is None:
            built = fn()
            if built.name() != name:
                raise ValueError(f"compile_cached: the builder made {built.name()!r}, not {name!r}")
        return built

    compiler = find_compiler(env)
    if compiler is None:
        requested = (os.environ if env is None else env).get("CC")
        why = f"C compiler {requested!r} not found" if requested else "no C compiler (gcc, cc) found"
        return _interpreted(name, why, say)
    loaded, info, failed = _compile_and_load(function, name, libs, say, env, tuple(cflags),
                                             clock, key_parts, compiler, tuple(export))
    portable = tuple(f for f in cflags if f != NATIVE_FLAG)
    if failed and portable != tuple(cflags):
        # -march=native is per machine (the cache key has the CPU); a compiler that rejects it
        # (another architecture, an old gcc, clang on some targets) still builds portable code.
        say(f"{name}: {info.reason}; retrying without {NATIVE_FLAG}")
        first_s = info.compile_s
        loaded, info, failed = _compile_and_load(function, name, libs, say, env, portable, clock,
                                                 key_parts, compiler, tuple(export))
        info = dataclasses.replace(info, compile_s=first_s + info.compile_s)
    if failed:
        return _interpreted(name, info.reason, say, compiled=info.compiled, elapsed_s=info.compile_s)
    return loaded, info


def _compile_and_load(function: Callable[[], ca.Function], name: str, libs: Sequence[str],
                      say: Log, env: Mapping[str, str] | None, cflags: tuple[str, ...],
                      clock: Callable[[], float], key_parts: Sequence[str] | None, compiler: str,
                      export: tuple[str, ...] = ()) -> tuple[ca.Function | None, BuildInfo, bool]:
    """One attempt of :func:`compile_cached` with these flags: load the cached library or
    compile it. The flag is True when the compiler failed (worth a retry with other flags)."""
    include, libdir = casadi_dirs()
    link = [f"-L{libdir}", f"-Wl,-rpath,{libdir}", *(f"-l{lib}" for lib in libs), "-lm"]
    with tempfile.TemporaryDirectory(prefix="nmpc-codegen-") as tmp:
        src = None
        if key_parts is None:
            src = generate_source(function(), Path(tmp), export)
            identity = src.read_text()
        else:
            identity = "\0".join([name, *export, *key_parts])
        key = library_key(identity, compiler, cflags, link)
        target = cache_dir(env) / f"{name}-{key}.so"
        if target.is_file():
            loaded = _load(name, target, say)
            if loaded is not None:
                return loaded, BuildInfo(target, False, 0.0, "cache hit"), False
        if src is None:
            src = generate_source(function(), Path(tmp), export)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            why = f"cache directory {target.parent} not writable ({exc.strerror})"
            return (*_interpreted(name, why, say), False)
        say(f"compiling {name} ({src.stat().st_size // 1024} KiB of C) with {compiler} "
            f"{' '.join(cflags)} into {target} (once per model and configuration; this can take "
            "minutes)")
        partial = Path(tmp) / target.name
        cmd = [compiler, *cflags, f"-I{include}", str(src), "-o", str(partial), *link]
        elapsed, why = _run_compiler(cmd, clock)
        if why is not None:
            return None, BuildInfo(None, elapsed is not None, elapsed or 0.0, why), True
        _publish(partial, target)
    say(f"compiled {name} in {elapsed:.1f} s")
    loaded = _load(name, target, say)
    if loaded is None:
        return None, BuildInfo(None, True, elapsed, "compiled library failed to load"), False
    return loaded, BuildInfo(target, True, elapsed, "compiled"), False


def _interpreted(name: str, why: str, say: Log, compiled: bool = False, elapsed_s: float = 0.0
                 ) -> tuple[None, BuildInfo]:
    """No compiled library (say why, once): the caller falls back to the CasADi function."""
    say(f"{name}: {why}; using the interpreted CasADi function (slower)")
    return None, BuildInfo(None, compiled, elapsed_s, why)


def _run_compiler(cmd: Sequence[str], clock: Callable[[], float]) -> tuple[float | None, str | None]:
    """Run the compiler: (seconds it took or None if it did not run, why it failed or None)."""
    start = clock()
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"compiler failed to run: {exc}"
    elapsed = clock() - start
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        return elapsed, f"compiler exited with {done.returncode}: {tail}"
    return elapsed, None


def _publish(partial: Path, target: Path) -> None:
    """Atomic publish: a concurrent process sees either no library or a complete one."""
    fd, staging = tempfile.mkstemp(dir=target.parent, suffix=".so.part")
    os.close(fd)
    shutil.copyfile(partial, staging)
    os.chmod(staging, 0o755)  # mkstemp makes it private; a library is readable like any other
    os.replace(staging, target)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            flags = model = ""
            for line in fh:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and not flags:
                    flags = line.split(":", 1)[1].strip()
            return f"{platform.machine()} {model} {flags}"
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _load(name: str, path: Path, say: Log) -> ca.Function | None:
    try:
        return ca.external(name, str(path), {"record_time": True})
    except RuntimeError as exc:
        say(f"{name}: cannot load {path} ({str(exc).splitlines()[-1]}); rebuilding or falling back")
        return None
