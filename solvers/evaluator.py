"""Least-squares evaluation in fixed-size chunks: (f, J'r, J'J) of a per-row residual, summed over the rows.

The per-row Function g(x, q, y, w) -> (0.5 |r|^2, J'r, J'J) (J = dr/dx over ALL parameters, so a change of the free
set needs no rebuild) is generated once, optionally compiled to C and cached on disk keyed by its structure, and
mapped over chunks of C rows with CasADi's reduction. The expression graph never grows with the number of rows;
the data are plain arrays that can be swapped between solves (cross-validation folds, Monte Carlo draws).
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import time
import warnings

import casadi as ca
import numpy as np

from kinecal.models.common import BoundedCache

_COMPILED = BoundedCache(64)  # keyed by the hash of a Function's serialised form
_WARNED: set = set()  # compile failures already reported in this process (one line each)


class CompileWarning(RuntimeWarning):
    """The C compiler failed: the function is evaluated by CasADi's virtual machine (slower, same numbers)."""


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


def compiled(fun: ca.Function, enable: bool = True) -> tuple[ca.Function, dict]:
    """`fun` compiled to a shared library (gcc -O1), cached in memory and on disk by the hash of its serialised
    form. The library is built in a temporary folder inside the cache folder and renamed into place (one filesystem:
    the rename is atomic whatever filesystem the system's temporary folder is on). When the compile fails: a
    CompileWarning (one line naming the compiler's error), and `fun` itself, evaluated by CasADi's virtual machine.
    Returns (function, info)."""
    if not enable:
        return fun, {"compiled": False, "compile_s": 0.0}
    key = hashlib.sha256(fun.serialize().encode()).hexdigest()[:24]
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit, {"compiled": True, "compile_s": 0.0, "cache": "memory"}
    so = os.path.join(cache_dir(), f"kc_{key}.so")
    t0 = time.perf_counter()
    info = {"compiled": True, "cache": "disk"}
    if not os.path.exists(so):
        info["cache"] = "miss"
        # built next to the cache (one filesystem: the final rename is atomic and cannot fail across devices)
        with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
            name = f"kc_{key}"
            cg = ca.CodeGenerator(name + ".c", {"with_header": False})
            cg.add(fun)
            cg.generate(tmp + os.sep)
            tmp_so = os.path.join(tmp, name + ".so")
            cc = os.environ.get("CC", "gcc")
            try:
                subprocess.run([cc, "-O1", "-fPIC", "-shared", os.path.join(tmp, name + ".c"), "-o", tmp_so, "-lm"],
                               check=True, capture_output=True, timeout=600)
                os.replace(tmp_so, so)  # atomic: parallel processes never load a half-written library
            except (OSError, subprocess.SubprocessError) as e:
                why = _failure_text(e, cc)
                if why not in _WARNED:  # one line per distinct failure, not one per function
                    _WARNED.add(why)
                    warnings.warn(f"compiling {fun.name()} failed ({why}); evaluating it uncompiled (slower, same "
                                  f"numbers)", CompileWarning, stacklevel=2)
                return fun, {"compiled": False, "compile_s": time.perf_counter() - t0, "cache": "failed",
                             "error": why}
    ext = ca.external(fun.name(), so)
    _COMPILED.put(key, ext)
    info["compile_s"] = time.perf_counter() - t0
    return ext, info


class LeastSquaresEvaluator:
    """Sum over rows of a per-row residual: f = 0.5 sum |r|^2, gradient J'r and Gauss-Newton Hessian J'J."""

    def __init__(self, residual: ca.Function, chunk: int = 512, compile: bool = True):
        t0 = time.perf_counter()
        self.residual = residual
        nx = residual.size1_in(0)
        x = ca.SX.sym("x", nx)
        q = ca.SX.sym("q", residual.size1_in(1))
        y = ca.SX.sym("y", residual.size1_in(2))
        w = ca.SX.sym("w", residual.size1_in(3))
        r = residual(x, q, y, w)
        J = ca.jacobian(r, x)
        self.nx, self.nr = nx, r.numel()
        # dense outputs: the zero-copy buffers below write nonzeros only
        g = ca.Function("kc_lsq_row", [x, q, y, w], [ca.densify(0.5 * ca.dot(r, r)), ca.densify(ca.mtimes(J.T, r)),
                                                     ca.densify(ca.mtimes(J.T, J))])
        rj = ca.Function("kc_rj_row", [x, q, y, w], [r, ca.densify(J)])
        self.row_fun, info1 = compiled(g, compile)
        self.rj_fun, info2 = compiled(rj, compile)
        self.chunk = int(chunk)
        self._maps: dict = {}
        self.info = {"compiled": info1["compiled"], "compile_s": info1["compile_s"] + info2["compile_s"],
                     "cache": info1.get("cache"), "build_s": time.perf_counter() - t0}
        self._data = None
        self._last_x = None
        self.n_evals = 0

    def _map(self, kind, C):
        key = (kind, C)
        if key not in self._maps:
            if kind == "lsq":
                self._maps[key] = self.row_fun.map(f"lsq_{C}", "serial", C, [0], [0, 1, 2])
            else:
                self._maps[key] = self.rj_fun.map(f"rj_{C}", "serial", C, [0], [])
        return self._maps[key]

    def set_data(self, q, y, w):
        """Rows as arrays (N x nq, N x ny, N x nr); padded to whole chunks with zero weights."""
        q, y, w = (np.asarray(a, float) for a in (q, y, w))
        N = len(q)
        C = min(self.chunk, max(8, int(2 ** np.ceil(np.log2(max(N, 1))))))
        n_chunks = int(np.ceil(N / C))
        pad = n_chunks * C - N

        def padded(a):
            return np.vstack([a, np.repeat(a[-1:], pad, axis=0)]) if pad else a

        wp = np.vstack([w, np.zeros((pad, w.shape[1]))]) if pad else w
        qp, yp = padded(q), padded(y)
        self._data = [(qp[k * C:(k + 1) * C].T.copy(), yp[k * C:(k + 1) * C].T.copy(), wp[k * C:(k + 1) * C].T.copy())
                      for k in range(n_chunks)]
        self._C, self._N = C, N
        self._last_x = None
        # zero-copy evaluation: CasADi reads the chunk arrays and writes (f, J'r, J'J) in place. A (rows x k)
        # C-ordered array is the column-major (k x rows) matrix CasADi expects.
        F = self._map("lsq", C)
        assert all(F.sparsity_out(i).is_dense() for i in range(3)) and all(
            F.sparsity_in(i).is_dense() for i in range(4)), "buffer evaluation needs dense inputs and outputs"
        self._xbuf = np.zeros(self.nx)
        self._bufs = []
        for k in range(n_chunks):
            # copies: the buffers must never alias the caller's arrays (an in-place change of the data would
            # reach evaluate() but not the other evaluations)
            args = [np.array(a[k * C:(k + 1) * C], dtype=float, order="C", copy=True) for a in (qp, yp, wp)]
            outs = [np.zeros(1), np.zeros(self.nx), np.zeros((self.nx, self.nx))]
            buf, ev = F.buffer()
            buf.set_arg(0, memoryview(self._xbuf))
            for i, a in enumerate(args):
                buf.set_arg(i + 1, memoryview(a))
            for i, o in enumerate(outs):
                buf.set_res(i, memoryview(o))
            self._bufs.append((buf, ev, args, outs))

    def evaluate(self, x):
        """(f, J'r, J'J) at x (all parameters); cached for repeated calls at the same x."""
        x = np.asarray(x, float).ravel()
        if self._last_x is not None and np.array_equal(x, self._last_x):
            return self._last
        self._xbuf[:] = x
        f, g, H = 0.0, np.zeros(self.nx), np.zeros((self.nx, self.nx))
        for _, ev, _, (a, b, c) in self._bufs:
            ev()
            f += a[0]
            g += b
            H += c
        self.n_evals += 1
        self._last_x, self._last = x.copy(), (f, g, H)
        return self._last

    def jacobian_r(self, x) -> np.ndarray:
        """The triangular factor R (nx x nx) of the stacked Jacobian J = Q R, by QR of each chunk's Jacobian and
        a final QR of the stacked factors: J'J = R'R, and rank, column norms and base-parameter selection are
        the same on R as on J, at a memory cost independent of the number of rows."""
        x = np.asarray(x, float).ravel()
        F = self._map("rj", self._C)
        Rs = []
        for Q, Y, W in self._data:
            _, J = F(x, Q, Y, W)
            Jc = np.asarray(J).reshape(self.nr, self._C, self.nx).transpose(1, 0, 2).reshape(-1, self.nx)
            Rs.append(np.linalg.qr(Jc, mode="r"))
        return Rs[0] if len(Rs) == 1 else np.linalg.qr(np.vstack(Rs), mode="r")

    def residuals_and_jacobian(self, x):
        """Residuals (N x nr) and the stacked Jacobian (N*nr x nx), rows in data order."""
        x = np.asarray(x, float).ravel()
        F = self._map("rj", self._C)
        rs, Js = [], []
        for Q, Y, W in self._data:
            r, J = F(x, Q, Y, W)
            rs.append(np.asarray(r).T)
            Js.append(np.asarray(J).reshape(self.nr, self._C, self.nx).transpose(1, 0, 2))
        r = np.vstack(rs)[: self._N]
        J = np.concatenate(Js, axis=0)[: self._N].reshape(-1, self.nx)
        return r, J
