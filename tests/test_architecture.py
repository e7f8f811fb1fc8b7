"""The seam: the data flow is one way, and every registered problem (a user's plugin's too) is solved by one call.

models -> problems -> solvers -> studies: models import none of the other three, problems neither solvers nor
studies, solvers not studies (imports inside functions included).
"""
import ast
import json
import os

import numpy as np
import pytest

from conftest import HERE

ROOT = os.path.dirname(HERE)
LAYERS = ("models", "problems", "solvers", "studies")
FORBIDDEN = {"models": {"problems", "solvers", "studies"}, "problems": {"solvers", "studies"},
             "solvers": {"studies"}, "studies": set()}


def _imports(path, layer):
    """The kinecal layers a module imports (absolute `kinecal.X` and relative `..X` / `.` imports)."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                mods = [node.module or ""]
            elif node.level == 1:
                mods = [f"kinecal.{layer}"]
            else:  # from ..X import: the sibling layer X, or the names imported from the package root
                mods = [f"kinecal.{node.module}"] if node.module else [f"kinecal.{a.name}" for a in node.names]
        else:
            continue
        for m in mods:
            parts = m.split(".")
            if parts[0] == "kinecal" and len(parts) > 1 and parts[1] in LAYERS:
                out.append((parts[1], node.lineno))
    return out


def test_the_data_flow_is_one_way():
    bad = []
    for layer in LAYERS:
        for dirpath, _, files in os.walk(os.path.join(ROOT, layer)):
            for f in files:
                if f.endswith(".py"):
                    p = os.path.join(dirpath, f)
                    bad += [f"{os.path.relpath(p, ROOT)}:{ln} imports kinecal.{dep}"
                            for dep, ln in _imports(p, layer) if dep in FORBIDDEN[layer]]
    assert not bad, "imports against the flow models -> problems -> solvers -> studies:\n" + "\n".join(bad)


def test_the_import_check_sees_imports_inside_functions(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from kinecal.solvers import solve\n    from ..studies import cli\n")
    assert [d for d, _ in _imports(str(p), "problems")] == ["solvers", "studies"]


def _load_plugins():
    from kinecal.studies.plugins import load_plugin

    load_plugin(os.path.join(HERE, "plugin_ballbar.py"))


def test_every_registered_problem_is_solved_by_one_call_and_answers():
    from kinecal.problems import LeastSquaresProblem, NlpProblem, example, problem_names, summary
    from kinecal.solvers import Solution, solve

    _load_plugins()
    names = problem_names()
    assert "ballbar_distance" in names and "open_chain_ls" in names
    for name in names:
        assert summary(name), f"{name}: no one-line summary"
        problem = example(name)
        assert isinstance(problem, (LeastSquaresProblem, NlpProblem)), name
        assert problem.name == name
        sol = solve(problem)
        assert isinstance(sol, Solution) and sol.success, f"{name}: {sol.status}"
        assert sol.problem == name and len(sol.x) == len(problem.x_names)
        for n in sol.free_names[:3]:
            assert sol.value(n) == sol.x[problem.index(n)]
        assert problem.answer(sol) is not None


def test_problems_are_immutable_all_the_way_down():
    from kinecal.problems import example

    p = example("open_chain_ls")
    for a in (p.x0, p.free, p.q, p.y, p.w):
        with pytest.raises(ValueError):
            a[0] = 0
    with pytest.raises(TypeError):
        p.info["kind"] = "position"
    with pytest.raises(Exception):
        p.x0 = np.zeros(3)
    w = np.array(p.w)
    q = p.with_rows(w=w)
    w[:] = 0  # the caller's array changed after the statement: the statement did not
    assert np.any(q.w != 0)


def test_a_plugin_problem_from_python_matches_the_truth():
    """Distances only (plugin_ballbar.py): the calibrated model predicts held-out distances to the noise level,
    where the nominal model is off by the parameter errors."""
    import plugin_ballbar as bb

    from kinecal.models import load_robot
    from kinecal.problems import build, simulate
    from kinecal.solvers import solve

    _load_plugins()
    chain = load_robot("ur5", model="dh")
    rng = np.random.default_rng(7)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    problem = build("ballbar_distance", chain, bb.simulate_pairs(chain, truth, 80, rng, 1e-5))
    sol = solve(problem)
    assert sol.success and sol.unidentifiable  # distances cannot see e.g. the base frame's twin parameters
    test = bb.simulate_pairs(chain, truth, 200, rng, 0.0)

    def rms(x):
        d = np.linalg.norm(chain.points_many(test["q_a"], x)[:, 0] - chain.points_many(test["q_b"], x)[:, 0], axis=1)
        return float(np.sqrt(np.mean((d - test["distance"]) ** 2)))

    assert rms(sol.x) < 3e-5 < 1e-3 < rms(chain.params.nominal)


def test_a_plugin_problem_from_the_command_line(tmp_path, capsys):
    import pandas as pd
    import plugin_ballbar as bb

    from kinecal.models import load_robot
    from kinecal.problems import simulate
    from kinecal.studies.cli import main

    chain = load_robot("ur5", model="dh")
    rng = np.random.default_rng(1)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    d = bb.simulate_pairs(chain, truth, 60, rng)
    cols = {f"{j}_a": d["q_a"][:, k] for k, j in enumerate(chain.joint_names)}
    cols.update({f"{j}_b": d["q_b"][:, k] for k, j in enumerate(chain.joint_names)})
    cols["distance"] = d["distance"]
    csv = tmp_path / "ballbar.csv"
    pd.DataFrame(cols).to_csv(csv, index=False)
    plug = os.path.join(HERE, "plugin_ballbar.py")
    code = main(["solve", "ballbar_distance", "--plugin", plug, "--data", str(csv), "--model", "dh",
                 "--out", str(tmp_path / "out")])
    out = capsys.readouterr()
    assert code == 0, out.err
    sol = json.load(open(tmp_path / "out" / "solution.json"))
    assert sol["success"] and sol["problem"] == "ballbar_distance"
    est = {p["name"]: p["estimate"] for p in sol["parameters"]}
    # the same answer as from Python
    from kinecal.problems import build
    from kinecal.solvers import solve

    py = solve(build("ballbar_distance", chain, d))
    assert max(abs(est[n] - py.value(n)) for n in py.free_names) < 1e-9
    code = main(["solve", "no_such_problem", "--plugin", plug])
    assert code == 2 and "ballbar_distance" in capsys.readouterr().err


def test_a_fingerprint_carried_over_by_replace_never_reuses_another_residuals_solver():
    """dataclasses.replace keeps the fingerprint field: a problem given another residual (here twice the old one)
    must still be solved with its own."""
    from dataclasses import replace

    import casadi as ca

    from kinecal.problems import example
    from kinecal.solvers import solve

    p = example("open_chain_ls")
    r = p.residual
    x, q, y, w = (ca.SX.sym(n, r.size1_in(i)) for i, n in enumerate("xqyw"))
    doubled = replace(p, residual=ca.Function("doubled", [x, q, y, w], [2 * r(x, q, y, w)]))
    assert doubled.fingerprint == p.fingerprint
    a, b = solve(p), solve(doubled)
    assert b.objective == pytest.approx(4 * a.objective, rel=1e-6)  # same minimiser, four times the sum of squares
