"""FIGAROH's per-row held-out errors on the bundled real data, for the paired comparison (run outside CI).

FIGAROH 1.0.2 (its best model, ``full_map``, outlier removal on) is run by the side-by-side driver of the shared
tools (``cv.py``, 5 folds, row i in fold i mod 5, the same files and folds as ``kinecal calibrate --cv 5``) in its
own venv (about 1 GB, made by the driver's ``setup.sh``). This script reads the driver's result file and writes
``studies/data/real/figaroh_full_map_cv_rows.csv`` (dataset, row, fold, pos_mm, rot_deg: the held-out position
error [mm] and rotation error [deg] of each row, predicted by the model fitted on the other folds), which is
committed so that ``kinecal study real_data_uncertainty`` can pair it with kinecal's rows without FIGAROH.

    python -m kinecal.studies.figaroh_rows [--tools DIR] [--python PY]

DIR defaults to $FIGAROH_TOOLS, else ../shared/tools/figaroh beside the repository; PY to $FIGAROH_PYTHON, else
what DIR/setup.sh prints. Exit status 2 when FIGAROH is not available (nothing written).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "data", "real", "figaroh_full_map_cv_rows.csv")
DATASETS = ("ur10", "tiago")
MODEL, MODE = "full_map", "on"


def default_tools() -> str:
    return os.environ.get("FIGAROH_TOOLS") or os.path.join(os.path.dirname(HERE), "..", "shared", "tools", "figaroh")


def figaroh_python(tools: str) -> str | None:
    """The FIGAROH venv's python: $FIGAROH_PYTHON, or what setup.sh prints (it makes the venv when missing)."""
    py = os.environ.get("FIGAROH_PYTHON")
    if py:
        return py if os.path.exists(py) else None
    setup = os.path.join(tools, "setup.sh")
    if not os.path.exists(setup):
        return None
    r = subprocess.run(["bash", setup], capture_output=True, text=True)
    py = r.stdout.strip().splitlines()[-1] if r.returncode == 0 and r.stdout.strip() else ""
    return py if py and os.path.exists(py) else None


def rows_from_results(results: list) -> "pd.DataFrame":
    """The per-row held-out errors of every fold of every data set in the driver's result list."""
    import pandas as pd

    recs = []
    for r in results:
        if r.get("model") != MODEL or not str(r.get("tag", "")).startswith("fold"):
            continue
        fold = int(r["tag"][4:])
        for i, p, a in zip(r["val_idx"], r["val_pos_mm"], r.get("val_rot_deg") or [None] * len(r["val_idx"])):
            recs.append({"dataset": r["dataset"], "row": int(i), "fold": fold, "pos_mm": float(p),
                         # the TIAGo file measures positions only: no rotation error
                         "rot_deg": None if a is None or r["dataset"] == "tiago" else float(a)})
    return pd.DataFrame(recs).sort_values(["dataset", "row"]).reset_index(drop=True)


def run(tools: str, python: str, work: str) -> tuple[list, float]:
    """Run the driver once for both data sets; returns (its result list, wall time [s])."""
    env = dict(os.environ, FIGAROH_WORK=work)
    t0 = time.perf_counter()
    subprocess.run([python, os.path.join(tools, "cv.py"), ",".join(DATASETS), MODEL, MODE], check=True, env=env,
                   cwd=tools, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    with open(os.path.join(work, f"results_{'_'.join(DATASETS)}__{MODE}.json")) as f:
        return json.load(f), wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tools", default=default_tools(), help="the FIGAROH side-by-side driver's folder")
    ap.add_argument("--python", default=None, help="the FIGAROH venv's python")
    ap.add_argument("--out", default=OUT, help="the per-row CSV to write [the committed file]")
    args = ap.parse_args(argv)
    py = args.python or figaroh_python(args.tools)
    if not py or not os.path.exists(os.path.join(args.tools, "cv.py")):
        print(f"FIGAROH is not available (driver folder {args.tools}, python {py}): nothing written", file=sys.stderr)
        return 2
    import tempfile

    with tempfile.TemporaryDirectory() as work:
        results, wall = run(args.tools, py, work)
    df = rows_from_results(results)
    df.to_csv(args.out, index=False)
    import numpy as np

    for ds, d in df.groupby("dataset"):
        print(f"{ds}: FIGAROH {MODEL} pooled held-out {np.sqrt(np.mean(d.pos_mm ** 2)):.3f} mm over {len(d)} rows")
    print(f"wrote {args.out} ({wall:.1f} s of FIGAROH)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
