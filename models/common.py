"""Small shared helpers of every layer: a bounded cache keyed by value, atomic file writes, read-only arrays."""
from __future__ import annotations

import hashlib
import os
import tempfile
from collections import OrderedDict
from types import MappingProxyType

import numpy as np


class BoundedCache:
    """A least-recently-used mapping of at most ``maxsize`` entries. Keys are values (structure fingerprints,
    option tuples), never ``id()`` of an object: an id is reused once its object is freed."""

    def __init__(self, maxsize: int = 32):
        self.maxsize = int(maxsize)
        self._d: OrderedDict = OrderedDict()

    def get(self, key, default=None):
        try:
            self._d.move_to_end(key)
        except KeyError:
            return default
        return self._d[key]

    def put(self, key, value):
        self._d[key] = value
        self._d.move_to_end(key)
        while len(self._d) > self.maxsize:
            self._d.popitem(last=False)
        return value

    def get_or_build(self, key, build):
        hit = self.get(key)
        return hit if hit is not None else self.put(key, build())

    def clear(self):
        self._d.clear()

    def __len__(self):
        return len(self._d)


def fingerprint(*parts) -> str:
    """A short sha256 of the parts' representations (CasADi Functions by their serialised form)."""
    h = hashlib.sha256()
    for p in parts:
        if hasattr(p, "serialize"):
            h.update(p.serialize().encode())
        elif isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p).tobytes())
            h.update(str(p.shape).encode())
        else:
            h.update(repr(p).encode())
        h.update(b"\x00")
    return h.hexdigest()[:24]


def atomic_write(path: str, write, mode: str = "w", check=None, binary_path: bool = False):
    """Write ``path`` so that a reader never sees a half-written file: ``write`` fills a temporary file next to
    it (given an open file object, or with ``binary_path=True`` the temporary path, for writers such as pandas'
    ``to_parquet`` that open the file themselves), ``check(tmp)`` may inspect it, then it is renamed over ``path``.
    Nothing is left behind on failure. Returns ``path``."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=d)
    try:
        if binary_path:
            os.close(fd)
            write(tmp)
        else:
            with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as f:
                write(f)
        if check is not None:
            check(tmp)
        os.chmod(tmp, _file_mode())  # mkstemp makes it 0600: give it what open() would (a ROS node reads it)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _file_mode() -> int:
    """The mode the user's umask gives a new regular file (0666 & ~umask)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def frozen_array(a, dtype=float):
    """A read-only copy of `a` (None stays None): data inside a problem can never change under a built solver."""
    if a is None:
        return None
    if isinstance(a, np.ndarray) and not a.flags.writeable and a.flags.owndata and a.dtype == np.dtype(dtype):
        return a  # already one of ours: nothing can write to it
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def frozen_mapping(d) -> MappingProxyType:
    """A read-only view of a copy of `d`, with its array values made read-only copies."""
    out = {}
    for k, v in dict(d or {}).items():
        if isinstance(v, np.ndarray):
            v = frozen_array(v, v.dtype)
        elif isinstance(v, dict):
            v = frozen_mapping(v)
        elif isinstance(v, list):
            v = tuple(v)
        out[k] = v
    return MappingProxyType(out)


ZERO_BELOW = 1e-12  # |v| below this is written as 0 (rounding residue of a composed transform, not a value)


def number_text(v) -> str:
    """A float as written in every exported file (URDF, YAML, command lines): the shortest text that reads back to
    the same double (Python's repr), with |v| < 1e-12 written as 0.0 and an exponent always after a decimal point
    (``1.0e-05``, not ``1e-05``: YAML 1.1 readers such as PyYAML, which xacro's ``load_yaml`` uses, read a number
    without a point as a string). Not finite: ValueError."""
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"cannot write the non-finite number {v}")
    if abs(v) < ZERO_BELOW:
        return "0.0"
    s = repr(v)
    if "e" in s and "." not in s:
        mantissa, exponent = s.split("e")
        s = f"{mantissa}.0e{exponent}"
    return s


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system says, else the CPU count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
