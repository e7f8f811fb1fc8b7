"""Least-squares evaluation in fixed-size chunks: (f, J'r, J'J) of a per-row residual, summed over the rows.

The per-row Function (x, q, y, w) -> (r, J') (J = dr/dx over ALL parameters, so a change of the free set needs no
rebuild) is generated once and evaluated over chunks of C rows: by its row-vectorised kernel (C generated for the
structure, compiled in the background and cached on disk keyed by the structure), until that is built by the row
interpreter (one compiled library for every structure), and where neither runs by CasADi's compiled map; the same
bits on each path. Each chunk's evaluation writes its residuals r_c (C nr) and stacked Jacobian J_c (C nr x nx) into
numpy buffers in place; f = 0.5 sum_c r_c'r_c, J'r = sum_c J_c'r_c and J'J = sum_c J_c'J_c are then BLAS products.
(The per-row J'J in generated code cost 2-4x more to evaluate and most of the compile time: nx^2 scalar sums per
row against one matrix product per chunk.) The expression graph never grows with the number of rows; the data are
plain arrays that can be swapped between solves (cross-validation folds, Monte Carlo draws, reweighting).
A pass over several chunks runs on up to pass_threads() threads (the kernel's and the interpreter's calls and the
BLAS products release the GIL), each into buffers of its own, the chunks' products added in chunk order: the same
bits on any number of threads.
"""
from __future__ import annotations

import contextlib
import contextvars
import os
import signal
import threading
import time

import casadi as ca
import numpy as np

# the compiled-code cache lives with the models (the chain's kinematics use it too); its names stay importable here
from kinecal.models.codegen import CompileWarning, RowKernel, cache_dir, compiled  # noqa: F401
from kinecal.models import rowvm
from kinecal.models.common import available_cores

_BLAS = None  # threadpoolctl's controller, made on first use (False: not installed)
_THREADED_FLOPS = 1 << 18  # OpenBLAS runs a product of fewer multiply-adds (m n k) on one thread anyway


def one_blas_thread():
    """A context in which BLAS runs on one thread (threadpoolctl; a no-op without it). The chunk products are
    small (a few thousand rows by tens of parameters): threads gain little on an idle machine and lose several
    times on a loaded one, where OpenBLAS's threads wait for cores; one thread also gives the same rounding on
    every machine and executor."""
    global _BLAS
    if _BLAS is None:
        try:
            from threadpoolctl import ThreadpoolController

            _BLAS = ThreadpoolController()
        except ImportError:
            _BLAS = False
    if _BLAS is False or _ONE_THREAD[0]:  # inside a one-thread scope already: entering costs ~20 us a call
        return contextlib.nullcontext()
    return _one_thread_scope()


_ONE_THREAD = [0]  # depth of nested one_blas_thread scopes in this process


@contextlib.contextmanager
def _one_thread_scope():
    with _BLAS.limit(limits=1, user_api="blas"):
        _ONE_THREAD[0] += 1
        try:
            yield
        finally:
            _ONE_THREAD[0] -= 1


_PASS_THREADS = [None]  # a limit set by pass_threads_limit (None: none)


def pass_threads() -> int:
    """Threads for a pass over several chunks: KINECAL_PASS_THREADS if set (it overrides the rules that follow; 1:
    one thread, to compare), else 1 under a limit of pass_threads_limit (the parent's own folds), off the main
    thread (a caller's thread pool: its threads share the cores) or in a process started by multiprocessing (the
    cross-validation's folds, an executor's tasks, a user's process pool: its siblings have the other cores), else
    the cores this process may run on, at most 8."""
    env = os.environ.get("KINECAL_PASS_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"KINECAL_PASS_THREADS={env!r}: give a whole number of threads (1: one)") from None
    if _PASS_THREADS[0] is not None:
        return _PASS_THREADS[0]
    if threading.current_thread() is not threading.main_thread():
        return 1
    from multiprocessing import process

    if process.current_process().daemon or process.parent_process() is not None:
        return 1
    return max(1, min(available_cores(), 8))


@contextlib.contextmanager
def pass_threads_limit(n: int):
    """At most n threads for the passes over several chunks inside (the parent's own folds, beside its workers)."""
    old = _PASS_THREADS[0]
    _PASS_THREADS[0] = max(1, int(n)) if old is None else min(old, max(1, int(n)))
    try:
        yield
    finally:
        _PASS_THREADS[0] = old


_GEQRF = []  # [numpy's LAPACK dgeqrf as a ctypes function, or None: np.linalg.qr], settled on first use
_GEQRF_LOCK = threading.Lock()  # (the first use may be in several pass threads at once)


def _geqrf():
    """LAPACK dgeqrf of the library numpy's own linear algebra calls (the ILP64 scipy-openblas of numpy's wheels:
    scipy_dgeqrf_64_, looked up through numpy.linalg's extension, which links it), as a ctypes function, or None
    (another build; then np.linalg.qr). np.linalg.qr holds the GIL while it factors, so chunk QRs on several threads
    ran one at a time; a ctypes call releases it. Taken only when it gives np.linalg.qr's bytes on test matrices
    (the unblocked and the blocked code paths of the routine; the same routine with the same workspace query)."""
    with _GEQRF_LOCK:
        if not _GEQRF:
            fn = None
            try:
                import ctypes

                from numpy.linalg import _umath_linalg

                cfg = np.__config__.CONFIG["Build Dependencies"]["lapack"]
                if cfg.get("name") == "scipy-openblas" and "USE64BITINT" in cfg.get("openblas configuration", ""):
                    f = ctypes.CDLL(_umath_linalg.__file__).scipy_dgeqrf_64_
                    f.argtypes = [ctypes.c_void_p] * 8
                    f.restype = None
                    rng = np.random.default_rng(7)
                    if all(_qr_r(A, f).tobytes() == np.linalg.qr(A, mode="r").tobytes()
                           for A in (rng.standard_normal((37, 5)), rng.standard_normal((300, 150)))):
                        fn = f
            except Exception:  # noqa: BLE001  any layout or loading surprise: np.linalg.qr, the same numbers
                fn = None
            _GEQRF.append(fn)
    return _GEQRF[0]


def chunk_qr_r(J) -> np.ndarray:
    """R of J = Q R (min(m, n) x n upper triangular) for a float64 J, the bytes of ``np.linalg.qr(J, mode="r")``,
    without holding the GIL where numpy's LAPACK is reachable (_geqrf)."""
    fn = _geqrf()
    return np.linalg.qr(J, mode="r") if fn is None else _qr_r(J, fn)


def _qr_r(A, geqrf):
    """np.linalg.qr(A, mode="r") by dgeqrf (`geqrf` the Fortran routine, 64-bit integers): a column-major copy, the
    workspace query, the factorisation, the upper triangle of the top min(m, n) rows."""
    import ctypes

    m, n = A.shape
    a = np.array(A, dtype=np.float64, order="F", copy=True)
    if m == 0 or n == 0:
        return np.linalg.qr(A, mode="r")
    tau = np.empty(min(m, n))
    mm, nn, lda = (ctypes.c_int64(v) for v in (m, n, max(1, m)))
    info, lwork, query = ctypes.c_int64(0), ctypes.c_int64(-1), np.empty(1)
    ref = ctypes.byref
    geqrf(ref(mm), ref(nn), a.ctypes.data, ref(lda), tau.ctypes.data, query.ctypes.data, ref(lwork), ref(info))
    work = np.empty(max(1, int(query[0])))
    lwork = ctypes.c_int64(len(work))
    geqrf(ref(mm), ref(nn), a.ctypes.data, ref(lda), tau.ctypes.data, work.ctypes.data, ref(lwork), ref(info))
    if info.value < 0:
        raise ValueError(f"illegal value in {-info.value}th argument of internal geqrf")
    return np.triu(a[: min(m, n), :])


@contextlib.contextmanager
def _sigint_held(hold: bool):
    """SIGINT blocked inside (POSIX): a Ctrl-C then arrives when it is unblocked, at a point where it is handled
    (the threads started inside inherit the mask; Python handles signals in the main thread anyway)."""
    if not hold or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _wait_all(threads, live, turn, failed):
    """Wait until every started thread has left its work (live: entered, left), even through a Ctrl-C (put first
    in `failed`, so that the threads stop at their next chunk and the caller raises it once they have all ended),
    then join them (they are ending)."""
    while True:
        try:
            with turn:
                turn.wait_for(lambda: live[0] >= len(threads) and live[1] == live[0])
            break
        except KeyboardInterrupt as e:
            with turn:
                failed.insert(0, e)
                turn.notify_all()
    for th in threads:
        try:
            th.join()
        except KeyboardInterrupt as e:  # (its work is done: it is ending)
            failed.insert(0, e)


def _same(a, b) -> bool:
    """np.array_equal(a, b) for a float array a and a kept float array b or None (False): the same answer without
    its argument conversions (the inner fits ask it ~2 10^4 times)."""
    return b is not None and a.shape == b.shape and bool((a == b).all())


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
        self.nq, self.ny = residual.size1_in(1), residual.size1_in(2)
        # dense outputs (the zero-copy buffers below write nonzeros only); J' so that a chunk's output, column-major
        # nx x (C nr), is the C-ordered stacked Jacobian (C nr) x nx
        rj = ca.Function("kc_rjt_row", [x, q, y, w], [ca.densify(r), ca.densify(J.T)])
        self._rj, self._compile = rj, compile
        # the chunks' passes: the row-vectorised kernel (models.codegen.RowKernel) once it is built; until then the
        # row interpreter (models.rowvm: no compile of its own); CasADi's compiled map where neither runs. The same
        # bits on every path, so a first run neither waits for gcc nor gives other numbers.
        # (no kernel build where the interpreter's own compile failed: the same compiler, one warning, not two)
        self._row_kernel = RowKernel(rj, build=rowvm.available) if compile else None
        self._rows = None if self._row_kernel is None else self._row_kernel.ready()
        self._vm = rowvm.row_program(rj) if compile and self._rows is None else None
        self._rj_fun = None
        info = {"compiled": compile, "compile_s": 0.0, "cache": "row kernel" if self._rows else "row interpreter"}
        if self._rows is None and self._vm is None:
            self._rj_fun, info = compiled(rj, compile)
        self._kargs = None  # per chunk, the kernel's (or interpreter's) arguments (set_data)
        self.chunk = int(chunk)
        self._maps: dict = {}
        self.info = {"compiled": info["compiled"], "compile_s": info["compile_s"], "cache": info.get("cache"),
                     "row_kernel_lanes": None if self._rows is None else self._rows[1],
                     "row_interpreter": self._vm is not None, "build_s": time.perf_counter() - t0}
        self._r_fun = self._r_prog = None  # residuals alone (built on first use: evaluate_f), its interpreter program
        self._r_bufs = None
        self._f_x = self._f_last = None  # x and f of the last residual-only pass
        self._f_pending = False  # the last point asked for f alone has not been asked for its gradient (yet)
        self._f_cheap = False  # f requests take residual-only passes (after a rejected trial point)
        self.n_f_evals = 0
        self._bufs = None
        self._bound = None  # the buffer whose inputs are the single chunk's arrays
        self._last_x = None
        self._prev_x = self._prev = None  # the full evaluation before the last (a solver's accepted point)
        self._x_at = None  # x of the residuals and Jacobians now in the buffers
        self.n_evals = 0  # passes that computed r and J (several chunks: a sweep over them; one: a buffer evaluation)

    @property
    def rj_fun(self) -> ca.Function:
        """The per-row (r, J') Function, compiled (CasADi's C, cached) on first use: the map's evaluations."""
        if self._rj_fun is None:
            self._rj_fun, info = compiled(self._rj, self._compile)
            self.info["compile_s"] += info["compile_s"]
        return self._rj_fun

    def _map(self, C):
        if C not in self._maps:
            self._maps[C] = self.rj_fun.map(f"rjt_{C}", "serial", C, [0], [])
        return self._maps[C]

    def chunk_rows(self, N) -> int:
        """Rows per chunk for N rows: all of them up to `chunk`, else the chunk count ceil(N / chunk) shared out
        evenly (at most one padded row per chunk), rounded up to a multiple of 8."""
        n_chunks = max(1, -(-N // self.chunk))
        per = -(-N // n_chunks)  # ceil
        return max(8, -(-per // 8) * 8)

    def set_data(self, q, y, w):
        """Rows as arrays (N x nq, N x ny, N x nr); padded to whole chunks with zero weights (a padded row's
        residual and Jacobian are zero). New weights for the same q and y (a robust reweighting) are written into
        the existing chunk arrays."""
        q, y, w = (np.array(a, dtype=float, copy=True) for a in (q, y, w))  # never alias the caller's arrays
        switched = False
        if self._rows is None and self._row_kernel is not None:  # the kernel's background build done yet?
            self._rows = self._row_kernel.ready()
            if self._rows is not None:
                self.info["row_kernel_lanes"] = self._rows[1]
                switched = self._bufs is not None
        if (self._bufs is not None and q.shape == self._q.shape and y.shape == self._y.shape
                and w.shape == self._w.shape and np.array_equal(q, self._q) and np.array_equal(y, self._y)):
            if not np.array_equal(w, self._w):
                self._w = w
                C = self._C
                for k, args in enumerate(self._chunks):
                    part = w[k * C:(k + 1) * C]
                    args[2][: len(part)] = part  # padded rows keep weight zero
                self.clear_cache()
            if switched:
                self._bind()  # the kernel for the chunks as they are (new data are bound below)
            return
        N = len(q)
        C = self.chunk_rows(N)
        n_chunks = max(1, -(-N // C))
        self._C, self._N = C, N
        self._q, self._y, self._w = q, y, w
        self.clear_cache()
        self._r_bufs = None  # the residual-only buffer is made for these chunks on first use
        # the chunks' inputs: a (rows x k) C-ordered array is the column-major (k x rows) matrix CasADi expects
        self._chunks = []
        for k in range(n_chunks):
            lo, hi = k * C, min((k + 1) * C, N)
            args = [np.zeros((C, a.shape[1])) for a in (q, y, w)]
            for a, src in zip(args, (q, y, w)):
                a[: hi - lo] = src[lo:hi]
            if hi - lo < C:  # padding: the last row's joints and measurement (a valid pose), weight zero
                args[0][hi - lo:], args[1][hi - lo:] = q[hi - 1], y[hi - 1]
            self._chunks.append(args)
        # zero-copy evaluation: the row kernel, the row interpreter or CasADi's map reads a chunk's arrays and writes its
        # r and J' into ONE pair of output arrays (memory bounded by the chunk size whatever the number of rows; a
        # threaded pass adds a pair per thread)
        self._xbuf = np.zeros(self.nx)
        self._outs = [np.zeros((C, self.nr)), np.zeros((C * self.nr, self.nx))]
        self._bind()

    def _bind(self):
        """The evaluation of the chunks: the row kernel's or the row interpreter's calls with each chunk's pointers,
        or CasADi's map buffer (again when the kernel's build is done: set_data)."""
        C = self._C  # (the output arrays stay: what they hold at _x_at stays valid)
        self._rj_threads = None  # the other threads' buffers and calls (_threads), made for these chunks on first use
        if self._rows is not None and C % self._rows[1] == 0:  # the kernel: each chunk's pointers, made once here
            self._kargs = self._kernel_args(self._outs)
            self._bufs = (None, self._rows[0])
            return
        if self._vm is not None:
            self._kargs = [self._vm.args(C, [self._xbuf, *args], self._outs) for args in self._chunks]
            self._bufs = (None, self._vm)
            return
        self._kargs = None
        F = self._map(C)
        assert all(F.sparsity_out(i).is_dense() for i in range(2)) and all(
            F.sparsity_in(i).is_dense() for i in range(4)), "buffer evaluation needs dense inputs and outputs"
        buf, ev = F.buffer()
        buf.set_arg(0, memoryview(self._xbuf))
        for i, o in enumerate(self._outs):
            buf.set_res(i, memoryview(o))
        self._bufs = (buf, ev)  # buf kept alive: ev writes through it

    def _kernel_args(self, outs):
        """The row kernel's arguments for each chunk, writing into `outs` (pointers, made once per buffer)."""
        ptr = lambda a: a.ctypes.data  # noqa: E731
        return [(self._C, ptr(self._xbuf), *(ptr(a) for a in args), *(ptr(o) for o in outs)) for args in self._chunks]

    def _rj_calls(self):
        """This thread's (r, J') buffers and run(k) (chunk k evaluated into them): the evaluator's own."""
        buf, ev = self._bufs
        kargs = self._kargs
        if kargs is not None:
            return self._outs, lambda k: ev(*kargs[k])
        return self._outs, self._map_run(buf, ev)

    def _map_run(self, buf, ev):
        """run(k): chunk k's arrays bound to CasADi's map buffer `buf` (argument 0, x, bound once), then evaluated."""
        def run(k):
            for i, a in enumerate(self._chunks[k]):
                buf.set_arg(i + 1, memoryview(a))
            ev()

        return run

    def _threads(self, kind, T):
        """Up to T threads' (buffers, run(k)) for passes of `kind` ("rj": r and J'; "r": residuals alone), the first
        this thread's; one where the calls hold the GIL (CasADi's map). The others write into buffers of their own:
        the kernel is stateless C, the interpreter gets a context per thread (its scalars and work slots)."""
        if kind == "rj":
            mine, threads = self._rj_calls(), self._rj_threads
            if self._kargs is None or T <= 1:
                return [mine]
            threads = self._rj_threads = self._rj_threads or []
            threads.extend(self._thread_rj(t) for t in range(len(threads) + 1, T))
            return [mine, *threads[:T - 1]]
        run, xbuf, out, prog, threads = self._r_bufs
        if prog is None or T <= 1:
            return [((out,), run)]
        if len(threads) < T - 1:
            for t in range(len(threads) + 1, T):
                o = np.zeros_like(out)
                calls = [prog.args(self._C, [xbuf, *args], [o], prog.context(t)) for args in self._chunks]
                threads.append(((o,), lambda k, calls=calls: prog(*calls[k])))
        return [((out,), run), *threads[:T - 1]]

    def _thread_rj(self, t):
        """Thread t's (r, J') buffers and run(k)."""
        outs = [np.zeros_like(o) for o in self._outs]
        ev = self._bufs[1]
        if self._vm is not None and ev is self._vm:
            ctx = self._vm.context(t)
            kargs = [self._vm.args(self._C, [self._xbuf, *args], outs, ctx) for args in self._chunks]
        else:
            kargs = self._kernel_args(outs)
        return outs, lambda k: ev(*kargs[k])

    def _chunk_passes(self, x):
        """For each chunk, its residuals r (C x nr) and stacked Jacobian J (C nr x nx) at x (the same two arrays,
        overwritten chunk after chunk: consume them before the next)."""
        x = np.asarray(x, float).ravel()
        if len(self._chunks) == 1 and self._x_at is not None and np.array_equal(x, self._x_at):
            yield self._outs  # a single chunk already evaluated at x
            return
        self._xbuf[:] = x
        self._x_at = None
        outs, run = self._rj_calls()
        for k in range(len(self._chunks)):
            run(k)
            yield outs
        if len(self._chunks) == 1:
            self._x_at = x.copy()

    def _single_pass(self, x):
        """_chunk_passes for one chunk: the kernel's or the interpreter's call with the chunk's pointers, or CasADi's
        map buffer, whose inputs stay bound after the first call (_bind makes a new buffer for new data)."""
        if _same(x, self._x_at):
            return self._outs  # already evaluated at x (the residuals of a reweighting, then the solve's start)
        buf, ev = self._bufs
        self._x_at = None
        self._xbuf[:] = x
        self.n_evals += 1  # a pass over the rows (counted here: evaluate and trial_f share the buffer)
        if self._kargs is not None:
            ev(*self._kargs[0])
            self._x_at = x.copy()
            return self._outs
        if self._bound is not buf:
            for i, a in enumerate(self._chunks[0]):
                buf.set_arg(i + 1, memoryview(a))
            self._bound = buf
        ev()
        self._x_at = x.copy()
        return self._outs

    def evaluate(self, x):
        """(f, J'r, J'J) at x (all parameters); cached for repeated calls at the same x."""
        x = np.asarray(x, float).ravel()
        self._f_pending = False  # the point asked for f is now asked for more: it was accepted
        if self._f_cheap and _same(x, self._f_x):
            self._f_cheap = False  # a residual-only point was accepted: back to full passes for f
        return self._evaluate(x)

    def clear_cache(self):
        """Forget every evaluation kept for a repeated x (new data; a benchmark timing solves from scratch)."""
        self._last_x = self._prev_x = self._x_at = self._f_x = None
        self._last_r = self._prev_r = None
        self._f_pending = self._f_cheap = False

    def _keep(self, x, fgh, r_all=None):
        """Keep (f, J'r, J'J) at x as the last full evaluation, the one before it as the previous: Ipopt returns its
        last accepted point after rejected trials (evaluated too), and its Solution's statistics ask for it again.
        r_all: the residuals of that pass (several chunks: N x nr, for residuals(x) without another pass)."""
        self._prev_x, self._prev, self._prev_r = self._last_x, getattr(self, "_last", None), getattr(self, "_last_r",
                                                                                                     None)
        self._last_x, self._last, self._last_r = x.copy(), fgh, r_all
        return fgh

    def _r_store(self):
        """An N x nr array for a pass's residuals: the previous evaluation's, recycled (it is being dropped)."""
        old = getattr(self, "_prev_r", None)
        if old is not None and old.shape == (self._N, self.nr) and old is not getattr(self, "_last_r", None):
            self._prev_x = self._prev = self._prev_r = None  # forgotten before it is overwritten
            return old
        return np.empty((self._N, self.nr))

    def _pass(self, x, kind="rj", full=True, each=None):
        """Sums over the chunks' passes at x (several chunks), added in chunk order: f = 0.5 sum |r|^2 and, `full`,
        J'r and J'J (each from +0.0) with the residuals copied into one N x nr array (padded rows dropped). Returns
        (f, J'r, J'J, r_all, each(J) of every chunk in chunk order), None for what was not asked. kind "rj": the
        (r, J') passes; "r": the residuals alone (f only).

        The chunks run on up to pass_threads() threads (chunk k on thread k mod T), each into buffers of its own;
        a thread computes its chunks' products (r'r, J'r, J'J: BLAS on one thread each), which are added in chunk
        order as soon as every earlier chunk's are (kept until then; a thread waits rather than run more than 2T
        chunks ahead, so memory stays bounded by the chunk size and the threads). The same additions in the same
        order whatever the number of threads: the same bits. A failure or a Ctrl-C stops every thread at its next
        chunk; it is raised once all have ended. The one place these sums are written: evaluate, jacobian_r(prime)
        and evaluate_f give the same bits because they run the same additions in the same order."""
        n = len(self._chunks)
        lanes = self._threads(kind, min(pass_threads(), n))
        T = len(lanes)
        if kind == "rj":
            self._xbuf[:] = x
            self._x_at = None
        else:
            self._r_bufs[1][:] = x
        C, N = self._C, self._N
        r_all = self._r_store() if full else None
        g = H = None
        if full:
            g, H = np.zeros(self.nx), np.zeros((self.nx, self.nx))
        sums = [0.0, 0]  # f, and the next chunk whose products are to be added
        parts, extras, failed = {}, [], []
        turn = threading.Condition()
        ahead = 2 * T  # chunks a thread may run ahead of the next to add: a few products kept, whatever the lag

        def add_ready():
            """Add the products of the chunks done, in chunk order from the next one (one adder at a time)."""
            with turn:
                while sums[1] in parts:
                    fk, gk, Hk, ek = parts.pop(sums[1])
                    sums[0] += fk
                    if full:
                        np.add(g, gk, out=g)
                        np.add(H, Hk, out=H)
                    if each is not None:
                        extras.append(ek)
                    sums[1] += 1
                turn.notify_all()

        def work(t):
            outs, run = lanes[t]
            try:
                for k in range(t, n, T):
                    with turn:  # (the thread of the next chunk to add never waits: no deadlock)
                        turn.wait_for(lambda: failed or k - sums[1] < ahead)
                        if failed:
                            return
                    run(k)
                    r = outs[0]
                    rv = r.reshape(-1)
                    fk = 0.5 * float(rv @ rv)
                    J = outs[1] if kind == "rj" else None
                    if full:
                        r_all[k * C:min((k + 1) * C, N)] = r[: min(C, N - k * C)]
                        part = (fk, J.T @ rv, J.T @ J, None if each is None else each(J))
                    else:
                        part = (fk, None, None, None if each is None else each(J))
                    with turn:
                        parts[k] = part
                    add_ready()
            except BaseException as e:  # raised by the caller's thread, after every thread has ended
                with turn:
                    failed.append(e)
                    turn.notify_all()

        # each thread in a copy of the caller's context: numpy's floating-point error settings (np.errstate) hold
        # in the threads as in the caller. Their ends are counted here (`live`), not by Thread.join alone: on Python
        # 3.11 a join that a KeyboardInterrupt interrupts marks a running thread as ended, and the next join returns
        live = [0, 0]  # threads that entered their work, threads that left it

        def thread(t):
            with turn:
                live[0] += 1
            try:
                work(t)
            finally:
                with turn:
                    live[1] += 1
                    turn.notify_all()

        started = []
        # SIGINT held for the pass (POSIX; the threads inherit the mask): a Ctrl-C lands when it ends (a pass is
        # short), not inside Thread.start, where it could leave a thread started but not known
        with _sigint_held(T > 1):
            try:
                for t in range(1, T):
                    th = threading.Thread(target=contextvars.copy_context().run, args=(thread, t),
                                          name=f"kinecal-pass-{t}", daemon=True)
                    th.start()
                    started.append(th)
                work(0)
            except BaseException as e:  # (a thread that could not start): the threads stop at their next chunk
                with turn:
                    failed.append(e)
                    turn.notify_all()
            finally:  # no thread outlives the pass (a fork beside a running thread is not safe: studies/parallel.py),
                # nor writes into the buffers the next pass uses (one that starts late finds `failed` and returns)
                _wait_all(started, live, turn, failed)
        if failed:
            raise failed[0]
        assert sums[1] == n
        f = sums[0]
        return f, g, H, r_all, (extras if each is not None else None)

    def _blas_scope(self):
        """One BLAS thread for a chunk's products big enough to be threaded (below that, OpenBLAS uses one anyway)."""
        return one_blas_thread() if self._C * self.nr * self.nx ** 2 > _THREADED_FLOPS else contextlib.nullcontext()

    def _evaluate(self, x):
        if _same(x, self._last_x):
            return self._last
        if _same(x, self._prev_x):
            return self._prev
        with self._blas_scope():
            if len(self._chunks) == 1:  # small data (cross-validation folds): no accumulators, no generator
                r, J = self._single_pass(x)
                rv = r.reshape(-1)
                # + 0.0: the sums below start from +0.0, which turns a -0.0 entry into +0.0; the same bits here
                f = 0.0 + 0.5 * float(rv @ rv)
                g = J.T @ rv
                g += 0.0
                H = J.T @ J
                H += 0.0
            else:
                f, g, H, r_all, _ = self._pass(x)
                self.n_evals += 1
                return self._keep(x, (f, g, H), r_all)
        return self._keep(x, (f, g, H))

    def trial_f(self, x) -> float:
        """f at x, the same bits as ``evaluate(x)[0]``, for the Gauss-Newton loop's trial points: one chunk, a pass
        without the products J'r and J'J (a rejected or final trial never needs them); the pass stays in the buffer,
        so that evaluate(x) after it (an accepted point) only adds the products. Several chunks: evaluate (a full pass,
        kept for the accepted point's gradient)."""
        x = np.asarray(x, float).ravel()
        if len(self._chunks) != 1:
            return self.evaluate(x)[0]
        if _same(x, self._last_x):
            return self._last[0]
        if _same(x, self._prev_x):
            return self._prev[0]
        with self._blas_scope():
            r, _ = self._single_pass(x)
            rv = r.reshape(-1)
            return 0.0 + 0.5 * float(rv @ rv)

    def evaluate_f(self, x) -> float:
        """f = 0.5 sum |r|^2 at x, the same bits as ``evaluate(x)[0]``, for a solver that asks for f first and for
        the gradient only at an accepted point (Ipopt's line search). A full pass serves an accepted point's
        gradient and Hessian from the cache; once a point asked for f was not asked for more (a rejected trial:
        Ipopt at 10^4 rows ends with 3-4 of them at the rounding floor), f requests take passes of the residuals
        alone (their own function, on the row interpreter, or CasADi's compiled map where it does not run; about a
        third of a full pass and no products) until such a point is accepted. One chunk: evaluate (its buffer already serves a repeated x)."""
        x = np.asarray(x, float).ravel()
        if len(self._chunks) == 1 or any(k is not None and np.array_equal(x, k) for k in (self._last_x, self._prev_x)):
            return self._evaluate(x)[0]
        if self._f_x is not None and np.array_equal(x, self._f_x):
            return self._f_last
        if self._f_pending:  # the last point asked for f got no gradient request: it was rejected
            self._f_cheap = True
        self._f_pending = True
        if not self._f_cheap:
            return self._evaluate(x)[0]
        if self._r_bufs is None:
            if self._r_fun is None:
                nx = self.nx
                xs = ca.SX.sym("x", nx)
                qs, ys, ws = (ca.SX.sym(n, k) for n, k in (("q", self.nq), ("y", self.ny), ("w", self.nr)))
                self._r_fun = ca.Function("kc_r_row", [xs, qs, ys, ws], [ca.densify(self.residual(xs, qs, ys, ws))])
                # (made once per evaluator: the program does not depend on the data)
                self._r_prog = rowvm.row_program(self._r_fun) if self.info["compiled"] else None
            out, xbuf = np.zeros((self._C, self.nr)), np.zeros(self.nx)
            prog = self._r_prog
            if prog is not None:  # the row interpreter (no compile of its own; the same bits)
                calls = [prog.args(self._C, [xbuf, *args], [out]) for args in self._chunks]
                self._r_bufs = (lambda k: prog(*calls[k]), xbuf, out, prog, [])
            else:  # CasADi's compiled map
                F = compiled(self._r_fun, self.info["compiled"])[0].map(f"r_{self._C}", "serial", self._C, [0], [])
                buf, ev = F.buffer()
                buf.set_arg(0, memoryview(xbuf))
                buf.set_res(0, memoryview(out))
                self._r_bufs = (self._map_run(buf, ev), xbuf, out, None, [])
        # evaluate's multi-chunk sum, in its order and BLAS-thread setting: the same bits
        with self._blas_scope():
            f = self._pass(x, kind="r", full=False)[0]
        self.n_f_evals += 1
        self._f_x, self._f_last = x.copy(), f
        return f

    def jacobian_r(self, x, prime: bool = False) -> np.ndarray:
        """The triangular factor R (nx x nx) of the stacked Jacobian J = Q R, by QR of each chunk's Jacobian and
        a final QR of the stacked factors: J'J = R'R, and rank, column norms and base-parameter selection are
        the same on R as on J, at a memory cost independent of the number of rows.
        prime: also sum (f, J'r, J'J) from the same chunk passes and keep them as ``evaluate(x)``'s cached answer
        (a solve that starts at x after its identifiability check then skips one pass over the data). Only where
        evaluate would run the very same products (several chunks, on one BLAS thread): the same bits."""
        x = np.asarray(x, float).ravel()
        prime = prime and len(self._chunks) > 1 and self._C * self.nr * self.nx ** 2 > _THREADED_FLOPS
        with one_blas_thread():
            if len(self._chunks) == 1:  # (its buffer may hold x's pass already)
                return [chunk_qr_r(J) for _, J in self._chunk_passes(x)][0]
            # prime: evaluate's multi-chunk sums, in its order
            f, g, H, r_all, Rs = self._pass(x, full=prime, each=chunk_qr_r)
            if prime:
                self.n_evals += 1
                self._keep(x, (f, g, H), r_all)
            return np.linalg.qr(np.vstack(Rs), mode="r")

    def residuals(self, x) -> np.ndarray:
        """Residuals (N x nr), rows in data order (a copy; from the last or previous evaluation's pass when at its x)."""
        x = np.asarray(x, float).ravel()
        for kx, kr in ((self._last_x, getattr(self, "_last_r", None)), (self._prev_x, getattr(self, "_prev_r", None))):
            if kr is not None and _same(x, kx):
                return kr.copy()
        return np.vstack([r.copy() for r, _ in self._chunk_passes(x)])[: self._N]

    def residuals_and_jacobian(self, x):
        """Residuals (N x nr) and the stacked Jacobian (N*nr x nx), rows in data order (copies)."""
        rs, Js = [], []
        for r, J in self._chunk_passes(x):
            rs.append(r.copy())
            Js.append(J.copy())
        return np.vstack(rs)[: self._N], np.vstack(Js)[: self._N * self.nr]
