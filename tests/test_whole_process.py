"""The whole calibrate process at scale (issue 17, targets 5, 1 and 3b): what was cut must give the same files and
numbers as what it replaces, and the parts that changed form (the big-N figure, lazy imports) must still deliver."""
from __future__ import annotations

import io
import os
import subprocess
import sys

import numpy as np
import pytest


# -- result tables without pandas: the same bytes as pandas writes --------------------------------------------------
def _pandas_csv(df, **kw):
    buf = io.StringIO()
    df.to_csv(buf, **kw)
    return buf.getvalue()


def _read(path):
    with open(path, newline="") as f:
        return f.read()


@pytest.mark.parametrize("kw", [dict(measure="pose", poses=40, holdout=7),
                                dict(measure="position", markers=(1, 2), poses=30, holdout=0, model="dh")],
                         ids=["pose-holdout", "position-2-markers"])
def test_saved_tables_are_byte_for_byte_what_pandas_writes(tmp_path, kw):
    import pandas as pd

    from kinecal.studies import calibrate

    robot = "puma7" if kw.get("model") == "dh" else "ur5"
    cal = calibrate(robot=robot, seed=3, **kw)
    cal.save(str(tmp_path))
    res = cal.solution
    names = [n for n, f in zip(res.names, res.free) if f]
    expect = {
        "parameters.csv": _pandas_csv(pd.DataFrame(cal.result["parameters"]), index=False),
        "covariance.csv": _pandas_csv(pd.DataFrame(res.covariance, index=names, columns=names)),
        "residuals.csv": _pandas_csv(cal.residuals_table(), index=False),
    }
    for name, text in expect.items():
        assert _read(tmp_path / name) == text, name
    table = cal.residuals_table()
    assert len(table) == (kw["poses"] + kw["holdout"]) * len(kw.get("markers", (1,)))
    if kw["measure"] == "position":  # NaN columns are empty fields, as pandas writes them
        assert table["rot_deg_calibrated"].isna().all()


def test_csv_writer_edge_values_match_pandas(tmp_path):
    import pandas as pd

    from kinecal.studies.csv_table import write_csv

    rng = np.random.default_rng(0)
    f = np.concatenate([rng.normal(size=200) * 10.0 ** rng.integers(-20, 20, 200),
                        [0.0, -0.0, np.nan, np.inf, -np.inf, 1e16, 9.999999999999999e15, 1e-4, 9.9e-5, 5e-324,
                         1.7976931348623157e308, 0.1, 1 / 3]])
    n = len(f)
    cols = {"f": f, "i": np.arange(n) - 7, "b": np.arange(n) % 3 == 0,
            "s": np.array([f"a,b {k}" if k % 5 == 0 else ('say "hi"' if k % 7 == 0 else f"r{k}") for k in range(n)],
                          dtype=object),
            "const": 4, "maybe": [None if k % 4 else float(k) for k in range(n)]}
    write_csv(str(tmp_path / "t.csv"), cols)
    assert _read(tmp_path / "t.csv") == _pandas_csv(pd.DataFrame(cols), index=False)
    # without the quoted strings (the joined-lines path), one column of empty fields, no rows: pandas' bytes too
    plain = {k: v for k, v in cols.items() if k != "s"} | {"t": np.array([f"r{k}" for k in range(n)], dtype=object)}
    for k, c in enumerate([plain, {"maybe": cols["maybe"]}, {"a": np.zeros(0), "b": np.zeros(0, int)},
                           {"x": [np.nan, 1.5], "y": ["", "z"]}]):
        write_csv(str(tmp_path / f"p{k}.csv"), c)
        assert _read(tmp_path / f"p{k}.csv") == _pandas_csv(pd.DataFrame(c), index=False), k
    idx = [f"p{k}" for k in range(3)]
    M = rng.normal(size=(3, 3))
    write_csv(str(tmp_path / "m.csv"), {c: M[:, k] for k, c in enumerate(idx)}, index=idx)
    assert _read(tmp_path / "m.csv") == _pandas_csv(pd.DataFrame(M, index=idx, columns=idx))
    # lists typed as pandas types them: ints with None or floats -> float64 (1.0), numpy scalars by their dtype
    # (float32 0.1, not 0.10000000149011612), bools with others and strings with numbers -> objects
    f32 = np.float32(0.1)
    lists = {"int_none": [1, None, 3], "int_float": [1, 2.5, 3], "npint_float": [np.int64(1), 2.5, 3],
             "nan_int": [np.nan, 1, 2], "ints": [1, 2, -3], "big": [2 ** 70, 1, 2], "f32": [f32, f32 * 2, f32],
             "f32_none": [f32, None, f32], "f32_py": [f32, 0.2, 1], "i32": [np.int32(1), np.int32(2), np.int32(3)],
             "f16": [np.float16(0.1)] * 3, "bool_none": [True, None, False], "bool_int": [True, 1, 0],
             "bools": [True, False, np.bool_(True)], "str_num": ["a", 1.0, f32], "str_int": ["a", 1, None],
             "none": [None] * 3, "f32_scalar": f32, "int_scalar": 7, "obj": np.array([1, None, f32], dtype=object)}
    write_csv(str(tmp_path / "l.csv"), lists)
    assert _read(tmp_path / "l.csv") == _pandas_csv(pd.DataFrame(lists), index=False)


# -- lazy imports: the simulated job (without --cv) never loads pandas; the CLI module loads neither pandas nor matplotlib -------------
def _fresh(code):
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout.strip().splitlines()[-1]


def test_importing_the_cli_loads_neither_pandas_nor_matplotlib():
    out = _fresh("import sys, kinecal.studies.cli, kinecal.problems, kinecal.solvers\n"
                 "print(sorted(m for m in ('pandas', 'matplotlib', 'pyarrow') if m in sys.modules))")
    assert out == "[]"


def test_a_simulated_calibration_without_cv_with_its_files_never_imports_pandas(tmp_path):
    out = _fresh("import os, sys\nfrom kinecal.studies import calibrate\n"
                 f"cal = calibrate(poses=30, holdout=5)\ncal.save({str(tmp_path)!r})\n"
                 f"print('pandas' in sys.modules, 'matplotlib' in sys.modules, 'scipy.linalg' in sys.modules, "
                 f"sorted(os.listdir({str(tmp_path)!r})))")
    # nor scipy.linalg: the identifiability check's pivoted QR loads LAPACK's dgeqp3 alone (~0.2 s CPU less)
    assert out == ("False True False ['covariance.csv', 'parameters.csv', 'residuals.csv', 'residuals.png', "
                   "'result.json']")
    # with --cv too: the per-row held-out table is written from its columns; cal.cv_rows is a DataFrame when read,
    # with the bytes of residuals_cv.csv
    cv_dir = str(tmp_path / "cv")
    out = _fresh("import io, sys\nfrom kinecal.studies import calibrate\n"
                 f"cal = calibrate(robot='ur5', poses=30, cv=3)\ncal.save({cv_dir!r})\n"
                 "before = 'pandas' in sys.modules\nbuf = io.StringIO()\ncal.cv_rows.to_csv(buf, index=False)\n"
                 f"same = buf.getvalue() == open({cv_dir!r} + '/residuals_cv.csv', newline='').read()\n"
                 "print(before, type(cal.cv_rows).__name__, same, cal.cv_parameters.shape[0], cal.cv_parameters.index.name)")
    assert out == "False DataFrame True 3 fold"


def test_a_calibration_from_a_plain_csv_file_never_imports_pandas(tmp_path):
    from conftest import REAL

    out = _fresh("import os, sys\nfrom kinecal.studies.cli import main\n"
                 f"code = main(['calibrate', '--robot', {REAL + '/ur10/ur10_robot.urdf'!r}, '--data', "
                 f"{REAL + '/ur10/ur10_handeye_23.csv'!r}, '--base-frame', 'universe', '--tool-frame', 'wrist_3_link', "
                 f"'--cv', '3', '--jobs', '1', '--out', {str(tmp_path)!r}])\n"
                 "print(code, 'pandas' in sys.modules)")
    assert out == "0 False"


# -- the residual figure of many rows: a 2-D histogram that holds every row ---------------------------------------
def _columns(n, n_hold=0, rot=True):
    rng = np.random.default_rng(1)
    pos0, pos1 = rng.lognormal(0.0, 0.3, n), rng.lognormal(-4.0, 0.3, n)
    pos1[5] = np.nan  # a missing value is left out, not drawn at zero
    r = (rng.lognormal(-1, 0.2, n), rng.lognormal(-5, 0.2, n)) if rot else (np.full(n, np.nan),) * 2
    return {"set": np.array(["train"] * (n - n_hold) + ["holdout"] * n_hold, dtype=object),
            "pos_mm_frames_only": pos0, "pos_mm_calibrated": pos1, "rot_deg_frames_only": r[0],
            "rot_deg_calibrated": r[1]}


def test_the_residual_figure_of_many_rows_is_a_histogram_of_every_row(tmp_path):
    from matplotlib.collections import QuadMesh

    from kinecal.studies.style import DENSITY_ABOVE, residual_plot, save

    n = DENSITY_ABOVE + 1500
    cols = _columns(n, n_hold=300)
    fig = residual_plot(cols, "many rows")
    axes = fig.axes
    assert len(axes) == 2
    for ax, q in zip(axes, ("pos_mm", "rot_deg")):
        meshes = [c for c in ax.collections if isinstance(c, QuadMesh)]
        assert len(meshes) == 2  # frames only, calibrated
        for mesh, kind in zip(meshes, ("frames_only", "calibrated")):
            v = cols[f"{q}_{kind}"]
            assert float(np.ma.sum(mesh.get_array())) == np.count_nonzero(np.isfinite(v))  # every finite row
            # no row bin holds rows of both sets (the split at row n - 300 falls inside a uniform bin of n / 200)
            ex = mesh.get_coordinates()[0, :, 0]
            assert ex[0] == -0.5 and ex[-1] == n - 0.5 and np.all(np.diff(ex) > 0)
            held = cols["set"] == "holdout"
            b = np.searchsorted(ex, np.arange(n), side="right") - 1
            assert all(len(set(held[b == k])) <= 1 for k in range(len(ex) - 1))
            assert abs(len(ex) - 1 - 200) <= 2  # about DENSITY_BINS[0] bins still
        assert all(len(line.get_xdata()) <= 2 for line in ax.lines)  # legend proxies and the held-out line only
        assert ax.get_yscale() == "log"
        assert "bins" in ax.get_xlabel()
    paths = save(fig, str(tmp_path / "big"), pdf=False)
    assert [os.path.basename(p) for p in paths] == ["big.png"] and os.path.getsize(paths[0]) > 10_000


def test_the_residual_figure_of_few_rows_keeps_one_marker_per_row():
    import pandas as pd

    from kinecal.studies.style import residual_plot

    cols = _columns(120, rot=False)
    for table in (cols, pd.DataFrame(cols)):  # a mapping of arrays or the DataFrame
        fig = residual_plot(table, "few rows")
        (ax,) = fig.axes  # position data: no rotation panel
        assert not ax.collections
        assert sorted(len(line.get_xdata()) for line in ax.lines) == [120, 120]


# -- example-robot-data arms without their meshes: the same pinocchio model -----------------------------------------
def test_model_only_loading_gives_example_robot_datas_model():
    import example_robot_data as erd

    from kinecal.models.robots import MODEL_ONLY_ROBOTS, _model_only

    for name in MODEL_ONLY_ROBOTS:
        m = _model_only(name)
        assert m is not None and m == erd.load(name).model, name
    assert _model_only("solo12") is None  # not listed: erd.load


# -- kinematics over many rows in blocks: the bits of one call ------------------------------------------------------
def test_kinematics_in_blocks_equal_one_call_and_pinocchio():
    import pinocchio as pin

    from kinecal.models import load_robot
    from kinecal.models.robots import pinocchio_configuration

    chain = load_robot("ur5")
    rng = np.random.default_rng(4)
    N = 2 * chain.MAP_ROWS + 37  # two full blocks and a short one, compiled (N >= COMPILE_ROWS)
    assert N >= chain.COMPILE_ROWS
    Q = rng.uniform(-np.pi, np.pi, (N, chain.n_joints))
    p = chain.params.nominal
    T = chain.fk_many(Q, p)
    one = np.asarray(chain._mapped("fk", N)(Q.T, p))  # one call over all rows, its DM converted
    assert np.array_equal(T, one.reshape(4, N, 4).transpose(1, 0, 2))
    assert T.transpose(1, 0, 2).flags.c_contiguous  # the layout of one call's result (reductions follow it)
    pm, data = chain.pin_model, chain.pin_model.createData()
    fid = pm.getFrameId(chain.skeleton.tool_frame)
    for i in (0, chain.MAP_ROWS, N - 1):  # a row of each block against pinocchio at nominal parameters
        pin.framesForwardKinematics(pm, data, pinocchio_configuration(pm, chain, Q[i]))
        assert np.allclose(T[i], data.oMf[fid].homogeneous, atol=1e-12)


# -- the identifiability check primes the solve's first evaluation --------------------------------------------------
def test_the_checks_pass_serves_the_first_evaluation_with_the_same_bits():
    from kinecal.solvers import IpoptGaussNewton, check_identifiability, clear_caches, solve
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.studies.bench_open_chain import _problem
    from kinecal.models import load_robot

    chain = load_robot("ur5", model="placement")
    problem, _, _ = _problem(chain, 3000, seed=5)
    clear_caches()
    backend = least_squares_backend(problem)
    ev = backend.evaluator
    backend.check_identifiability(problem, prime=True)
    assert len(ev._chunks) > 1  # (one chunk: its buffer serves a repeated x anyway)
    primed = ev.evaluate(problem.x0)
    n0 = ev.n_evals
    ev.clear_cache()
    fresh = ev.evaluate(problem.x0)
    assert ev.n_evals == n0 + 1  # the primed answer came from the cache, this one from a pass
    assert primed[0] == fresh[0] and np.array_equal(primed[1], fresh[1]) and np.array_equal(primed[2], fresh[2])
    # the whole solve: check then solve in one call = the check, then a solve from an empty cache
    a = solve(problem, IpoptGaussNewton())
    free, _, _ = check_identifiability(problem)
    ev.clear_cache()
    b = solve(problem.with_free(free), IpoptGaussNewton(), check=False)
    assert np.array_equal(a.x, b.x) and a.iterations == b.iterations


def test_f_alone_after_a_rejected_point_is_a_residual_pass_with_the_same_bits():
    from kinecal.models import load_robot
    from kinecal.solvers import clear_caches
    from kinecal.solvers.least_squares import _Problem
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.studies.bench_open_chain import _problem

    chain = load_robot("ur5", model="placement")
    problem, _, _ = _problem(chain, 3000, seed=6)
    problem = problem.with_prior(problem.x0, np.full(len(problem.x0), 1e-3))  # f with a prior term
    clear_caches()
    backend = least_squares_backend(problem)
    backend.check_identifiability(problem)  # loads the data
    ev = backend.evaluator
    rng = np.random.default_rng(7)
    xs = [problem.x0 + rng.normal(0, 1e-3, len(problem.x0)) for _ in range(4)]
    ev.clear_cache()
    f0 = ev.evaluate_f(xs[0])  # a full pass (no point rejected yet)
    assert ev.n_f_evals == 0
    f1 = ev.evaluate_f(xs[1])  # xs[0] was never asked for its gradient: rejected, so residuals alone from here
    f2 = ev.evaluate_f(xs[2])
    assert ev.n_f_evals == 2
    ev.evaluate(xs[2])  # accepted: f requests take full passes again
    ev.evaluate_f(xs[3])
    assert ev.n_f_evals == 2
    for x, f in zip(xs, (f0, f1, f2)):
        ev.clear_cache()
        assert f == ev.evaluate(x)[0]  # bit for bit
    prob = _Problem(ev, problem, np.ones(len(problem.x0), bool))
    ev.clear_cache()
    prob.f(xs[0]), prob.f(xs[1])  # the second by a residual-only pass
    fr = prob.f(xs[3])
    ev.clear_cache()
    assert fr == prob.fgh(xs[3])[0]  # the prior term added the same way


def test_residuals_at_an_evaluated_point_come_from_its_pass_with_the_same_bits():
    from kinecal.models import load_robot
    from kinecal.solvers import clear_caches
    from kinecal.solvers.methods import least_squares_backend
    from kinecal.studies.bench_open_chain import _problem

    chain = load_robot("ur5", model="placement")
    problem, _, _ = _problem(chain, 2100, seed=8)  # chunks with a padded last one
    clear_caches()
    backend = least_squares_backend(problem)
    backend.check_identifiability(problem)
    ev = backend.evaluator
    rng = np.random.default_rng(9)
    xs = [problem.x0 + rng.normal(0, 1e-3, len(problem.x0)) for _ in range(3)]
    for x in xs:
        ev.evaluate(x)
    kept = [ev.residuals(x) for x in xs[1:]]  # the last two evaluations: no pass
    ev.clear_cache()
    fresh = [ev.residuals(x) for x in xs[1:]]
    assert all(a.shape == (2100, ev.nr) and np.array_equal(a, b) for a, b in zip(kept, fresh))
    kept[0][:] = 0.0  # a copy: the kept residuals are not the caller's
    ev.evaluate(xs[1])
    assert np.array_equal(ev.residuals(xs[1]), fresh[0])


# -- the frames' closed-form start: the products' top rows alone, the bits of the full 4 x 4 products --------------
def _register_frames_full_products(chain, rows, iterations=30):
    """register_frames' pose alternation as it was written before: full 4 x 4 products, their top rows read."""
    from kinecal.models import marker_block, transforms as tf
    from kinecal.problems.frames import _T, _project_so3

    p = chain.params.nominal.copy()
    for blk in ["base", marker_block(chain.markers[0])]:
        for c in ("x", "y", "z", "rx", "ry", "rz"):
            p[chain.params.names.index(f"{blk}.{c}")] = 0.0
    Finv = tf.inv_many(chain.fk_many(rows.q, p))
    Tm = np.zeros((len(rows), 4, 4))
    Tm[:, 3, 3] = 1
    Tm[:, :3, 3] = rows.y[:, :3]
    Tm[:, :3, :3] = rows.y[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)
    B, Tt = np.eye(4), np.eye(4)
    for _ in range(iterations):
        Bs = Tm @ tf.inv(Tt) @ Finv
        B = _T(_project_so3(Bs[:, :3, :3].sum(0)), Bs[:, :3, 3].mean(0))
        Ts = Finv @ tf.inv(B) @ Tm
        Tt = _T(_project_so3(Ts[:, :3, :3].sum(0)), Ts[:, :3, 3].mean(0))
    return B, Tt


def test_register_frames_top_row_products_equal_the_full_products_and_find_the_true_frames():
    from kinecal.models import load_robot, transforms as tf
    from kinecal.problems import register_frames
    from kinecal.problems.simulate import measure, perturbed_parameters, random_configurations

    chain = load_robot("ur5")
    rng = np.random.default_rng(11)
    names = [n for n in chain.params.names if n.startswith(("base.", "tool"))]
    truth = perturbed_parameters(chain, 0.05, 0.2, rng, names=names)  # frames 5 cm / 0.2 rad off, joints nominal
    rows = measure(chain, random_configurations(chain, 2500, rng), truth, "pose", 1e-4, 1e-4, rng)
    got = register_frames(chain, rows)
    B, Tt = _register_frames_full_products(chain, rows)
    ref = dict(zip(("base.x", "base.y", "base.z", "base.rx", "base.ry", "base.rz"),
                   [*B[:3, 3], *tf.rpy_from_matrix(B[:3, :3])]))
    tool = [n for n in got if n.startswith("tool")]
    ref.update(zip(tool, [*Tt[:3, 3], *tf.rpy_from_matrix(Tt[:3, :3])]))
    assert got.keys() == ref.keys()
    # the same dot products: equal to rounding (bit for bit with numpy's matmul loops, as measured on the 2-core box)
    assert max(abs(got[k] - ref[k]) for k in got) < 1e-13
    # and the closed form finds the frames the data were simulated with (noise 0.1 mm / 0.1 mrad on 2500 rows)
    i = {n: k for k, n in enumerate(chain.params.names)}
    assert max(abs(got[k] - truth[i[k]]) for k in got) < 2e-5
