"""Compiled CasADi Functions: C code generated once, built with the system's compiler and cached on disk keyed by
the hash of the Function's serialised form (the structure of a model, never its data), and in memory: CasADi's own
C (gcc -O1, `compiled`), and the row-vectorised kernels of per-row Functions (C written here, -O2, built by a
background child while the caller evaluates on the row interpreter of models.rowvm: RowKernel; a marker file
NAME.so.building beside a library in flight).

Used by the least-squares evaluator (solvers.evaluator) and by the chain's forward kinematics over many rows.
``$KINECAL_CACHE`` sets the cache folder (default ~/.cache/kinecal); the libraries live in its ``jit`` folder.
``$KINECAL_ROW_KERNEL`` (row_mode): 0 turns the kernels and the interpreter off (CasADi's compiled map),
``interpreter`` runs the interpreter alone, ``wait`` waits for a kernel's build.
"""
from __future__ import annotations

import atexit
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import warnings

import casadi as ca

from .common import BoundedCache

_COMPILED = BoundedCache(64)  # keyed by the hash of a Function's serialised form
_WARNED: set = set()  # compile failures already reported in this process (one line each)


class CompileWarning(RuntimeWarning):
    """The C compiler failed: the function is evaluated another way (CasADi's virtual machine for `compiled`; the
    row interpreter or CasADi's compiled map for a row kernel): slower, the same numbers."""


def _failure_text(e: BaseException, cc: str) -> str:
    """One line naming why the compile failed: the compiler's first error line, a missing compiler, a timeout or
    the operating system's error (a cache folder that cannot be written, say)."""
    if isinstance(e, subprocess.CalledProcessError):
        err = (e.stderr or b"").decode(errors="replace") + (e.stdout or b"").decode(errors="replace")
        lines = [ln.strip() for ln in err.splitlines() if ln.strip()]
        first = next((ln for ln in lines if "error" in ln.lower()), lines[0] if lines else f"exit status {e.returncode}")
        return f"{cc}: {first}"
    if isinstance(e, subprocess.TimeoutExpired):
        return f"{cc}: no result after {e.timeout:.0f} s"
    if isinstance(e, FileNotFoundError) and e.filename in (cc, None):
        return f"compiler '{cc}' not found (set CC)"
    return f"{type(e).__name__}: {e}"


def cache_dir() -> str:
    d = os.environ.get("KINECAL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "kinecal")
    os.makedirs(os.path.join(d, "jit"), exist_ok=True)
    return os.path.join(d, "jit")


def _build_key(fun: ca.Function, cc: str, build: str = "-O1") -> str:
    """The cache key: the Function's serialised form and what the library's binary depends on besides it (the
    platform, the machine architecture, CasADi's version: its generated C and calling convention, the compiler and
    `build`, how it is built: flags, generator version), so that a cache folder shared by different machines (a
    network drive of cluster workers) never hands one a library built for another."""
    env = f"{sys.platform}|{platform.machine()}|casadi {ca.__version__}|{cc}|{build}"
    return hashlib.sha256((env + "\n" + fun.serialize()).encode()).hexdigest()[:24]


def row_mode() -> str:
    """$KINECAL_ROW_KERNEL (read at each use: tests and benchmarks change it): "off" (0, off, false, no: CasADi's
    compiled map), "interpreter" (the row interpreter alone, no kernel built), "wait" (wait for a kernel's build), or
    "on"."""
    mode = os.environ.get("KINECAL_ROW_KERNEL", "1").strip().lower()
    if mode in ("0", "off", "false", "no"):
        return "off"
    return mode if mode in ("interpreter", "wait") else "on"


def _compile_cmd(cc: str, flags, c_file: str, out: str) -> list:
    """The compiler's command for a shared library `out` from `c_file`."""
    return [cc, *flags, "-fPIC", "-shared", c_file, "-o", out, "-lm"]


def _marker(so: str) -> str:
    """The marker file of a background build of the library `so` (created by the process that starts it)."""
    return so + ".building"


def _stage(name: str, src: str):
    """(folder, C file, library path) of a build of `src` in a new folder inside the cache folder (the rename of the
    library into place then stays on one filesystem)."""
    tmp = tempfile.mkdtemp(dir=cache_dir())
    c_file, tmp_so = os.path.join(tmp, name + ".c"), os.path.join(tmp, name + ".so")
    with open(c_file, "w") as fh:
        fh.write(src)
    return tmp, c_file, tmp_so


def _spawn_build(args, stderr=subprocess.DEVNULL):
    """The background build child (_BUILD_CHILD) with its argv, in the caller's session and a process group of its
    own; -I: it imports nothing of the working directory or the environment's paths."""
    return subprocess.Popen([sys.executable, "-I", "-c", _BUILD_CHILD, *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=stderr, process_group=0)


def _build_library(name: str, write_source, cc: str, flags) -> str:
    """Compile the C file that write_source(folder) writes into `folder` (returning its path) to the shared library
    name.so of the cache folder: built in a temporary folder inside the cache folder and renamed into place (one
    filesystem: the rename is atomic whatever filesystem the system's temporary folder is on, and parallel processes
    never load a half-written library). Raises OSError or SubprocessError when the compiler fails."""
    so = os.path.join(cache_dir(), name + ".so")
    with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
        src = write_source(tmp)
        tmp_so = os.path.join(tmp, name + ".so")
        subprocess.run(_compile_cmd(cc, flags, src, tmp_so), check=True, capture_output=True, timeout=600)
        os.replace(tmp_so, so)
    return so


def _warn_once(what: str, why: str, instead: str):
    """A CompileWarning, one line per distinct failure in this process (not one per function)."""
    if why not in _WARNED:
        _WARNED.add(why)
        warnings.warn(f"compiling {what} failed ({why}); {instead}", CompileWarning, stacklevel=3)


def _load(fun: ca.Function, so: str):
    """ca.external of the library, or None when it cannot be loaded (a truncated file, another machine's build)."""
    try:
        return ca.external(fun.name(), so)
    except RuntimeError:
        return None


def compiled(fun: ca.Function, enable: bool = True) -> tuple[ca.Function, dict]:
    """`fun` compiled to a shared library (gcc -O1), cached in memory and on disk by the hash of its serialised
    form. The library is built in a temporary folder inside the cache folder and renamed into place (one filesystem:
    the rename is atomic whatever filesystem the system's temporary folder is on). When the compile fails: a
    CompileWarning (one line naming the compiler's error), and `fun` itself, evaluated by CasADi's virtual machine.
    Returns (function, info)."""
    if not enable:
        return fun, {"compiled": False, "compile_s": 0.0}
    cc = os.environ.get("CC", "gcc")
    key = _build_key(fun, cc)
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit, {"compiled": True, "compile_s": 0.0, "cache": "memory"}
    so = os.path.join(cache_dir(), f"kc_{key}.so")
    t0 = time.perf_counter()
    info = {"compiled": True, "cache": "disk"}
    ext = _load(fun, so) if os.path.exists(so) else None
    if ext is None and os.path.exists(so):  # unloadable: built again below, replacing it
        info["replaced_unloadable"] = True
    if ext is None:
        info["cache"] = "miss"
        name = f"kc_{key}"

        def source(tmp):
            cg = ca.CodeGenerator(name + ".c", {"with_header": False})
            cg.add(fun)
            cg.generate(tmp + os.sep)
            return os.path.join(tmp, name + ".c")

        uncompiled = "evaluating it uncompiled (slower, same numbers)"
        try:
            _build_library(name, source, cc, ("-O1",))
        except (OSError, subprocess.SubprocessError) as e:
            why = _failure_text(e, cc)
            _warn_once(fun.name(), why, uncompiled)
            return fun, {"compiled": False, "compile_s": time.perf_counter() - t0, "cache": "failed", "error": why}
        ext = _load(fun, so)
        if ext is None:  # built but not loadable (a broken toolchain): say so once and evaluate uncompiled
            why = f"{cc}: the library it built cannot be loaded"
            _warn_once(fun.name(), why, uncompiled)
            return fun, {"compiled": False, "compile_s": time.perf_counter() - t0, "cache": "failed", "error": why}
    _COMPILED.put(key, ext)
    info["compile_s"] = time.perf_counter() - t0
    return ext, info


# -- row-vectorised kernels ------------------------------------------------------------------------------------------
# A per-row SX Function f(x, q, y, w) -> dense outputs evaluated over n rows (x shared) by C code generated here from
# f's instructions: the instructions of x alone once, then the rows a few at a time, each work value a GCC vector of
# one value per row (element-wise + - * / are the IEEE operations of the scalar code; the other operations are the
# scalar expressions CasADi's C writes, lane by lane, the same libm calls), compiled without floating-point
# contraction: the same bits as CasADi's compiled map but for the sign and payload of a NaN made from two NaNs (x86
# returns the first operand's, and gcc orders the operands of + and * as it likes, in CasADi's code too; a copysign
# of such a NaN then differs). x86-64 only: there CasADi's -O1 build has no FMA to contract to; elsewhere (aarch64)
# it may contract, and the CasADi map stays. Measured (tiago, 66 parameters, 256 rows): 0.22 ms with AVX (4 rows a
# vector), 0.48 ms with SSE2 (2 rows), against 1.1 ms for CasADi's map.
_ROW_VERSION = "rows-3"
_ROW_KERNELS = BoundedCache(64)


@functools.lru_cache(maxsize=1)
def _row_target():
    """(lanes, compiler flags) for this machine, or None (not x86-64); read once per process."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    avx = False
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    avx = "avx" in line.split()
                    break
    except OSError:
        pass
    # fmin and fmax called in libm, as CasADi's -O1 build calls them: gcc's -O2 inline code returns the other of
    # +0.0 and -0.0 when both are zeros (tests/test_row_kernel.py found it)
    base = ("-O2", "-ffp-contract=off", "-fno-builtin-fmin", "-fno-builtin-fmax", "-Wno-psabi")
    return (4, base + ("-mavx",)) if avx else (2, base)


_BIN = {ca.OP_ADD: "({a}+{b})", ca.OP_SUB: "({a}-{b})", ca.OP_MUL: "({a}*{b})", ca.OP_DIV: "({a}/{b})"}
_LANE1 = {ca.OP_SIN: "sin({a})", ca.OP_COS: "cos({a})", ca.OP_TAN: "tan({a})", ca.OP_ASIN: "asin({a})",
          ca.OP_ACOS: "acos({a})", ca.OP_ATAN: "atan({a})", ca.OP_EXP: "exp({a})", ca.OP_LOG: "log({a})",
          ca.OP_SQRT: "sqrt({a})", ca.OP_FABS: "fabs({a})", ca.OP_SQ: "(({a})*({a}))", ca.OP_TWICE: "(2.*{a})",
          ca.OP_INV: "(1./{a})", ca.OP_NOT: "(!{a})", ca.OP_FLOOR: "floor({a})", ca.OP_CEIL: "ceil({a})",
          ca.OP_SINH: "sinh({a})", ca.OP_COSH: "cosh({a})", ca.OP_TANH: "tanh({a})", ca.OP_NEG: "(-{a})"}
_LANE2 = {ca.OP_FMIN: "fmin({a},{b})", ca.OP_FMAX: "fmax({a},{b})", ca.OP_LT: "({a}<{b})", ca.OP_LE: "({a}<={b})",
          ca.OP_EQ: "({a}=={b})", ca.OP_NE: "({a}!={b})", ca.OP_AND: "({a}&&{b})", ca.OP_OR: "({a}||{b})",
          ca.OP_IF_ELSE_ZERO: "({a}?{b}:0)", ca.OP_ATAN2: "atan2({a},{b})", ca.OP_POW: "pow({a},{b})",
          ca.OP_COPYSIGN: "copysign({a},{b})", ca.OP_FMOD: "fmod({a},{b})"}


class _Unsupported(Exception):
    pass


def instructions(fun: ca.Function) -> list:
    """fun's instructions as (op, outputs, inputs, constant or None)."""
    return [(op, fun.instruction_output(k), fun.instruction_input(k),
             float(fun.instruction_constant(k)) if op == ca.OP_CONST else None)
            for k, op in ((k, fun.instruction_id(k)) for k in range(fun.n_instructions()))]


def check_row_function(fun: ca.Function):
    """_Unsupported unless fun is an SX Function of dense column inputs and dense outputs (what the row kernel and
    the row interpreter evaluate over rows)."""
    if not fun.is_a("SXFunction"):
        raise _Unsupported("not an SX Function")
    if any(not fun.sparsity_in(k).is_dense() or fun.size2_in(k) != 1 for k in range(fun.n_in())):
        raise _Unsupported("inputs must be dense columns")
    if any(not fun.sparsity_out(k).is_dense() for k in range(fun.n_out())):
        raise _Unsupported("outputs must be dense")


def expression(op, a, b=None) -> str:
    """CasADi's C expression of operation op on the operand texts a (and b)."""
    if op in _BIN:
        return _BIN[op].format(a=a, b=b)
    if op in _LANE1:
        return _LANE1[op].format(a=a)
    return _LANE2[op].format(a=a, b=b)


def row_steps(fun: ca.Function) -> list:
    """fun's instructions (check_row_function's kind of Function) split into the values of input 0 and constants
    alone (computed once for all rows) and those of each row, in fun's order:

      ("scalar", k, op, value, args): instruction k's value; OP_CONST (value: the constant), OP_INPUT of input 0
                                      (value: the entry), or op of the scalars of instructions args;
      ("load", slot, input, entry):   a row input's entry into work slot `slot`;
      ("row", slot, op, refs):        op of refs into work slot `slot`;
      ("store", output, entry, ref):  an output entry;

    a ref is ("w", slot), a row value, or ("s", k), the scalar of instruction k (CasADi's work slots are reused: a
    slot holds a scalar or a row value by turns). _Unsupported for an operation not in the tables, or an output
    entry never written. What the row kernel's generator and the row interpreter both read (one after the other,
    of the same Function: kept for the last one, ~0.1 s for 14500 instructions)."""
    if _LAST_STEPS[0] is fun:
        return _LAST_STEPS[1]
    check_row_function(fun)
    steps, shared, written = [], {}, [set() for _ in range(fun.n_out())]  # shared: slot -> k of its scalar now

    def ref(slot):
        return ("s", shared[slot]) if slot in shared else ("w", slot)

    for k, (op, o, i, c) in enumerate(instructions(fun)):
        if op == ca.OP_OUTPUT:
            written[o[0]].add(o[1])
            steps.append(("store", o[0], o[1], ref(i[0])))
        elif op == ca.OP_CONST or (op == ca.OP_INPUT and i[0] == 0):
            steps.append(("scalar", k, op, c if op == ca.OP_CONST else i[1], ()))
            shared[o[0]] = k
        elif op == ca.OP_INPUT:
            shared.pop(o[0], None)
            steps.append(("load", o[0], i[0], i[1]))
        elif op not in _BIN and op not in _LANE1 and op not in _LANE2:
            raise _Unsupported(f"operation {op}")
        else:
            refs = tuple(ref(j) for j in [j for j in i if j >= 0][: 2 if op in _BIN or op in _LANE2 else 1])
            if all(r[0] == "s" for r in refs):
                steps.append(("scalar", k, op, None, tuple(r[1] for r in refs)))
                shared[o[0]] = k
            else:
                shared.pop(o[0], None)
                steps.append(("row", o[0], op, refs))
    if any(len(w) != fun.nnz_out(j) for j, w in enumerate(written)):
        raise _Unsupported("an output entry is never written")
    _LAST_STEPS[:] = [fun, steps]
    return steps


_LAST_STEPS: list = [None, None]  # (Function, its row_steps): the last one split


def row_kernel_source(fun: ca.Function, name: str, lanes: int) -> str:
    """C of ``void name(int n, x, q, y, ..., out0, out1, ...)``: fun's instructions for rows i = 0 .. n-1 (n a
    multiple of lanes), lanes rows at a time; input 0 shared, input k of row i at a_k + i nnz_in(k), output k of row
    i at r_k + i nnz_out(k) (a chunk's column-major arrays). The instructions that read only input 0 and constants
    run once, before the rows (scalars, the same expressions). _Unsupported as row_steps."""
    steps = row_steps(fun)
    n_in, n_out = fun.n_in(), fun.n_out()
    sz_in = [fun.nnz_in(k) for k in range(n_in)]
    sz_out = [fun.nnz_out(k) for k in range(n_out)]
    pre, body, used, vec = [], [], set(), set()  # vec: the scalars broadcast to a vector (once, when a row reads it)

    def vector(r):  # the vector operand of a ref
        if r[0] == "w":
            return f"w{r[1]}"
        if r[1] not in vec:
            vec.add(r[1])
            pre.append(f"const vd v{r[1]} = bc(s{r[1]});")
        return f"v{r[1]}"

    def const(c):
        return repr(c) if c == c and abs(c) != float("inf") else ("NAN" if c != c else "INFINITY" if c > 0 else
                                                                  "(-INFINITY)")

    for step in steps:
        if step[0] == "scalar":
            _, k, op, value, args = step
            e = (const(value) if op == ca.OP_CONST else f"a0[{value}]" if op == ca.OP_INPUT else
                 expression(op, *(f"s{j}" for j in args)))
            pre.append(f"const double s{k} = {e};")
        elif step[0] == "store":
            _, out, entry, r = step
            body.append(f"st(o{out} + {entry}, {sz_out[out]}, {vector(r)});")
        elif step[0] == "load":
            _, slot, k_in, entry = step
            used.add(slot)
            body.append(f"w{slot} = ld(b{k_in} + {entry}, {sz_in[k_in]});")
        else:
            _, slot, op, refs = step
            ra = [vector(r) for r in refs]
            used.add(slot)
            if op in _BIN:
                body.append(f"w{slot} = " + expression(op, *ra) + ";")
            else:
                body.append(f"{{ vd t; for (int l = 0; l < L; l++) t[l] = {expression(op, *(v + '[l]' for v in ra))}; "
                            f"w{slot} = t; }}")
    args = ", ".join(f"const double* restrict a{k}" for k in range(n_in))
    outs = ", ".join(f"double* restrict r{k}" for k in range(n_out))
    rows_in = "\n".join(f"    const double* b{k} = a{k} + (long)i * {sz_in[k]};" for k in range(1, n_in))
    rows_out = "\n".join(f"    double* o{k} = r{k} + (long)i * {sz_out[k]};" for k in range(n_out))
    decl = ("    vd " + ", ".join(f"w{j}" for j in sorted(used)) + ";") if used else ""
    return f"""#include <math.h>
#define L {lanes}
typedef double vd __attribute__((vector_size({8 * lanes})));
#define INL static inline __attribute__((always_inline))
INL vd bc(double s) {{ vd r; for (int l = 0; l < L; l++) r[l] = s; return r; }}
INL vd ld(const double* p, int s) {{ vd r; for (int l = 0; l < L; l++) r[l] = p[l * s]; return r; }}
INL void st(double* p, int s, vd v) {{ for (int l = 0; l < L; l++) p[l * s] = v[l]; }}
void {name}(int n, {args}, {outs}) {{
{chr(10).join("  " + x for x in pre)}
  for (int i = 0; i < n; i += L) {{
{rows_in}
{rows_out}
{decl}
{chr(10).join("    " + x for x in body)}
  }}
}}
"""


# the background build: a child Python compiles, renames the library into the cache folder and removes its folder
# and marker, whether or not the process that started it is still alive (in its own process group, a Ctrl-C of the
# job does not stop it: the next run finds the library). It runs at the lowest priority (nice 19) unless the caller
# waits for it: where the job uses every core (the folds), it takes what they leave, and ends after the job if need
# be, while the job evaluates on the row interpreter (models.rowvm). Not in a session of its own: Linux shares the
# CPU between sessions (autogroups) before it reads nice values, so there it would take a core's half anyway.
# argv: tmp_so so tmp_dir marker nice compiler-command..., for each library (several: separated by --then, built one
# after the other, as the builds a process leaves at its exit).
_BUILD_CHILD = """
import os, shutil, signal, subprocess, sys, time
jobs = [[]]
for a in sys.argv[1:]:
    jobs.append([]) if a == "--then" else jobs[-1].append(a)


def touch(j):  # this build's marker and those queued after it stay fresh: nobody takes them over as dead
    for later in jobs[j:]:
        try:
            os.utime(later[3])
        except OSError:
            pass


code, niced = 0, False
for j, (tmp_so, so, tmp, marker, nice, *cmd) in enumerate(jobs):
    touch(j)
    try:
        if nice == "1" and not niced:
            os.nice(19)
            niced = True
        # a compile at the lowest priority on busy cores may take long in wall-clock time: a generous limit
        limit, t0, out = (3600 if niced else 600), time.monotonic(), None
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, process_group=0)
        while out is None:
            try:
                out = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                touch(j)
                if time.monotonic() - t0 > limit:
                    os.killpg(p.pid, signal.SIGKILL)  # the driver and its cc1
                    p.communicate()
                    raise
        if p.returncode == 0:
            os.replace(tmp_so, so)
        else:
            code = p.returncode
            sys.stderr.buffer.write((out[1] + out[0])[-8000:])
    except (OSError, subprocess.SubprocessError) as e:
        code = 1
        sys.stderr.write(type(e).__name__ + ': ' + str(e))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            os.remove(marker)
        except OSError:
            pass
sys.exit(code)
"""
BUILD_MARKER_AGE_S = 900  # a marker older than this is a build that died (a live one touches its own every 30 s)


class RowKernel:
    """The row kernel of one Function (row_kernel_source), compiled by a background process (at the lowest
    priority) while the caller evaluates on the row interpreter (models.rowvm; CasADi's map where it does not run:
    the same numbers), so that a first run does not wait for gcc (~6 s for a 66-parameter chain: 14500
    instructions a row). ready(): (kernel, lanes) once the library is in the cache folder (kernel(n, *pointers) a
    ctypes function, n a multiple of lanes), None while it builds or when there is none (off x86-64,
    KINECAL_ROW_KERNEL=0 or =interpreter, an operation the generator does not write, a failed compile: one
    CompileWarning from the process that started it). KINECAL_ROW_KERNEL=wait (or wait=True): wait for the build.
    One build at a time per process (others wait for it, at the latest for the process's exit); one per library
    across processes (a marker file beside it, taken over when older than BUILD_MARKER_AGE_S). Fork-safe: a forked
    process loads the library once it is there; only the process that started a build reaps it and warns.
    build: False (or a callable that returns False, asked only when a build would start): the library if it is in
    the cache folder, no build (the caller knows that the compiler fails)."""

    def __init__(self, fun: ca.Function, wait: bool = False, build=True):
        import ctypes

        self.result = None  # (kernel, lanes) or () for none, once settled
        self.proc, self.owner, self._tmp, self._src, self._waiting = None, os.getpid(), None, None, False
        target = _row_target()
        mode = row_mode()
        # off: CasADi's map (to compare); interpreter: models.rowvm alone (no kernel: the first run's path, to compare)
        if target is None or mode in ("off", "interpreter"):
            self.result = ()
            return
        wait = wait or mode == "wait"
        self._wait = wait
        self.lanes, self._flags = target
        cc = os.environ.get("CC", "gcc")
        # the C library the kernel links (a cache shared by machines with another glibc never hands it over)
        libc = "-".join(platform.libc_ver())
        key = _build_key(fun, cc, f"{' '.join(self._flags)}|{_ROW_VERSION}|{self.lanes}|{libc}")
        self.key, self.name, self.what, self.cc = key, f"kr_{key}", f"the row kernel of {fun.name()}", cc
        self.so = os.path.join(cache_dir(), self.name + ".so")
        self.marker = _marker(self.so)
        self._n_args = fun.n_in() + fun.n_out()
        self._ctypes = ctypes
        if self._known():
            return
        if os.path.exists(self.so) and not self._settle_from_disk(warn=False):
            _remove(self.so)  # unloadable (truncated, another toolchain's): built again, as compiled() does
        if self.result is not None:
            return
        if not (build() if callable(build) else build):
            self.result = ()  # (not remembered: a later RowKernel of the structure may build it)
            return
        try:
            self._src = row_kernel_source(fun, self.name, self.lanes)
        except _Unsupported:  # an operation the generator does not write: CasADi's map, silently (no failure)
            self._settle(())
            return
        self._waiting = True
        if wait:
            for other in list(_BUILDS):  # one build at a time: the one in flight first
                other.proc.wait()
                other.ready()
        self._start()
        if wait:
            if self.proc is not None:
                self.proc.wait()
                self.ready()
            else:
                self._wait_for_other()

    def ready(self):
        """(kernel, lanes) when the library is loaded, else None (see the class)."""
        if self.result is not None:
            return self.result or None
        mine = os.getpid() == self.owner
        if self.proc is not None and mine:
            if self.proc.poll() is None:
                return None
            if not self._settle_from_disk():
                err = self.proc.stderr.read() if self.proc.stderr else b""
                why = _failure_text(subprocess.CalledProcessError(self.proc.returncode, self._cmd, stderr=err), self.cc)
                _remove(self.marker)  # (a child killed before its own clean-up)
                shutil.rmtree(self._tmp, ignore_errors=True)
                _warn_once(self.what, why, _INSTEAD)
                self._settle(())
            return self.result or None
        if self._settle_from_disk():
            return self.result or None
        if self._waiting and mine:
            self._start()
        elif not self._waiting and not os.path.exists(self.marker):  # another process's build ended without one
            self._settle_from_disk() or self._settle(())
        return self.result or None

    # -- helpers -----------------------------------------------------------------------------------------------
    def _known(self) -> bool:
        """Settled from this process's memory (a library loaded, or known to be none)."""
        hit = _ROW_KERNELS.get(self.key)
        if isinstance(hit, tuple):
            self.result = hit
            self._waiting = False
            return True
        return False

    def _start(self, now: bool = False, batch: list | None = None):
        """Start the build unless this process has one in flight (then ready() starts it later, or the process's
        exit: one background compile per process at a time) or another process builds this library. now: start it
        whatever is in flight (at exit). batch: append the build's arguments to it instead (one child builds them
        all, one after the other)."""
        if self._known() or self._settle_from_disk():
            return
        if not now and any(b.proc.poll() is None for b in _BUILDS if b is not self):
            if not _DEFERRED:
                atexit.register(_start_deferred)
            if self not in _DEFERRED:
                _DEFERRED.append(self)
            return
        if self in _DEFERRED:
            _DEFERRED.remove(self)
        self._waiting = False
        if not sys.executable:  # an embedded interpreter: no Python to run the build
            self._settle(())
            return
        try:
            if not self._claim():  # another process is building it: its library will appear in the cache folder
                return
            if self._settle_from_disk():  # built between the look above and the marker: no second build
                _remove(self.marker)
                return
            self._tmp, c_file, tmp_so = _stage(self.name, self._src)
            self._src = None
            self._cmd = _compile_cmd(self.cc, self._flags, c_file, tmp_so)
            job = [tmp_so, self.so, self._tmp, self.marker, "0" if self._wait else "1", *self._cmd]
            if batch is not None:
                batch.append(job)
                return
            self.proc = _spawn_build(job, stderr=subprocess.PIPE)
        except OSError as e:  # a cache folder that cannot be written, no room, no interpreter to start
            _remove(self.marker)
            if self._tmp is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
            _warn_once(self.what, _failure_text(e, sys.executable), _INSTEAD)
            self._settle(())
            return
        _BUILDS.append(self)

    def _settle(self, out):
        self.result, self._src, self._waiting = out, None, False
        _ROW_KERNELS.put(self.key, out)
        if self in _BUILDS:
            _BUILDS.remove(self)
        if self in _DEFERRED:
            _DEFERRED.remove(self)
        if self.proc is not None and os.getpid() == self.owner:  # reaped (the child has its clean-up left at most)
            self.proc.wait()
            if self.proc.stderr is not None:
                self.proc.stderr.close()

    def _settle_from_disk(self, warn: bool = True) -> bool:
        """Load the library if it is in the cache folder (True once settled). An unloadable one: a CompileWarning
        and CasADi's map (`warn`: else False, for the caller to build it again)."""
        if not os.path.exists(self.so):
            return False
        try:
            f = getattr(self._ctypes.CDLL(self.so), self.name)
        except (OSError, AttributeError):  # a broken toolchain, a truncated file
            if not warn:
                return False
            _warn_once(self.what, f"{self.cc}: the library it built cannot be loaded", _INSTEAD)
            self._settle(())
            return True
        f.argtypes = [self._ctypes.c_int] + [self._ctypes.c_void_p] * self._n_args
        f.restype = None
        self._settle((f, self.lanes))
        return True

    def _claim(self) -> bool:
        """Create the marker (True: this process builds); a stale marker (a build that died) is taken over."""
        for _ in range(2):
            try:
                os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                return True
            except FileExistsError:
                if _age(self.marker) < BUILD_MARKER_AGE_S:
                    return False
                _remove(self.marker)
        return False

    def _wait_for_other(self):
        """Wait for another process's build of this library (until its marker goes or turns stale, then build it
        here)."""
        while self.ready() is None and self.result is None:
            if _age(self.marker) >= BUILD_MARKER_AGE_S:
                self._waiting = True
                self._start(now=True)
                if self.proc is not None:
                    self.proc.wait()
                    self.ready()
                elif self.result is None:
                    self._settle(())
                return
            time.sleep(0.05)


def _age(path) -> float:
    """Seconds since path was last modified (0 for a missing file: nothing stale to take over)."""
    try:
        return time.time() - os.path.getmtime(path)
    except OSError:
        return 0.0


def _remove(path):
    try:
        os.remove(path)
    except OSError:
        pass


_INSTEAD = "evaluating without it (slower, same numbers)"
_BUILDS: list = []  # this process's RowKernels whose build was started and is not settled
_DEFERRED: list = []  # its RowKernels waiting for the build in flight to end


def _start_deferred():
    """At exit: the builds still waiting start, in one child that builds them one after the other (in its own process
    group: the next run finds their libraries; not one compiler per structure at once, ~150 MB each)."""
    batch = []
    for k in list(_DEFERRED):
        if k._waiting and os.getpid() == k.owner:
            k._start(now=True, batch=batch)
    if not batch:
        return
    args = [a for job in batch for a in ("--then", *job)][1:]
    try:
        _spawn_build(args)
    except OSError:  # (at exit: nobody to tell; the next run builds them)
        for job in batch:
            _remove(job[3])
            shutil.rmtree(job[2], ignore_errors=True)


def _forget_builds_in_child():
    """A forked process does not own its parent's builds (their Popen would report them ended: ECHILD)."""
    _BUILDS.clear()
    _DEFERRED.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_builds_in_child)


def compiled_rows(fun: ca.Function):
    """(kernel, lanes) of `fun`, waiting for its build (RowKernel), or None when there is none."""
    return RowKernel(fun, wait=True).ready()
