"""A compiled interpreter of per-row SX Functions: a first run's evaluations without a compile of its own.

The row kernel (codegen.RowKernel) is C generated for one model structure: ~6 s of gcc for a 66-parameter chain,
once per structure. Until it is built, the least-squares evaluator runs this interpreter: one C library for every
Function (built once per machine and cached, ~0.4 s), which reads a Function's instructions as a program. The
instructions of input 0 (the parameters) alone run once per call, as scalars; the others run over a block of B
rows at a time (each step a loop over the block's rows, that gcc vectorises: one value per row in a work slot of B
doubles), reading a value of the parameters alone from its scalar (products and sums) or from a slot filled with it.
A multiply followed by the addition or subtraction that reads it is one step. Each value is computed by the
expression CasADi's generated C writes for its operation (the tables of codegen), in the same order, compiled
without floating-point contraction and with fmin/fmax called in libm: the same bits as CasADi's compiled map and
the row kernel (tests/test_row_kernel.py, tests/test_row_vm.py), but for the sign and payload of a NaN made from two
NaNs (see codegen: gcc orders the operands of + and * as it likes, in CasADi's code too). Measured (the 66-parameter
head-camera chain, 256 rows, one pass): 0.35 ms, against 1.1 ms for CasADi's compiled map and 0.22 ms for the kernel.
The split into scalars and row steps is codegen.row_steps, which the kernel's generator reads too.

x86-64 only, as the row kernel (_row_target): elsewhere CasADi's -O1 build may contract to FMA and the numbers
would differ from its compiled code. ``KINECAL_ROW_KERNEL=0`` turns it off with the kernel (CasADi's compiled map
evaluates); ``KINECAL_ROW_KERNEL=interpreter`` evaluates on it alone (no kernel is built: a first run's path).
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import time

import casadi as ca
import numpy as np

from . import codegen
from .codegen import _BIN, _LANE1, _LANE2, _Unsupported

_VM_VERSION = "vm-1"
# rows a block (the head case's pass over 256 rows, measured before the scalar operands: 16 rows 1.03 ms, 32 0.45,
# 64 0.40, 128 0.47: the work slots of a block stay in L2)
_BLOCK = 64
# op codes: load a row input, store an output, a constant, the tables' operations, then the fused multiply steps
_OPS = [ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, *_LANE1, *_LANE2]
_CODE = {op: 3 + k for k, op in enumerate(_OPS)}
LD, ST, CONST = 0, 1, 2
MA_L, MA_R, MS_L, MS_R = (3 + len(_OPS) + k for k in range(4))  # (a*b)+c, c+(a*b), (a*b)-c, c-(a*b)
_FUSED = {(ca.OP_ADD, True): MA_L, (ca.OP_ADD, False): MA_R, (ca.OP_SUB, True): MS_L, (ca.OP_SUB, False): MS_R}
_FUSED_EXPR = {MA_L: "(m+{c})", MA_R: "({c}+m)", MS_L: "(m-{c})", MS_R: "({c}-m)"}
# the same steps with operand a (or, for + - * /, b) a value of the parameters alone, read from S rather than from a
# slot filled with it: in a Jacobian's chain rule most products have such a factor (the 66-parameter chain: 5028 of
# 8330 steps; measured 0.51 -> 0.35-0.43 ms a pass)
_SCALAR_A = {code: MS_R + 1 + k for k, code in enumerate([*(_CODE[op] for op in _BIN), *_FUSED_EXPR])}
_SCALAR_B = {_CODE[op]: MS_R + 1 + len(_SCALAR_A) + k for k, op in enumerate(_BIN)}
_VECTOR = [*_BIN, ca.OP_NEG, ca.OP_SQ, ca.OP_TWICE, ca.OP_INV, ca.OP_FABS]  # the steps vectorised in the block loop


def vm_source(block: int = _BLOCK) -> str:
    """The interpreter's C: kv_run(ctx, n, inputs, outputs) (see RowProgram)."""
    scalar = "\n".join(f"      case {_CODE[op]}: S[p->o] = {codegen.expression(op, 'S[p->a]', 'S[p->b]')}; break;"
                       for op in _OPS)
    rows = [f"    case {_CODE[op]}: LOOP(o[r] = {codegen.expression(op, 'a[r]', 'b[r]')}) break;" for op in _VECTOR]
    # the other operations (libm calls, comparisons, logic: few steps) in a function of their own, not vectorised
    # (gcc's vectorised comparisons were half the library's compile time; the libm calls run lane by lane anyway)
    lanes = "\n".join(f"    case {_CODE[op]}: LOOP(o[r] = {codegen.expression(op, 'a[r]', 'b[r]')}) break;"
                      for op in _OPS if op not in _VECTOR)
    for code, e in _FUSED_EXPR.items():
        for step, fa, pre, post in ((code, "a[r]", "", ""),
                                    (_SCALAR_A[code], "sa", "{ const double sa = S[p->a]; ", " }")):
            e_ = e.format(c="c[r]")
            rows.append(f"    case {step}: {pre}if (p->t >= 0) {{ double* t = W + (size_t)p->t * B; "
                        f"LOOP(double m = ({fa}*b[r]); t[r] = m; o[r] = {e_}) }} "
                        f"else {{ LOOP(double m = ({fa}*b[r]); o[r] = {e_}) }}{post} break;")
    for op in _BIN:
        rows.append(f"    case {_SCALAR_A[_CODE[op]]}: {{ const double sa = S[p->a]; "
                    f"LOOP(o[r] = {codegen.expression(op, 'sa', 'b[r]')}) break; }}")
        rows.append(f"    case {_SCALAR_B[_CODE[op]]}: {{ const double sb = S[p->b]; "
                    f"LOOP(o[r] = {codegen.expression(op, 'a[r]', 'sb')}) break; }}")
    rows = "\n".join(rows)
    return f"""#include <math.h>
#include <stddef.h>
#include <string.h>
#define B {block}
typedef struct {{ int op, o, a, b, c, t; }} ins_t;
typedef struct {{
  int n_sprog, n_bcast, n_prog, n_in, n_out;
  const ins_t* sprog; const int* bcast; const ins_t* prog;
  const int* sz_in; const int* sz_out; const double* consts;
  double* S; double* W;
  double* const* pad_in; double* const* pad_out;  /* B rows of each row input and output (n < B) */
}} ctx_t;
/* (ivdep: the operands are whole slots, the same slot or disjoint ones) */
#define LOOP(E) _Pragma("GCC ivdep") for (int r = 0; r < B; r++) {{ E; }}

static __attribute__((noinline, optimize("no-tree-vectorize")))
void lanes(int op, double* o, const double* a, const double* b) {{
  switch (op) {{
{lanes}
    default: break;
  }}
}}

/* rows i .. i + B - 1 */
static void block(const ctx_t* ctx, int i, const double* const* ins, double* const* outs) {{
  const double* S = ctx->S;
  double* W = ctx->W;
  for (const ins_t* p = ctx->prog, *e = p + ctx->n_prog; p < e; p++) {{
    double* o = W + (size_t)p->o * B;
    const double* a = W + (size_t)p->a * B; const double* b = W + (size_t)p->b * B;
    const double* c = W + (size_t)p->c * B;
    switch (p->op) {{
    case {LD}: {{ const size_t s = (size_t)ctx->sz_in[p->a]; const double* src = ins[p->a] + (size_t)i * s + p->b;
               LOOP(o[r] = src[r * s]) break; }}
    case {ST}: {{ const size_t s = (size_t)ctx->sz_out[p->o]; double* dst = outs[p->o] + (size_t)i * s + p->b;
               LOOP(dst[r * s] = a[r]) break; }}
{rows}
    default: lanes(p->op, o, a, b); break;
    }}
  }}
}}

void kv_run(const ctx_t* c, int n, const double* const* ins, double* const* outs) {{
  double* S = c->S;
  double* W = c->W;
  for (const ins_t* p = c->sprog, *e = p + c->n_sprog; p < e; p++) {{
    switch (p->op) {{
      case {LD}: S[p->o] = ins[0][p->b]; break;
      case {CONST}: S[p->o] = c->consts[p->a]; break;
{scalar}
      default: break;
    }}
  }}
  for (int k = 0; k < c->n_bcast; k++) {{
    double v = S[c->bcast[2 * k + 1]];
    double* o = W + (size_t)c->bcast[2 * k] * B;
    for (int r = 0; r < B; r++) o[r] = v;
  }}
  if (n >= B) {{  /* whole blocks; the last one ends at row n (rows computed twice get the same values) */
    for (int i = 0; i < n; i += B) block(c, i + B <= n ? i : n - B, ins, outs);
    return;
  }}
  /* fewer rows than a block: through B-row copies (the rows past n are computed and dropped) */
  for (int k = 1; k < c->n_in; k++) memcpy(c->pad_in[k], ins[k], sizeof(double) * (size_t)n * c->sz_in[k]);
  block(c, 0, (const double* const*)c->pad_in, c->pad_out);
  for (int k = 0; k < c->n_out; k++) memcpy(outs[k], c->pad_out[k], sizeof(double) * (size_t)n * c->sz_out[k]);
}}
"""


class _Ctx(ctypes.Structure):
    _fields_ = [("n_sprog", ctypes.c_int), ("n_bcast", ctypes.c_int), ("n_prog", ctypes.c_int),
                ("n_in", ctypes.c_int), ("n_out", ctypes.c_int),
                ("sprog", ctypes.c_void_p), ("bcast", ctypes.c_void_p), ("prog", ctypes.c_void_p),
                ("sz_in", ctypes.c_void_p), ("sz_out", ctypes.c_void_p), ("consts", ctypes.c_void_p),
                ("S", ctypes.c_void_p), ("W", ctypes.c_void_p), ("pad_in", ctypes.c_void_p),
                ("pad_out", ctypes.c_void_p)]


@functools.lru_cache(maxsize=1)
def _spec():
    """(name, compiler, flags, source) of this machine's interpreter, or None (see vm_library)."""
    target = codegen._row_target()
    if target is None:
        return None
    # -O3: gcc vectorises the row loops there (not at -O2); 0.4 s of compile, once per machine
    flags = tuple(f for f in target[1] if f != "-O2") + ("-O3",)
    cc = os.environ.get("CC", "gcc")
    src = vm_source()
    env = f"{sys.platform}|{platform.machine()}|{cc}|{' '.join(flags)}|{'-'.join(platform.libc_ver())}|{_VM_VERSION}"
    name = "kv_" + hashlib.sha256((env + "\n" + src).encode()).hexdigest()[:24]
    return name, cc, flags, src


def _enabled() -> bool:
    """Not turned off by KINECAL_ROW_KERNEL (codegen.row_mode)."""
    return codegen.row_mode() != "off"


def _so(name) -> str:
    return os.path.join(codegen.cache_dir(), name + ".so")  # (the cache folder of now: tests change it)


_PENDING: dict = {}  # library path -> (pid, Popen) of the build start_build began in this process


def start_build():
    """Start compiling the interpreter in the background when it is not in the cache folder (`kinecal calibrate`
    calls this first: gcc runs while the job imports and reads its data); vm_library() waits for it. The build is
    the row kernel's background child (codegen._BUILD_CHILD): it puts the library in place and removes its folder and
    marker even when this process has ended (a command that stopped early); the marker keeps other processes from
    building it twice."""
    spec = _spec()
    if spec is None or not _enabled():
        return
    name, cc, flags, src = spec
    so = _so(name)
    marker = codegen._marker(so)
    if os.path.exists(so) or so in _PENDING or not sys.executable:
        return
    tmp = None
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except OSError:  # built by another process now (or a stale marker: vm_library builds it itself)
        return
    try:
        tmp, c_file, tmp_so = codegen._stage(name, src)
        proc = codegen._spawn_build([tmp_so, so, tmp, marker, "0", *codegen._compile_cmd(cc, flags, c_file, tmp_so)])
    except OSError:  # vm_library builds it itself and says why
        codegen._remove(marker)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        return
    _PENDING[so] = (os.getpid(), proc)


def _wait_for_build(so):
    """Wait for a build of `so` in flight: this process's (start_build) or another's (its marker, until it goes or
    turns stale)."""
    pending = _PENDING.pop(so, None)
    if pending is not None and pending[0] == os.getpid():
        pending[1].wait()
        return
    marker = codegen._marker(so)
    while os.path.exists(marker) and not os.path.exists(so) and codegen._age(marker) < _STALE_S:
        time.sleep(0.02)


_STALE_S = 60.0  # a marker older than this is a build that died (the build child touches it every 30 s)


@functools.lru_cache(maxsize=1)
def vm_library():
    """The interpreter's kv_run (a ctypes function), built once per machine into the cache folder (~0.3 s;
    start_build may have begun it), or None: off x86-64, a failed compile (a CompileWarning; the evaluator then
    builds no row kernel either: one line for a compiler that fails)."""
    spec = _spec()
    if spec is None:
        return None
    name, cc, flags, src = spec
    so = _so(name)
    _wait_for_build(so)
    instead = "evaluating with CasADi instead (slower, same numbers)"
    for attempt in range(2):
        if not os.path.exists(so):
            def write(tmp):
                path = os.path.join(tmp, name + ".c")
                with open(path, "w") as fh:
                    fh.write(src)
                return path

            try:
                codegen._build_library(name, write, cc, flags)
            except (OSError, subprocess.SubprocessError) as e:
                codegen._warn_once("the row interpreter", codegen._failure_text(e, cc), instead)
                return None
            if codegen._age(codegen._marker(so)) >= _STALE_S:  # a dead build's marker: gone with it
                codegen._remove(codegen._marker(so))
        try:
            f = ctypes.CDLL(so).kv_run
        except OSError:  # truncated, another toolchain's: built again once
            codegen._remove(so)
            if attempt:
                codegen._warn_once("the row interpreter", f"{cc}: the library it built cannot be loaded", instead)
                return None
            continue
        f.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
        f.restype = None
        return f
    return None


class RowProgram:
    """`fun`'s instructions as the interpreter's program: fun(x, a1, ..., ak) -> dense outputs over rows (x shared;
    input k of row i at a_k + i nnz_in(k), output k at r_k + i nnz_out(k): a chunk's column-major arrays, as the
    row kernel reads them). _Unsupported as codegen.row_steps.

    ``args(n, inputs, outputs)`` gives the arguments of one call (the arrays kept alive by the caller);
    ``program(*args)`` evaluates."""

    def __init__(self, fun: ca.Function, run):
        steps = codegen.row_steps(fun)
        n_in, n_out = fun.n_in(), fun.n_out()
        sz_w = fun.sz_w()
        sprog, prog, consts = [], [], []
        index = {}  # instruction -> the index in S of its scalar
        bcast = {}  # S index -> the work slot its value is copied to, on every row (above CasADi's slots)

        def slot(r):
            if r[0] == "w":
                return r[1]
            s = index[r[1]]
            if s not in bcast:
                bcast[s] = sz_w + len(bcast)
            return bcast[s]

        for step in steps:
            if step[0] == "scalar":
                _, k, op, value, args = step
                index[k] = len(sprog)
                if op == ca.OP_CONST:
                    consts.append(value)
                    sprog.append([CONST, len(sprog), len(consts) - 1, 0, 0, -1])
                elif op == ca.OP_INPUT:
                    sprog.append([LD, len(sprog), 0, value, 0, -1])
                else:
                    sprog.append([_CODE[op], len(sprog), index[args[0]], index[args[-1]], 0, -1])
            elif step[0] == "store":
                _, out, entry, r = step
                prog.append([ST, out, slot(r), entry, 0, -1])
            elif step[0] == "load":
                _, to, k_in, entry = step
                prog.append([LD, to, k_in, entry, 0, -1])
            else:
                _, to, op, refs = step
                prog.append([_CODE[op], to, slot(refs[0]), slot(refs[-1]), 0, -1])
        prog = _scalar_operands(_fuse(prog), {slot: s for s, slot in bcast.items()})
        read = {j for p in prog for j in _reads(p)}
        bcast = {s: slot for s, slot in bcast.items() if slot in read}  # (slots still read as slots)
        self.n_slots = max([sz_w, *(slot + 1 for slot in bcast.values())])
        self._arrays = (
            _int_rows(sprog), _int_rows(prog),
            np.array([v for s, slot in bcast.items() for v in (slot, s)] or [0], dtype=np.int32),
            np.array([fun.nnz_in(k) for k in range(n_in)], dtype=np.int32),
            np.array([fun.nnz_out(k) for k in range(n_out)], dtype=np.int32),
            np.array(consts or [0.0]))
        self._fun_sizes = ([max(1, fun.nnz_in(k)) for k in range(n_in)], [max(1, fun.nnz_out(k)) for k in range(n_out)])
        self._n_sprog, self._n_bcast, self._n_prog = len(sprog), len(bcast), len(prog)
        self._contexts = [self._new_context()]
        self.n_in, self.n_out, self.run = n_in, n_out, run

    def context(self, t: int = 0):
        """Working context t of the program (made on first use, kept: context 0 is the default of args): its own
        scalars S, work slots W and B-row copies (for calls of fewer rows) over the shared program arrays. A call
        writes its context's memory: calls that run at the same time (threads: the evaluator's chunk passes) each
        need their own (args(..., context=))."""
        while len(self._contexts) <= t:
            self._contexts.append(self._new_context())
        return self._contexts[t]

    def _new_context(self):
        sp, pr, bc, szi, szo, cs = self._arrays
        S, W = np.zeros(max(1, self._n_sprog)), np.zeros(self.n_slots * _BLOCK)
        # B-row copies for calls of fewer rows (input 0, the parameters, is read from the caller's array; the rows past
        # n hold zeros or an earlier call's rows: computed and dropped)
        pads = ([np.zeros(_BLOCK * k) for k in self._fun_sizes[0]], [np.zeros(_BLOCK * k) for k in self._fun_sizes[1]])
        pad_ptrs = ((ctypes.c_void_p * len(pads[0]))(*(a.ctypes.data for a in pads[0])),
                    (ctypes.c_void_p * len(pads[1]))(*(a.ctypes.data for a in pads[1])))
        ctx = _Ctx(self._n_sprog, self._n_bcast, self._n_prog, len(pads[0]), len(pads[1]), sp.ctypes.data,
                   bc.ctypes.data, pr.ctypes.data, szi.ctypes.data, szo.ctypes.data, cs.ctypes.data,
                   S.ctypes.data, W.ctypes.data, ctypes.addressof(pad_ptrs[0]), ctypes.addressof(pad_ptrs[1]))
        return ctx, S, W, pads, pad_ptrs  # (the arrays kept alive with the structure that points at them)

    def args(self, n, inputs, outputs, context=None):
        """The arguments of run for n rows of these arrays (input 0 the shared one), in `context` (one of
        context(); default the program's own)."""
        assert len(inputs) == self.n_in and len(outputs) == self.n_out
        context = self._contexts[0] if context is None else context
        ins = (ctypes.c_void_p * self.n_in)(*(a.ctypes.data for a in inputs))
        outs = (ctypes.c_void_p * self.n_out)(*(a.ctypes.data for a in outputs))
        return (ctypes.addressof(context[0]), int(n), ctypes.addressof(ins), ctypes.addressof(outs), ins, outs,
                context)

    def __call__(self, ctx, n, ins, outs, *_keep):
        self.run(ctx, n, ins, outs)


def _int_rows(rows):
    return np.array(rows or [[0] * 6], dtype=np.int32).reshape(-1, 6)


def _reads(p):
    """The work slots row step p reads."""
    if p[0] == LD:
        return ()
    if p[0] == ST:
        return (p[2],)
    if p[0] in (MA_L, MA_R, MS_L, MS_R):
        return (p[2], p[3], p[4])
    if p[0] in _SCALAR_A.values():
        return (p[3], p[4]) if p[0] >= _SCALAR_A[MA_L] else (p[3],)
    if p[0] in _SCALAR_B.values():
        return (p[2],)
    return (p[2], p[3])


def _scalar_operands(prog, scalar_of):
    """Steps whose operand a (b) is a slot filled with a parameters' value (scalar_of: slot -> its index in S) read
    it from S instead, where the step has such a form."""
    out = []
    for p in prog:
        p = list(p)
        if p[0] in _SCALAR_A and p[2] in scalar_of:
            p[0], p[2] = _SCALAR_A[p[0]], scalar_of[p[2]]
        elif p[0] in _SCALAR_B and p[3] in scalar_of:
            p[0], p[3] = _SCALAR_B[p[0]], scalar_of[p[3]]
        out.append(p)
    return out


def _fuse(prog):
    """A multiply followed by an addition or subtraction that reads it (and not twice) as one step; the product is
    still written to its slot when a later step reads it there."""
    # read_after_next[k]: the slot that step k writes is read from step k + 2 on before it is written again
    read_after_next = [False] * len(prog)
    nxt = {}  # slot -> True (read next) / False (written next), scanning backwards: the events after step j
    for j in range(len(prog) - 1, -1, -1):
        if j >= 1 and prog[j - 1][0] != ST:
            read_after_next[j - 1] = nxt.get(prog[j - 1][1], False)
        p = prog[j]
        if p[0] != ST:
            nxt[p[1]] = False
        for s in _reads(p):
            nxt[s] = True
    out, k, mul, n = [], 0, _CODE[ca.OP_MUL], len(prog)
    while k < n:
        p = prog[k]
        if p[0] == mul and k + 1 < n and prog[k + 1][0] in (_CODE[ca.OP_ADD], _CODE[ca.OP_SUB]):
            q = prog[k + 1]
            left, right = q[2] == p[1], q[3] == p[1]
            if left != right:
                op = ca.OP_ADD if q[0] == _CODE[ca.OP_ADD] else ca.OP_SUB
                # the product's slot: read after q unless q overwrites it
                keep = q[1] != p[1] and read_after_next[k]
                out.append([_FUSED[(op, left)], q[1], p[2], p[3], q[3] if left else q[2], p[1] if keep else -1])
                k += 2
                continue
        out.append(p)
        k += 1
    return out


def available() -> bool:
    """The interpreter runs here (x86-64, not turned off, its library built or loadable)."""
    return _enabled() and vm_library() is not None


def row_program(fun: ca.Function):
    """RowProgram of fun, or None (no interpreter on this machine or KINECAL_ROW_KERNEL=0, or an instruction it does
    not run)."""
    run = vm_library() if _enabled() else None
    if run is None:
        return None
    try:
        return RowProgram(fun, run)
    except _Unsupported:
        return None
