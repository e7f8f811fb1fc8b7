"""Benchmark: what a user waits for, the whole ``kinecal calibrate`` process (interpreter start included).

Target 1 (issue 17): ``kinecal calibrate --cv 5`` on the UR10 file (the README's command), wall clock of the whole
process with the compiled-code cache warm, median of R runs, against FIGAROH's ``cv.py ur10 full_map on`` (the
side-by-side driver of the shared tools: the same file and folds), run alternately with kinecal's runs in the same
session. FIGAROH runs only when its venv exists ($FIGAROH_PYTHON, else ~/.cache/kinecal-figaroh/venv; this study
never creates it); otherwise kinecal alone is reported.

Target 2: a simulated data set of the shape of a real 401-row case: the TIAGo of example-robot-data, from the head
camera frame (xtion_rgb_optical_frame) up through the head joints and down the arm to a hand frame
(wrist_ft_tool_link), 9 joints, 66 placement parameters, 400 rows of 6D poses, joint placement errors of a
centimetre (sd 10 mm / 0.5 deg) and millimetre noise (1 mm / 0.05 deg), calibrated with the measured-data method
(``--prior auto --loss cauchy``) and ``--cv 5``. Printed: its warm whole process against the UR10 run's (target
<= 2.5x) and its first run with an empty compiled-code cache ($KINECAL_CACHE a new folder) against its warm run
(target <= 1.5x). The first run evaluates on the row interpreter while the model's row kernel builds at the lowest
priority; the build goes on after the run, and the benchmark waits for it (untimed: runs.csv's
kernel_build_after_s) before the next run.

Target 5: ``kinecal calibrate --poses 20000`` (simulated UR5, the default job at scale): the whole process against
its own solve time (``solve_s`` of result.json; target <= 3x) and its peak memory (max RSS; target <= 300 MB).

Every run is a fresh ``python -m kinecal.studies.cli calibrate ...`` process; times are wall clock [s]; the peak
memory of each process is its max RSS [MB] (wait4's usage of that process and the children it waited for).
``quick=True`` (tests): kinecal alone, one run each without warm-up, a 30-row TIAGo set with --cv 2, 500 UR5 poses
and no cold run.

    python -m kinecal.studies.bench_end_to_end      # kinecal-out/bench_end_to_end/{summary.json,runs.csv}
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

UR10 = ["--robot", "kinecal-data:ur10", "--data", "kinecal-data:ur10", "--base-frame", "universe", "--tool-frame",
        "wrist_3_link", "--measure", "pose", "--cv", "5"]
FIGAROH_UR10 = ["ur10", "full_map", "on"]


def tiago_head_args(rows=400, cv=5):
    """The simulated 6D head-camera-to-hand case (module docstring)."""
    return ["--robot", "tiago", "--base-frame", "xtion_rgb_optical_frame", "--tool-frame", "wrist_ft_tool_link",
            "--measure", "pose", "--poses", str(rows), "--holdout", "0", "--error-mm", "10", "--error-deg", "0.5",
            "--noise-mm", "1", "--noise-deg", "0.05", "--prior", "auto", "--loss", "cauchy", "--cv", str(cv),
            "--seed", "1"]


def figaroh_python() -> str | None:
    """FIGAROH's venv python when it exists (never made here)."""
    py = os.environ.get("FIGAROH_PYTHON") or os.path.join(os.path.expanduser("~"), ".cache", "kinecal-figaroh",
                                                          "venv", "bin", "python")
    return py if os.path.exists(py) else None


def timed(cmd, env=None, cwd=None) -> dict:
    """Wall clock [s] of one process and its peak RSS [MB]: the largest of the process and of its children it
    waited for (the fold workers), from wait4's resource usage of that one process (getrusage's RUSAGE_CHILDREN is
    the maximum over every child so far: a smaller run after FIGAROH's would show nothing). An upper bound: Linux
    carries the spawning process's high-water mark through the fork and exec, so it is at least this process's RSS
    at the spawn (30-100 MB here; the targets' 300 MB is well above)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)  # (reaped here: Popen must not wait for it again)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])} ... failed ({p.returncode}): {stderr.strip()[-2000:]}")
    return {"wall_s": wall, "maxrss_mb": usage.ru_maxrss / 1024, "stdout": stdout}  # (Linux: kB)


def _wait_for_builds(folder, timeout=600.0) -> float:
    """Seconds until no background build's marker (*.building) is left in the cache folder `folder`."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if not any(n.endswith(".building") for n in (os.listdir(folder) if os.path.isdir(folder) else ())):
            break
        time.sleep(0.1)
    return time.perf_counter() - t0


def kinecal_cmd(args, out):
    return [sys.executable, "-m", "kinecal.studies.cli", "calibrate", *args, "--out", out]


def _cores() -> int:
    from .parallel import available_cores

    return available_cores()


def _bytecode() -> dict:
    """How many of kinecal's own modules have bytecode that the import system will use (a .pyc in __pycache__
    whose recorded source mtime and size match the file): an installed wheel has all of them; an editable install
    has them after `make` compiled the tree, and none where PYTHONDONTWRITEBYTECODE is set and nothing compiled it
    (then every kinecal process recompiles ~60 files: ~0.1-0.25 s of CPU, part of the measured wall clock)."""
    import importlib.util
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent
    fresh = total = 0
    for sub in ("models", "problems", "solvers", "studies"):
        for src in sorted((root / sub).glob("*.py")):
            total += 1
            try:
                header = pathlib.Path(importlib.util.cache_from_source(str(src))).read_bytes()[:16]
            except OSError:
                continue
            st = src.stat()
            # header: magic, flags (0: validated by mtime and size), source mtime, source size (PEP 552)
            fresh += (header[:4] == importlib.util.MAGIC_NUMBER and int.from_bytes(header[4:8], "little") == 0
                      and int.from_bytes(header[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
                      and int.from_bytes(header[12:16], "little") == st.st_size & 0xFFFFFFFF)
    return {"fresh": fresh, "modules": total}


def _median(v):
    v = sorted(v)
    n = len(v)
    return None if not n else (v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2]))


def main(out_dir, quick=False, repeats=None):
    import pandas as pd

    os.makedirs(out_dir, exist_ok=True)
    R = repeats or (1 if quick else 3)
    work = tempfile.mkdtemp(prefix="kinecal-e2e-")
    env = dict(os.environ)
    runs = []

    def run(label, cmd, env=env, cwd=None):
        r = timed(cmd, env, cwd)
        runs.append({"case": label, "wall_s": r["wall_s"], "maxrss_mb": r["maxrss_mb"]})
        return r

    fig_py = None if quick else figaroh_python()
    from .figaroh_rows import default_tools

    tools = default_tools()
    if fig_py and not os.path.exists(os.path.join(tools, "cv.py")):
        fig_py = None
    tiago = tiago_head_args(30, 2) if quick else tiago_head_args()
    try:
        if not quick:  # warm-up (untimed): fills the compiled-code cache of both structures
            timed(kinecal_cmd(UR10, os.path.join(work, "ur10")), env)
            timed(kinecal_cmd(tiago, os.path.join(work, "tiago")), env)
        fenv = dict(os.environ, FIGAROH_WORK=os.path.join(work, "figaroh"))
        for _ in range(R):  # alternating: the machine's load hits both alike
            run("kinecal_ur10", kinecal_cmd(UR10, os.path.join(work, "ur10")))
            if fig_py:
                run("figaroh_ur10", [fig_py, os.path.join(tools, "cv.py"), *FIGAROH_UR10], env=fenv, cwd=tools)
        for _ in range(R):
            run("kinecal_tiago_head_warm", kinecal_cmd(tiago, os.path.join(work, "tiago")))
        if not quick:
            for k in range(R):
                cold = dict(env, KINECAL_CACHE=os.path.join(work, f"cold-cache-{k}"))  # empty: codegen + gcc
                run("kinecal_tiago_head_cold", kinecal_cmd(tiago, os.path.join(work, "tiago-cold")), env=cold)
                # the row kernel's build goes on after the run (at the lowest priority): waited for, untimed, so that
                # it takes no core from the next runs; how long it went on is recorded
                runs[-1]["kernel_build_after_s"] = _wait_for_builds(os.path.join(cold["KINECAL_CACHE"], "jit"))
        big = ["--poses", "500" if quick else "20000"]
        for _ in range(R):
            run("kinecal_ur5_20000" if not quick else "kinecal_ur5_500", kinecal_cmd(big, os.path.join(work, "big")))
        with open(os.path.join(work, "big", "result.json")) as f:
            big_solve_s = json.load(f)["solve_s"]
        with open(os.path.join(work, "ur10", "result.json")) as f:
            ur10_cv = json.load(f)["metrics"]["cv"]
        with open(os.path.join(work, "tiago", "result.json")) as f:
            tiago_res = json.load(f)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    df = pd.DataFrame(runs)
    df.to_csv(os.path.join(out_dir, "runs.csv"), index=False)
    med = {c: _median(list(g["wall_s"])) for c, g in df.groupby("case")}
    peak = {c: (None if g["maxrss_mb"].isna().all() else float(g["maxrss_mb"].max())) for c, g in df.groupby("case")}
    k_ur10, f_ur10 = med["kinecal_ur10"], med.get("figaroh_ur10")
    t_warm, t_cold = med["kinecal_tiago_head_warm"], med.get("kinecal_tiago_head_cold")
    big_case = "kinecal_ur5_500" if quick else "kinecal_ur5_20000"
    t_big = med[big_case]
    summary = {
        "quick": bool(quick), "repeats": R, "median_wall_s": med, "peak_rss_mb": peak,
        "figaroh": fig_py is not None,
        # what the runs had: the cores kinecal's --jobs auto may use, whether Python may write bytecode, and how
        # many of kinecal's modules had usable bytecode (_bytecode; FIGAROH's library is compiled at its install)
        "cores": _cores(), "bytecode_cache": not os.environ.get("PYTHONDONTWRITEBYTECODE"),
        "kinecal_bytecode": _bytecode(),
        "target1_kinecal_over_figaroh": None if f_ur10 is None else k_ur10 / f_ur10,
        "target2_tiago_warm_over_ur10": t_warm / k_ur10,
        "target2_tiago_cold_over_warm": None if t_cold is None else t_cold / t_warm,
        "target2_kernel_build_after_cold_s": (None if "kernel_build_after_s" not in df else
                                              _median(list(df["kernel_build_after_s"].dropna()))),
        "target5_whole_over_solve": t_big / big_solve_s, "target5_solve_s": big_solve_s,
        "targets": {"t1_le_one_third": None if f_ur10 is None else bool(k_ur10 <= f_ur10 / 3),
                    "t2_warm_le_2.5x_ur10": bool(t_warm <= 2.5 * k_ur10),
                    "t2_cold_le_1.5x_warm": None if t_cold is None else bool(t_cold <= 1.5 * t_warm),
                    "t5_whole_le_3x_solve": bool(t_big <= 3 * big_solve_s),
                    "t5_peak_le_300mb": None if peak.get(big_case) is None else bool(peak[big_case] <= 300)},
        "ur10_cv": ur10_cv, "tiago_head": {"rows": tiago_res["n_poses_train"], "n_params": tiago_res["n_params"],
                                           "rank": tiago_res["rank"], "cv": tiago_res["metrics"]["cv"]},
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"whole process, wall clock, median of {R} [s]:")
    for c in sorted(med):
        print(f"  {c:28s} {med[c]:8.2f}" + (f"   peak {peak[c]:.0f} MB" if peak.get(c) else ""))
    if f_ur10 is not None:
        print(f"target 1: kinecal / FIGAROH on the UR10 file = {k_ur10 / f_ur10:.3f} (target <= 0.333)")
    else:
        print("target 1: FIGAROH's venv not found: kinecal alone")
    print(f"target 2: TIAGo head-to-hand {tiago_res['n_poses_train']} rows warm / UR10 = {t_warm / k_ur10:.2f} "
          f"(target <= 2.5)" + ("" if t_cold is None else f"; cold cache / warm = {t_cold / t_warm:.2f} "
                                                         f"(target <= 1.5)"))
    print(f"target 5: --poses {big[1]} whole process {t_big:.2f} s = {t_big / big_solve_s:.1f}x its solve "
          f"({big_solve_s:.2f} s; target <= 3)" + (f", peak {peak[big_case]:.0f} MB (target <= 300)" if peak.get(big_case)
                                                  else ""))
    return summary


if __name__ == "__main__":
    main("kinecal-out/bench_end_to_end")
