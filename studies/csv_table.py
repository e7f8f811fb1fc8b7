"""CSV tables written without pandas, byte for byte as ``pandas.DataFrame(columns).to_csv(path, index=False)`` writes
them (pandas' defaults: comma, ``\\n`` line ends, minimal quoting, a float as its shortest round-trip text, NaN and
None as an empty field).

The calibrate job writes its result tables with it: importing pandas (with pyarrow, which pandas loads when it is
installed) costs ~100 MB of resident memory and a few tenths of a second, on a path (simulated data, the default
job) that needs no DataFrame otherwise. tests/test_whole_process.py (test_csv_writer_edge_values_match_pandas)
compares the bytes with pandas' own.
"""
from __future__ import annotations

import csv
import math

import numpy as np


def _text(v) -> str:
    """One field of an object column as pandas writes it: None and NaN empty, a Python float by repr (shortest
    round trip), anything else by str (numpy scalars by their own dtype's shortest text: np.float32(0.1) is 0.1)."""
    if v is None:
        return ""
    if isinstance(v, (float, np.floating)):
        if math.isnan(v):
            return ""
        return repr(v) if isinstance(v, float) else str(v)
    if isinstance(v, np.generic):  # numpy ints and bools: their Python value's text
        return str(v.item())
    return str(v)


def _infer(vals):
    """A list's values as pandas' DataFrame constructor types them (its object-to-dtype inference): numpy scalars
    of one numeric or bool dtype -> that dtype; bools only -> bool; ints only -> int64; numbers mixed with floats,
    NaN or None -> float64 (None a NaN); anything else (strings, bools mixed with other values, all None) -> None,
    an object column written value by value."""
    if not vals:
        return None
    kinds = {type(x) for x in vals}
    if len(kinds) == 1 and issubclass(next(iter(kinds)), np.generic) and np.asarray(vals[0]).dtype.kind in "fiub":
        return np.array(vals, dtype=np.asarray(vals[0]).dtype)
    if all(isinstance(x, (bool, np.bool_)) for x in vals):
        return np.array(vals, dtype=bool)
    if all(x is None or (isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_)))
           for x in vals):
        if all(isinstance(x, (int, np.integer)) for x in vals):
            try:
                return np.array(vals, dtype=np.int64)
            except OverflowError:  # beyond int64: pandas keeps such a column as objects
                return None
        if any(x is not None for x in vals):
            return np.array([np.nan if x is None else float(x) for x in vals])
    return None


def _column(v, n):
    """A column as a list of n field texts (a scalar is repeated, as a DataFrame broadcasts it)."""
    a = np.asarray(v) if not isinstance(v, (list, tuple)) else _infer(list(v))
    if a is not None and a.ndim == 0:  # a scalar: typed as its own one-value column (np.float32(0.1) -> 0.1)
        t = _column(a.reshape(1), 1)[0] if a.dtype.kind in "fiub" else _text(v if not isinstance(v, np.ndarray)
                                                                              else a.item())
        return [t] * n
    if a is not None and a.dtype.kind in "fiub":
        if len(a) != n:
            raise ValueError(f"column of {len(a)} values in a table of {n} rows")
        if a.dtype == np.float64:  # Python's repr: the shortest round trip, as numpy's str (pandas' text), 2x faster
            if not len(a):
                return []
            t = repr(a.tolist())[1:-1].split(", ")  # the list's repr: each float's repr, in one C call
            return ["" if v == "nan" else v for v in t] if np.isnan(a).any() else t
        t = a.astype(str)
        if a.dtype.kind == "f":
            t[np.isnan(a)] = ""
        return t.tolist()
    vals = list(v) if a is None else list(a)  # an object column (pandas keeps an object array's dtype)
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
        if len(names) > 1 and not any(_needs_quotes(c) for c in [names, *cols]):
            # no field to quote: the csv module's lines are the fields joined by commas (5x faster at 20000 rows)
            f.write(",".join(names) + "\n")
            if n:
                f.write("\n".join(map(",".join, zip(*cols))) + "\n")
            return
        w = csv.writer(f, lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
        w.writerow(names)
        w.writerows(zip(*cols))


def _needs_quotes(texts) -> bool:
    """Whether csv's QUOTE_MINIMAL would quote a field of `texts`: one holding the delimiter, the quote character or
    a line break (a row of one empty field is quoted too: write_csv's joined lines are only for two columns and up)."""
    try:
        s = "".join(texts)
    except TypeError:  # (a field that is not text: the csv module's str() of it)
        return True
    return "," in s or '"' in s or "\n" in s or "\r" in s
