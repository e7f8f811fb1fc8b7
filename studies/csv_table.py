"""CSV tables written without pandas, byte for byte as ``pandas.DataFrame(columns).to_csv(path, index=False)`` writes
them (pandas' defaults: comma, ``\\n`` line ends, minimal quoting, a float as its shortest round-trip text, NaN and
None as an empty field).

The calibrate job writes its result tables with it: importing pandas (with pyarrow, which pandas loads when it is
installed) costs ~100 MB of resident memory and a few tenths of a second, on a path (simulated data, the default
job) that needs no DataFrame otherwise. tests/test_csv_table.py compares the bytes with pandas' own.
"""
from __future__ import annotations

import csv
import math

import numpy as np


def _text(v) -> str:
    """One field as pandas writes it: floats by repr (shortest round trip; NaN empty), bools and ints by str."""
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, np.generic):  # numpy ints and bools: their Python value's text
        return str(v.item())
    return str(v)


def _column(v, n):
    """A column as a list of n field texts (a scalar is repeated, as a DataFrame broadcasts it)."""
    a = np.asarray(v) if not isinstance(v, (list, tuple)) else None
    if a is not None and a.ndim == 0:
        t = _text(v if not isinstance(v, np.ndarray) else a.item())
        return [t] * n
    if a is not None and a.dtype.kind in "fiub":
        if len(a) != n:
            raise ValueError(f"column of {len(a)} values in a table of {n} rows")
        if a.dtype == np.float64:  # Python's repr: the shortest round trip, as numpy's str (pandas' text), 2x faster
            return ["" if t == "nan" else t for t in map(float.__repr__, a.tolist())]
        t = a.astype(str)
        if a.dtype.kind == "f":
            t[np.isnan(a)] = ""
        return t.tolist()
    vals = list(v) if a is None else list(a)
    if len(vals) != n:
        raise ValueError(f"column of {len(vals)} values in a table of {n} rows")
    return [_text(x) for x in vals]


def write_csv(path: str, columns: dict, index=None, index_label: str = "") -> None:
    """Write `columns` ({name: values or a scalar}, in order) to `path` as pandas' ``to_csv`` does: without an
    index (``index=False``) or, with `index` (labels per row), a first column headed `index_label` (a DataFrame's
    unnamed index: an empty header field)."""
    names = list(columns)
    lens = [len(v) for v in columns.values() if np.ndim(v) > 0 or isinstance(v, (list, tuple))]
    n = len(index) if index is not None else (lens[0] if lens else 1)
    cols = [_column(columns[c], n) for c in names]
    if index is not None:
        names = [index_label] + names
        cols = [[_text(x) for x in (index.tolist() if isinstance(index, np.ndarray) else index)]] + cols
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
        w.writerow(names)
        w.writerows(zip(*cols))
