"""Compiled CasADi Functions: C code generated once, built with the system's compiler (gcc -O1) and cached on disk
keyed by the hash of the Function's serialised form (the structure of a model, never its data), and in memory.

Used by the least-squares evaluator (solvers.evaluator) and by the chain's forward kinematics over many rows.
``$KINECAL_CACHE`` sets the cache folder (default ~/.cache/kinecal); the libraries live in its ``jit`` folder.
"""
from __future__ import annotations

import hashlib
import os
import platform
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


def _build_key(fun: ca.Function, cc: str) -> str:
    """The cache key: the Function's serialised form and what the library's binary depends on besides it (the
    platform, the machine architecture, CasADi's version: its generated C and calling convention, the compiler), so
    that a cache folder shared by different machines (a network drive of cluster workers) never hands one a library
    built for another."""
    env = f"{sys.platform}|{platform.machine()}|casadi {ca.__version__}|{cc}|-O1"
    return hashlib.sha256((env + "\n" + fun.serialize()).encode()).hexdigest()[:24]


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
        # built next to the cache (one filesystem: the final rename is atomic and cannot fail across devices)
        with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
            name = f"kc_{key}"
            cg = ca.CodeGenerator(name + ".c", {"with_header": False})
            cg.add(fun)
            cg.generate(tmp + os.sep)
            tmp_so = os.path.join(tmp, name + ".so")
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
        ext = _load(fun, so)
        if ext is None:  # built but not loadable (a broken toolchain): say so once and evaluate uncompiled
            why = f"{cc}: the library it built cannot be loaded"
            if why not in _WARNED:
                _WARNED.add(why)
                warnings.warn(f"compiling {fun.name()} failed ({why}); evaluating it uncompiled (slower, same "
                              f"numbers)", CompileWarning, stacklevel=2)
            return fun, {"compiled": False, "compile_s": time.perf_counter() - t0, "cache": "failed", "error": why}
    _COMPILED.put(key, ext)
    info["compile_s"] = time.perf_counter() - t0
    return ext, info
