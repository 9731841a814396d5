"""Native kernels: the RK4 loops, linearizations and adjoint sweeps in C++ on Pinocchio's C++ API.

The hot path of a localization is a few thousand small Pinocchio calls per sweep; from Python each costs more in
glue than in dynamics.  ``cpp/`` ports :mod:`featloc.model.dynamics` (mode vector fields and their first and
second derivatives), the inner loop of :func:`featloc.model.hybrid.simulate` and the backward sweep and state
transitions of :func:`featloc.estimation.adjoints.sensitivities`, formula by formula (where fewer Pinocchio passes give
the same quantity, docs/architecture.md lists it); the Python code remains the reference and the fallback, and
``tests/test_native.py`` checks that both agree to rounding.

The library is compiled at first use with the system's C++ compiler (its translation units in parallel, a line
on stderr as each starts and ends and at least every ``HEARTBEAT_S`` s), against the headers and libraries that
the ``pin`` wheel ships and Eigen's headers from ``cmeel-eigen``, and cached in ``$FEATLOC_CACHE_DIR`` (default
``~/.cache/featloc``) under :func:`cache_key`: the sources, flags, compiler version and Pinocchio's version and ABI
configuration, not the environment's path, so every venv with the same Pinocchio reuses one build (it is linked
without an rpath; :func:`load` first loads the current environment's libpinocchio).

``FEATLOC_NATIVE`` selects: ``auto`` (default: use it when it builds, else warn once and use Python), ``0``/``off``
(Python only), ``1``/``require`` (raise when it cannot be built).  ``FEATLOC_THREADS`` sets the linearization's
threads (default: up to 2 of the CPUs, 1 in a process-pool worker).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
import weakref
from pathlib import Path

import numpy as np

from featloc.backend.python import PYTHON
from featloc.model.dynamics import desired_arrays, desired_positions

SOURCE = Path(__file__).with_name("cpp")  # the C++ sources (package data: backend/cpp/*.cpp, *.hpp)
# The translation units, longest first, each with its optimization: robot.cpp is mostly Boost.Serialization's model
# reader (run once per robot), so -O1 there costs nothing at run time and saves compile time; the kernels are -O2.
UNITS = (("robot.cpp", "-O1"), ("dynamics.cpp", "-O2"), ("sweeps.cpp", "-O2"))
HEADERS = ("common.hpp", "robot.hpp")
_DEFINES = ("BOOST_MPL_LIMIT_LIST_SIZE=30", "BOOST_MPL_LIMIT_VECTOR_SIZE=30", "BOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
            "BOOST_FUSION_INVOKE_MAX_ARITY=12", "PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", "NDEBUG")
_FLAGS = ("-std=c++17", "-fPIC", "-fvisibility=hidden", "-fvisibility-inlines-hidden", "-w")
BUILD_TIMEOUT_S = 1800  # seen: about 1 min on 2 cores; far beyond that the compiler is stuck, not slow
HEARTBEAT_S = 10.0  # a progress line at least this often while the compilers run
_lock = threading.Lock()
_state: dict = {}


class NativeUnavailableError(RuntimeError):
    """The native kernels could not be built or loaded (the message says why)."""


class NativeSettingError(ValueError):
    """``FEATLOC_NATIVE`` or ``FEATLOC_THREADS`` has a value featloc does not know (an input error)."""


def mode_setting() -> str:
    """``"auto"``, ``"off"`` or ``"require"`` from ``FEATLOC_NATIVE``."""
    raw = os.environ.get("FEATLOC_NATIVE", "auto").strip().lower()
    if raw in ("0", "off", "false", "no", "python"):
        return "off"
    if raw in ("1", "on", "require", "required", "true", "yes"):
        return "require"
    if raw in ("", "auto"):
        return "auto"
    raise NativeSettingError(f"FEATLOC_NATIVE={raw!r}: expected auto, 0/off or 1/require")


def threads() -> int:
    """Threads of the linearization sweep: ``FEATLOC_THREADS``, else 1 in a worker process of a pool (its siblings
    fill the cores already), else ``min(2, CPUs)``."""
    raw = os.environ.get("FEATLOC_THREADS")
    if raw:
        try:
            value = int(raw)
        except ValueError:
            raise NativeSettingError(f"FEATLOC_THREADS={raw!r}: expected a positive integer") from None
        if value < 1:
            raise NativeSettingError(f"FEATLOC_THREADS={raw!r}: expected a positive integer")
        return value
    import multiprocessing

    if multiprocessing.parent_process() is not None:
        return 1
    return max(1, min(2, _cpu_count()))


@functools.cache
def _cpu_count() -> int:
    # asked at every linearization; os.cpu_count reads the system each time (about 50 us)
    return os.cpu_count() or 1


def _pinocchio_prefix() -> Path:
    import pinocchio

    for parent in Path(pinocchio.__file__).resolve().parents:
        if (parent / "include" / "pinocchio").is_dir() and (parent / "lib").is_dir():
            return parent
    raise NativeUnavailableError(f"Pinocchio's C++ headers were not found above {pinocchio.__file__} "
                            "(the pip wheel 'pin' ships them)")


def _eigen_include(prefix: Path) -> Path:
    candidates = [os.environ.get("EIGEN_INCLUDE_DIR", ""), prefix / "include" / "eigen3"]
    candidates += [Path(p) / "cmeel.prefix" / "include" / "eigen3" for p in sys.path if p]
    candidates += ["/usr/include/eigen3", "/usr/local/include/eigen3"]
    for c in candidates:
        if c and (Path(c) / "Eigen" / "Core").is_file():
            return Path(c)
    raise NativeUnavailableError("Eigen's headers were not found (pip install cmeel-eigen, or set EIGEN_INCLUDE_DIR)")


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
    if not cxx:
        raise NativeUnavailableError("no C++ compiler found (set CXX, or install g++)")
    return cxx


def _sources() -> list[Path]:
    """The C++ files, checked to be there (a wheel built without them as package data has none)."""
    files = [SOURCE / name for name, _ in UNITS] + [SOURCE / name for name in HEADERS]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise NativeUnavailableError(f"the kernels' C++ sources are not installed in {SOURCE} (missing: "
                                     f"{', '.join(missing)}); reinstall featloc from a wheel that ships them")
    return files


def _libraries(lib: Path) -> list[str]:
    """The shared libraries the kernels link against, by file name in Pinocchio's ``lib``."""
    names = ["libpinocchio_default.so"]
    if (lib / "libboost_serialization.so").exists():
        names.append("libboost_serialization.so")
    return names


def _toolchain() -> dict:
    prefix = _pinocchio_prefix()
    return {"cxx": _compiler(), "prefix": prefix, "lib": prefix / "lib", "eigen": _eigen_include(prefix)}


def compile_commands(objdir: Path, tc: dict | None = None) -> list[tuple[str, list[str]]]:
    """``(unit, command)`` for each translation unit, compiling ``SOURCE/unit`` into ``objdir``."""
    tc = tc or _toolchain()
    common = list(_FLAGS) + [f"-D{d}" for d in _DEFINES] + [f"-I{tc['prefix'] / 'include'}", f"-I{tc['eigen']}"]
    return [(name, [tc["cxx"], opt, *common, "-c", str(SOURCE / name), "-o", str(objdir / (name + ".o"))])
            for name, opt in UNITS]


def link_command(objdir: Path, output: Path, tc: dict | None = None) -> list[str]:
    """The command that links the objects into ``output``.  No rpath: the library is shared by every environment
    with the same Pinocchio, and :func:`load` loads the current one's libpinocchio first."""
    tc = tc or _toolchain()
    libs = [f"-l{name[3:-3]}" for name in _libraries(tc["lib"])]
    return [tc["cxx"], "-shared", "-fPIC", *[str(objdir / (name + ".o")) for name, _ in UNITS], "-o", str(output),
            f"-L{tc['lib']}", *libs]


@functools.lru_cache(maxsize=8)
def _compiler_identity(cxx: str) -> str:
    """``cxx --version``'s first line and its target: the compiler part of the cache key."""
    out = []
    for flag in ("--version", "-dumpmachine"):
        try:
            proc = subprocess.run([cxx, flag], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise NativeUnavailableError(f"could not run the C++ compiler {cxx!r}: {exc}") from exc
        if proc.returncode != 0:
            raise NativeUnavailableError(f"the C++ compiler {cxx!r} failed on {flag} (exit {proc.returncode})")
        out.append((proc.stdout.strip().splitlines() or [""])[0])
    return " | ".join(out)


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError:
        return b""


def _abi_config(prefix: Path, eigen: Path) -> list[bytes]:
    """What fixes the binary interface besides the version: Pinocchio's generated config header and the compile
    definitions its CMake package exports, Eigen's and Boost's version headers."""
    import pinocchio

    parts = [f"pinocchio {pinocchio.__version__}".encode(), _read(prefix / "include" / "pinocchio" / "config.hpp")]
    for f in sorted((prefix / "lib" / "cmake" / "pinocchio").glob("*argets.cmake")):
        parts += [line.strip().encode() for line in _read(f).decode(errors="replace").splitlines()
                  if "INTERFACE_COMPILE_DEFINITIONS" in line]
    macros = _read(eigen / "Eigen" / "src" / "Core" / "util" / "Macros.h").decode(errors="replace")
    parts += [line.encode() for line in macros.splitlines()
              if line.startswith("#define EIGEN_") and "_VERSION " in line]
    boost = _read(prefix / "include" / "boost" / "version.hpp").decode(errors="replace")
    parts += [line.encode() for line in boost.splitlines() if line.startswith("#define BOOST_LIB_VERSION")]
    return parts


def cache_key() -> str:
    """The hash naming the cached library: the sources, the commands (with the environment's paths taken out), the
    compiler's version, and Pinocchio's version and ABI configuration.  Not the environment's path, so that every
    venv with the same Pinocchio and compiler shares one build."""
    tc = _toolchain()
    key = hashlib.sha256()
    for f in _sources():
        key.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    obj, out = Path("/OBJ"), Path("/OUT.so")
    # most specific first: Eigen's folder is usually inside Pinocchio's prefix
    subs = [(str(SOURCE), "<src>"), (str(tc["eigen"]), "<eigen>"), (str(tc["prefix"]), "<pinocchio>")]
    for cmd in [c for _, c in compile_commands(obj, tc)] + [link_command(obj, out, tc)]:
        text = " ".join(["<cxx>", *cmd[1:]])
        for path, name in subs:
            text = text.replace(path, name)
        key.update(text.encode() + b"\0")
    key.update(_compiler_identity(tc["cxx"]).encode() + b"\0")
    for part in _abi_config(tc["prefix"], tc["eigen"]):
        key.update(part + b"\0")
    return key.hexdigest()[:16]


def cache_dir() -> Path:
    """Where built kernels are kept (``FEATLOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/featloc``)."""
    raw = os.environ.get("FEATLOC_CACHE_DIR")
    if raw:
        return Path(raw)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "featloc"


def library_path() -> Path:
    """The cached library's path for this source, Pinocchio and compiler (its name is :func:`cache_key`)."""
    return cache_dir() / f"featloc_native_{cache_key()}.so"


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _say(verbose: bool, text: str) -> None:
    if verbose:
        print(f"featloc: {text}", file=sys.stderr, flush=True)


def _tail(text: str) -> str:
    """The last 15 lines of a compiler's output."""
    return "\n".join(text.strip().splitlines()[-15:])


def _reap(proc: subprocess.Popen) -> tuple[int | None, float | None]:
    """``(exit status or None while running, CPU seconds it used or None where unknown)``."""
    if not hasattr(os, "wait4"):
        return proc.poll(), None
    try:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
    except ChildProcessError:  # already reaped
        return proc.poll(), None
    if pid == 0:
        return None, None
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_utime + usage.ru_stime


def _compile_all(jobs: list[tuple[str, list[str]]], workdir: Path, verbose: bool, start: float) -> None:
    """Run the compile commands at once (they are few: one per core or so) and wait for all, printing a line when
    each starts and ends and a heartbeat every ``HEARTBEAT_S`` s; raises on the first failure, ending the others."""
    running: dict[str, tuple[subprocess.Popen, float, Path]] = {}
    total = len(jobs)
    last_line = time.perf_counter()
    try:
        for i, (name, cmd) in enumerate(jobs, 1):
            log = workdir / (name + ".log")
            try:
                with open(log, "w") as fh:
                    proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
            except OSError as exc:
                raise NativeUnavailableError(f"could not run the C++ compiler {cmd[0]!r}: {exc}") from exc
            running[name] = (proc, time.perf_counter(), log)
            _say(verbose, f"[{i}/{total}] compiling {name}")
        done = 0
        while running:
            time.sleep(0.1)
            now = time.perf_counter()
            for name, (proc, t0, log) in list(running.items()):
                rc, cpu = _reap(proc)
                if rc is None:
                    continue
                del running[name]
                if rc != 0:
                    output = _read(log).decode(errors="replace")
                    raise NativeUnavailableError(f"compiling {name} failed (exit {rc}):\n{_tail(output)}")
                done += 1
                cpu_s = "" if cpu is None else f" ({cpu:.0f} s CPU)"
                _say(verbose, f"[{done}/{total}] {name} compiled in {now - t0:.0f} s{cpu_s}")
                last_line = now
            if now - start > BUILD_TIMEOUT_S:
                raise NativeUnavailableError(f"compiling the native kernels took over {BUILD_TIMEOUT_S} s; gave up")
            if running and now - last_line >= HEARTBEAT_S:
                _say(verbose, f"still compiling {', '.join(running)} ({now - start:.0f} s so far)")
                last_line = now
    finally:
        for proc, _, _ in running.values():
            proc.kill()
            proc.wait()


def build(verbose: bool = True) -> Path:
    """Compile the kernels if the cache has none for this configuration; returns the library's path.

    The translation units compile in parallel, then link.  Concurrent processes (batch workers) wait on a lock file
    instead of compiling twice; the library is linked to a temporary name and renamed into place, so a half-written
    file is never loaded."""
    _sources()
    path = library_path()
    if path.is_file():
        return path
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path.parent / ".build.lock", "w")  # held across the build below
    except OSError as exc:
        raise NativeUnavailableError(f"the kernel cache {path.parent} is not writable ({exc}); set "
                                     "FEATLOC_CACHE_DIR to a writable folder") from exc
    with lock:
        try:
            import fcntl  # POSIX; elsewhere concurrent first builds just compile twice (the rename is atomic)

            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                _say(verbose, f"waiting for another process that is compiling the native kernels into {path.parent}")
                fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:
            pass
        if path.is_file():
            return path
        tc = _toolchain()
        workdir = Path(tempfile.mkdtemp(prefix=".build-", dir=path.parent))
        tmp = workdir / "featloc_native.so"
        _say(verbose, f"compiling the native kernels once ({len(UNITS)} files in parallel on {_cpus()} CPUs; about "
             f"1 min on 2 idle cores) into {path}")
        start = time.perf_counter()
        try:
            _compile_all(compile_commands(workdir, tc), workdir, verbose, start)
            cmd = link_command(workdir, tmp, tc)
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
            except (OSError, subprocess.TimeoutExpired) as exc:
                raise NativeUnavailableError(f"linking the native kernels failed: {exc}") from exc
            if proc.returncode != 0:
                raise NativeUnavailableError(f"linking the native kernels failed (exit {proc.returncode}):\n"
                                             f"{_tail(proc.stderr or proc.stdout)}")
            os.replace(tmp, path)
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
        _say(verbose, f"native kernels built in {time.perf_counter() - start:.0f} s")
    return path


def _preload() -> None:
    """Load the current environment's libpinocchio (and Boost.Serialization) globally: the cached library names
    them without a path, so the loader takes the copies already in the process, whichever venv built it."""
    lib = _pinocchio_prefix() / "lib"
    for name in _libraries(lib):
        try:
            ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
        except OSError as exc:
            raise NativeUnavailableError(f"loading {lib / name} failed: {exc}") from exc


_D = ctypes.POINTER(ctypes.c_double)
_SIGNATURES = {
    "fl_last_error": (ctypes.c_char_p, []),
    "fl_robot_new": (ctypes.c_void_p, [ctypes.c_char_p, ctypes.c_long]),
    "fl_robot_free": (None, [ctypes.c_void_p]),
    "fl_robot_nv": (ctypes.c_long, [ctypes.c_void_p]),
    "fl_robot_hessian_form": (ctypes.c_long, [ctypes.c_void_p]),
    "fl_point": (ctypes.c_int, [ctypes.c_void_p, _D, _D, _D, _D, _D, _D, _D, _D, ctypes.c_int, ctypes.c_double]),
    "fl_simulate": (ctypes.c_int, [ctypes.c_void_p, _D, ctypes.c_long, _D, _D, _D, _D, _D, _D, _D, _D, _D, _D,
                                   _D]),
    "fl_linearize": (ctypes.c_int, [ctypes.c_void_p, _D, ctypes.c_long, _D, _D, _D, _D, _D, _D, ctypes.c_int,
                                    ctypes.c_double, ctypes.c_int]),
    "fl_backward": (ctypes.c_int, [ctypes.c_long, ctypes.c_int, _D, _D, _D, _D, _D, _D, _D, _D, _D, _D,
                                   ctypes.c_int]),
    "fl_transition": (ctypes.c_int, [ctypes.c_long, ctypes.c_int, _D, _D, _D, _D]),
}


def load():
    """The loaded library, building it first if needed; raises :class:`NativeUnavailableError`."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]
        if "error" in _state:
            raise _state["error"]
        try:
            path = build()
            _preload()
            lib = ctypes.CDLL(str(path))
            for name, (res, args) in _SIGNATURES.items():
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, args
        except NativeUnavailableError as exc:
            _state["error"] = exc
            raise
        except (OSError, AttributeError) as exc:
            _state["error"] = NativeUnavailableError(f"loading the native kernels failed: {exc}")
            raise _state["error"] from exc
        _state["lib"] = lib
        return lib


def kernels(setting: str | None = None):
    """The library when the native path is enabled and available, else ``None`` (warning once in auto mode).

    ``setting``: ``"auto"``, ``"off"`` or ``"require"`` (default: :func:`mode_setting`, from ``FEATLOC_NATIVE``)."""
    setting = mode_setting() if setting is None else setting
    if setting == "off":
        return None
    try:
        return load()
    except NativeUnavailableError as exc:
        if setting == "require":
            raise
        if not _state.get("warned"):
            _state["warned"] = True
            warnings.warn(f"featloc: native kernels unavailable, using the Python path (about 30x slower): {exc}",
                          RuntimeWarning, stacklevel=3)
        return None


def _ptr(a: np.ndarray | None):
    return None if a is None else a.ctypes.data_as(_D)


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def _last_error(lib) -> str:
    return lib.fl_last_error().decode(errors="replace")


def _checked(lib, rc: int, what: str) -> int:
    """``rc``, or the kernels' own message as a RuntimeError when it is negative (a failed call)."""
    if rc < 0:
        raise RuntimeError(f"native {what} failed: {_last_error(lib)}")
    return rc


class NativeRobot:
    """A robot's model loaded into the kernels (one per :class:`featloc.model.dynamics.DynamicsWorkspace`: it holds
    per-thread Pinocchio ``Data``, so it is not shared between Python threads)."""

    def __init__(self, lib, robot) -> None:
        self._lib = lib
        handle = lib.fl_robot_new(robot.model.saveToString().encode(), int(robot.tip_frame_id))
        if not handle:
            raise NativeUnavailableError(f"the native kernels could not load the model: {_last_error(lib)}")
        self.handle = handle
        self.nv = int(lib.fl_robot_nv(handle))
        # 0/1: the point Jacobian's derivative from Pinocchio's kinematic Hessian (checked at load against the
        # pass-per-joint form), 2: that form itself
        self.hessian_form = int(lib.fl_robot_hessian_form(handle))
        self._finalizer = weakref.finalize(self, lib.fl_robot_free, handle)
        # point()'s arguments and results in buffers whose pointers are made once: the relaxation calls it at
        # every Heun stage of every mode, and converting its eight arrays cost several times the kernel's 4 us
        n, nx = self.nv, 2 * self.nv
        self._pt = {"x": np.empty(nx), "qd": np.empty(n), "qd_dot": np.empty(n), "f": np.empty(nx),
                    "A": np.empty((nx, nx)), "ft": np.empty(nx), "T": np.empty((n, nx, nx))}
        self._pt_ptr = {k: _ptr(a) for k, a in self._pt.items()}
        self._param_ptrs: dict[int, tuple] = {}
        self._params_tmp: np.ndarray | None = None  # a converted copy of uncached parameters, alive for its call

    def _check(self, rc: int, what: str) -> int:
        return _checked(self._lib, rc, what)

    def point(self, mode_params: np.ndarray, x, qd, qd_dot, derivatives: bool = True, second: bool = False,
              central: bool = False, fd_step: float = 1e-6):
        """``(f, A, ft, T)`` at one state (A, ft, T ``None`` unless asked)."""
        b, ptr = self._pt, self._pt_ptr
        b["x"][:], b["qd"][:], b["qd_dot"][:] = x, qd, qd_dot
        want_T = derivatives and second
        self._check(self._lib.fl_point(self.handle, self._params_ptr(mode_params), ptr["x"], ptr["qd"], ptr["qd_dot"],
                                       ptr["f"], ptr["A"] if derivatives else None, ptr["ft"] if derivatives else None,
                                       ptr["T"] if want_T else None, int(central), float(fd_step)), "point")
        return (b["f"].copy(), b["A"].copy() if derivatives else None, b["ft"].copy() if derivatives else None,
                b["T"].copy() if want_T else None)

    def _params_ptr(self, params: np.ndarray):
        """The pointer to a mode's parameters, made once per array (the backend caches one array per mode)."""
        hit = self._param_ptrs.get(id(params))
        if hit is None or hit[0] is not params:
            arr = _c(params)
            if arr is not params:  # a converted copy: not cached, so that the caller's later writes count
                self._params_tmp = arr
                return _ptr(arr)
            if len(self._param_ptrs) > 64:  # a caller passing fresh arrays: do not grow without bound
                self._param_ptrs.clear()
            hit = self._param_ptrs[id(params)] = (params, _ptr(arr))
        return hit[1]

    def simulate(self, mode_params, nodes, qd_nodes, qd_mid, x0, xr_nodes=None, xr_mid=None, Q=None,
                 step_costs: np.ndarray | None = None):
        """RK4 through one segment: ``(X, F, J, finite)``; ``step_costs`` (m - 1,) receives each step's share
        of J (the terms J sums, in order)."""
        m, nx = nodes.size, 2 * self.nv
        X = np.empty((m, nx))
        F = np.empty((m, nx))
        J = ctypes.c_double(0.0)
        if xr_nodes is not None:
            xr_nodes, xr_mid, Q = _c(xr_nodes), _c(xr_mid), _c(Q)
        rc = self._check(self._lib.fl_simulate(
            self.handle, _ptr(mode_params), m, _ptr(_c(nodes)), _ptr(_c(qd_nodes)), _ptr(_c(qd_mid)), _ptr(_c(x0)),
            _ptr(xr_nodes), _ptr(xr_mid), _ptr(Q), _ptr(X), _ptr(F), ctypes.byref(J), _ptr(step_costs)),
            "simulation")
        return X, F, float(J.value), rc == 0

    def linearize(self, mode_params, X, qd, qd_dot, second: bool = False, central: bool = False,
                  fd_step: float = 1e-6, want_ft: bool = True):
        """``(A, ft, T)`` at every row of ``X``: D1f (k, nx, nx), D2f (k, nx) and D1^2 a (k, n, nx, nx)."""
        X = _c(X)
        k, nx, n = X.shape[0], 2 * self.nv, self.nv
        A = np.empty((k, nx, nx))
        ft = np.empty((k, nx)) if want_ft else None
        T = np.empty((k, n, nx, nx)) if second else None
        self._check(self._lib.fl_linearize(self.handle, _ptr(mode_params), k, _ptr(X), _ptr(_c(qd)), _ptr(_c(qd_dot)),
                                           _ptr(A), _ptr(ft), _ptr(T), int(central), float(fd_step), threads()),
                    "linearization")
        return A, ft, T


def backward(lib, psi, Om, h, A_nodes, A_mid, T_nodes, T_mid, e_nodes, e_mid, Q, omega: bool = True):
    """One segment of the backward psi/Omega sweep (quadratic cost), in place on ``psi`` and ``Om``; ``omega``
    with no ``T``: the Gauss-Newton Omega (no psi . D1^2 f term)."""
    m, nx = A_nodes.shape[0], A_nodes.shape[1]
    rc = lib.fl_backward(m, nx, _ptr(_c(h)), _ptr(_c(A_nodes)), _ptr(_c(A_mid)), _ptr(None if T_nodes is None else
                                                                                      _c(T_nodes)),
                         _ptr(None if T_mid is None else _c(T_mid)), _ptr(_c(e_nodes)), _ptr(_c(e_mid)), _ptr(_c(Q)),
                         _ptr(psi), _ptr(Om), int(omega))
    _checked(lib, rc, "adjoint sweep")


def transition(lib, h, A_nodes, A_mid) -> np.ndarray:
    """Phi over one segment from its linearization."""
    m, nx = A_nodes.shape[0], A_nodes.shape[1]
    P = np.empty((nx, nx))
    rc = lib.fl_transition(m, nx, _ptr(_c(h)), _ptr(_c(A_nodes)), _ptr(_c(A_mid)), _ptr(P))
    _checked(lib, rc, "transition")
    return P


def status() -> dict:
    """What the native path is: setting, library path (building it if needed), threads, or the reason it is off."""
    info = {"setting": mode_setting(), "threads": threads(), "source": str(SOURCE)}
    if info["setting"] == "off":
        return {**info, "available": False, "reason": "FEATLOC_NATIVE=0"}
    try:
        load()
    except NativeUnavailableError as exc:
        return {**info, "available": False, "reason": str(exc)}
    return {**info, "available": True, "library": str(library_path())}


_NO_KERNEL_WARNED: set[type] = set()


class NativeBackend:
    """The hot path in the C++ kernels, for one robot (one :class:`NativeRobot`, so one per workspace).

    A mode class the kernels do not implement (``mode.native_params()`` is None, e.g. a new
    :class:`~featloc.model.dynamics.ModeDynamics` subclass) and a non-quadratic loss's cost terms run on the
    Python backend, with a warning once per mode class: the same algorithm, about 25x slower."""

    name = "native"

    def concurrency(self) -> int:
        """:func:`threads`: a simulation runs in the kernels with the GIL released, so threads overlap."""
        return threads()

    def __init__(self, lib, robot) -> None:
        self.lib = lib
        self.robot = NativeRobot(lib, robot)
        self._mode_params: dict[int, tuple] = {}

    def _params(self, mode):
        # cached per mode (an immutable description): the relaxation asks at every Heun stage of every mode
        hit = self._mode_params.get(id(mode))
        if hit is not None and hit[0] is mode:
            return hit[1]
        params = mode.native_params()
        if params is None and type(mode) not in _NO_KERNEL_WARNED:
            _NO_KERNEL_WARNED.add(type(mode))
            warnings.warn(f"featloc: {type(mode).__name__} has no native kernel (native_params() is None); its "
                          "segments run on the Python backend, about 25x slower", RuntimeWarning, stacklevel=4)
        if params is not None:
            params = _c(params)
            params.setflags(write=False)
        self._mode_params[id(mode)] = (mode, params)  # the mode is held, so its id is not reused
        return params

    def point(self, mode, x: np.ndarray, t: float, ws, derivatives: bool = True):
        """:meth:`featloc.backend.python.PythonBackend.point` in the kernels."""
        params = self._params(mode)
        if params is None:
            return PYTHON.point(mode, x, t, ws, derivatives)
        qd, qd_dot = ws.desired(mode.controller.desired, t)
        f, A, _, _ = self.robot.point(params, x, qd, qd_dot, derivatives=derivatives, fd_step=mode.fd_step)
        return f, A

    def segment(self, mode, i: int, nodes: np.ndarray, x: np.ndarray, ws, xr_nodes=None, xr_mid=None, loss=None,
                step_costs: np.ndarray | None = None):
        """:meth:`featloc.backend.python.PythonBackend.segment` in the kernels."""
        params = self._params(mode)
        if params is None or (xr_nodes is not None and not loss.quadratic):
            return PYTHON.segment(mode, i, nodes, x, ws, xr_nodes, xr_mid, loss, step_costs)
        m = nodes.size
        # q_d at the nodes and step midpoints in one spline call (RK4 reads no desired rates)
        qd = desired_positions(mode.controller.desired, np.concatenate((nodes, nodes[:-1] + 0.5 * np.diff(nodes))))
        Q = loss.weights if xr_nodes is not None else None
        X, F, J, finite = self.robot.simulate(params, nodes, qd[:m], qd[m:], x, xr_nodes, xr_mid, Q, step_costs)
        if not finite:
            raise FloatingPointError(f"the trajectory diverged in segment {i} ({mode.name or 'mode'})")
        return X, F, J

    def linearize(self, mode, X: np.ndarray, t: np.ndarray, ws, *, second: bool = False, central: bool = False,
                  want_ft: bool = True):
        """:meth:`featloc.backend.python.PythonBackend.linearize` in the kernels (two threads)."""
        params = self._params(mode)
        if params is None:
            return PYTHON.linearize(mode, X, t, ws, second=second, central=central, want_ft=want_ft)
        qd, qd_dot = desired_arrays(mode.controller.desired, t)
        A, ft, T = self.robot.linearize(params, X, qd, qd_dot, second=second, central=central, fd_step=mode.fd_step,
                                        want_ft=want_ft)
        return A, ft, (T if second else None)

    def backward(self, psi, Om, h, A_nodes, A_mid, T_nodes, T_mid, e_nodes, e_mid, loss):
        """:meth:`featloc.backend.python.PythonBackend.backward` in the kernels (the quadratic cost only)."""
        if not loss.quadratic:
            return PYTHON.backward(psi, Om, h, A_nodes, A_mid, T_nodes, T_mid, e_nodes, e_mid, loss)
        psi = np.array(psi, dtype=float)
        hessian = Om is not None
        Om = np.array(Om, dtype=float) if hessian else np.zeros((psi.size, psi.size))
        backward(self.lib, psi, Om, h, A_nodes, A_mid, T_nodes if hessian else None, T_mid if hessian else None,
                 e_nodes, e_mid, loss.weights, hessian)
        return psi, (Om if hessian else None)

    def transition(self, h, A_nodes, A_mid) -> np.ndarray:
        """:meth:`featloc.backend.python.PythonBackend.transition` in the kernels."""
        return transition(self.lib, h, A_nodes, A_mid)
