"""kinecal check: which joint sensor has moved since a reference calibration (problems.sensor_check,
studies.check, study fault_isolation).

Independent references: on the real files the injected 0.5 deg is known, and theta = scale q + offset is linear in
the offset, so the elbow offset estimated from the edited rows minus the one from the unchanged rows (the same
model, frames + elbow offset) is exactly -0.5 deg; Holm's procedure against its definition worked by hand; the
one-step Gauss-Newton fit of the study against the full solve; the false-alarm rate against its binomial bound."""
import json
import os

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from kinecal.studies.cli import main

UR10 = dict(robot=f"{REAL}/ur10/ur10_robot.urdf", data=f"{REAL}/ur10/ur10_handeye_23.csv", base="universe",
            tool="wrist_3_link", measure="pose", ref_rows=range(0, 15), joint="elbow_joint", frames=[])
# TIAGo: position rows (9 frame parameters for 14 rows): the same session, so the frames are held at the reference's
TIAGO = dict(robot=f"{REAL}/tiago/tiago_48_schunk.urdf", data=f"{REAL}/tiago/tiago_qualisys_34.csv",
             base="universe", tool="wrist_ft_tool_link", measure="position", ref_rows=range(0, 20),
             joint="arm_4_joint", frames=["--frames", "reference"])


@pytest.fixture(scope="module", params=["ur10", "tiago"])
def real_case(request, tmp_path_factory):
    """A reference calibration (kinecal calibrate, default method) from the first rows, the other rows as they are
    and with 0.5 deg added to one joint's column."""
    c = UR10 if request.param == "ur10" else TIAGO
    d = tmp_path_factory.mktemp(request.param)
    df = pd.read_csv(c["data"])
    ref = df.iloc[list(c["ref_rows"])]
    new = df.drop(index=list(c["ref_rows"]))
    moved = new.copy()
    moved[c["joint"]] += np.radians(0.5)
    for name, t in (("ref", ref), ("new", new), ("moved", moved)):
        t.to_csv(d / f"{name}.csv", index=False)
    assert main(["calibrate", "--robot", c["robot"], "--data", str(d / "ref.csv"), "--base-frame", c["base"],
                 "--tool-frame", c["tool"], "--measure", c["measure"], "--out", str(d / "reference")]) == 0
    return c, d


def _check(d, data, extra=(), out="out"):
    code = main(["check", "--reference", str(d / "reference"), "--data", str(d / data), "--out", str(d / out),
                 *extra])
    return code, json.load(open(d / out / "check.json"))


def test_real_file_unchanged_passes_and_a_slip_is_named(real_case):
    c, d = real_case
    code, doc = _check(d, "new.csv", c["frames"], "out_new")
    assert code == 0 and doc["moved"] == [] and doc["status"] == 0
    code, moved = _check(d, "moved.csv", c["frames"], "out_moved")
    assert code == 4 and moved["moved"] == [c["joint"]]
    (ch,) = moved["changes"]
    assert ch["parameter"] == f"{c['joint']}.offset"
    lo, hi = np.degrees(ch["interval"])
    assert lo < -0.5 < hi  # the interval holds the injected change (a reading 0.5 deg high: offset -0.5 deg)
    # linearity of theta = q + offset in the offset: the same model on the unchanged rows differs by exactly -0.5 deg
    before = next(s for s in doc["screen"] if s["parameter"] == ch["parameter"])
    assert np.degrees(ch["change"] - before["change"]) == pytest.approx(-0.5, abs=1e-6)
    assert moved["n_rows"] == len(pd.read_csv(c["data"])) - len(c["ref_rows"])  # 8 UR10 rows, 14 TIAGo rows


def test_bad_inputs_are_one_line_exit_2(real_case, tmp_path, capsys):
    c, d = real_case
    if c is not UR10:
        pytest.skip("the input checks do not depend on the robot")
    assert main(["check", "--reference", str(tmp_path / "nope"), "--data", str(d / "new.csv")]) == 2
    assert "--reference" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["check", "--reference", str(tmp_path / "empty"), "--data", str(d / "new.csv")]) == 2
    assert "no result.json" in capsys.readouterr().err
    pd.read_csv(d / "new.csv").drop(columns=["elbow_joint"]).to_csv(tmp_path / "nojoint.csv", index=False)
    assert main(["check", "--reference", str(d / "reference"), "--data", str(tmp_path / "nojoint.csv"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "elbow_joint" in capsys.readouterr().err
    pd.read_csv(d / "new.csv").iloc[:3].to_csv(tmp_path / "few.csv", index=False)
    assert main(["check", "--reference", str(d / "reference"), "--data", str(tmp_path / "few.csv"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "3 rows give 18 measured components" in err and "rows are needed" in err
    assert main(["check", "--reference", str(d / "reference"), "--data", str(d / "new.csv"), "--joints", "elbow",
                 "--out", str(tmp_path / "o")]) == 2
    assert "elbow" in capsys.readouterr().err


def test_holm_against_its_definition():
    from kinecal.problems.sensor_check import holm

    # sorted 0.005 (x4 = 0.02), 0.01 (x3 = 0.03) rejected at 0.05; 0.03 (x2 = 0.06) is not, nor what follows
    reject, adj = holm([0.01, 0.04, 0.03, 0.005], 0.05)
    assert reject.tolist() == [True, False, False, True]
    assert adj == pytest.approx([0.03, 0.06, 0.06, 0.02])


def test_one_gauss_newton_step_matches_the_full_solve():
    """The study's linearised fit against the solve on the same problems: same selection, estimates within 2 % of
    their sd, t within 2 %."""
    from kinecal.problems.sensor_check import isolate, linearised_fit, weighted_residual_and_jacobian
    from kinecal.solvers import solve
    from kinecal.studies import fault_isolation as fi
    from kinecal.studies.executor import task_rng

    _, tasks, _ = fi.plan(quick=True)
    picks = [t for t in tasks if t.scenario == "none"][:1] + [t for t in tasks if t.scenario == "offset"][-1:] + \
        [t for t in tasks if t.scenario == "two"][-1:]
    for k, task in enumerate(picks):
        problem = fi.trial_problem(task, task_rng(1, k))
        fit, J0 = linearised_fit(problem)
        lin = isolate(problem, fit, J0)

        def full(free):  # Ipopt to convergence (the check's own fits use the Gauss-Newton loop)
            sol = solve(problem.with_free(free))
            assert sol.success
            return (sol.x, *weighted_residual_and_jacobian(problem, sol.x))

        ref = isolate(problem, full, J0)
        assert [t.parameter for t in lin.tests] == [t.parameter for t in ref.tests]
        for a, b in zip(lin.screen + lin.tests, ref.screen + ref.tests):
            assert abs(a.change - b.change) < 0.02 * b.std
            assert a.t == pytest.approx(b.t, rel=0.02, abs=0.02)


def test_fault_isolation_quick(tmp_path):
    from kinecal.studies import fault_isolation as fi

    s = fi.main(str(tmp_path), quick=True, executor="serial")
    fa = s["false_alarm"]
    assert fa["n"] == 100
    # at a 1 % nominal rate, 7 or more alarms in 100 fault-free trials has probability 8e-5
    assert fa["k"] < 7
    big = s["detection"]["offset"][-1]
    assert big["size"] == 0.5 and big["detected"]["rate"] == 1.0 and big["isolated"]["rate"] >= 0.9
    small = s["detection"]["offset"][0]
    assert small["detected"]["rate"] < big["detected"]["rate"]
    assert (tmp_path / "summary.json").exists() and (tmp_path / "fault_isolation.png").exists()


def test_another_robot_a_repeated_joint_and_a_missing_covariance(real_case, tmp_path, capsys):
    """A UR5 description against the UR10 reference (same joint names, other nominal lengths) is refused; a joint
    named twice is tested once; without covariance.csv the check says its reference is taken as exact."""
    import shutil

    c, d = real_case
    if c is not UR10:
        pytest.skip("the input checks do not depend on the robot")
    capsys.readouterr()
    assert main(["check", "--reference", str(d / "reference"), "--data", str(d / "new.csv"), "--robot", "ur5",
                 "--out", str(tmp_path / "o")]) == 2
    assert "nominal geometry" in capsys.readouterr().err
    _, doc = _check(d, "new.csv", ["--joints", "elbow_joint,elbow_joint", "--test", "offset"], "out_twice")
    assert [t["parameter"] for t in doc["screen"]] == ["elbow_joint.offset"]
    ref = tmp_path / "ref_nocov"
    shutil.copytree(d / "reference", ref)
    (ref / "covariance.csv").unlink()
    capsys.readouterr()
    assert main(["check", "--reference", str(ref), "--data", str(d / "new.csv"), "--out", str(tmp_path / "o2")]) == 0
    assert "no covariance.csv" in capsys.readouterr().out
    doc = json.load(open(tmp_path / "o2" / "check.json"))
    assert doc["reference_covariance"] is False and doc["reference_covariance_note"]


def test_a_check_that_names_nothing_says_how_small_a_slip_it_could_have_seen(real_case, capsys):
    """TIAGo, 14 position rows, frames refitted: the 0.5 deg slip is not named, and the check says it could not have
    been (its detectable offset change for that joint is larger); holding the frames makes every one smaller."""
    c, d = real_case
    if c is not TIAGO:
        pytest.skip("the TIAGo rows are the ones too few to refit the frames and see 0.5 deg")
    capsys.readouterr()
    code, refit = _check(d, "moved.csv", (), "out_refit")
    assert code == 0 and refit["moved"] == []
    assert refit["detectable"][f"{c['joint']}.offset"] > np.radians(0.5)
    assert "these rows name with 95 % probability" in capsys.readouterr().out
    _, held = _check(d, "moved.csv", c["frames"], "out_held")
    offsets = [n for n in refit["detectable"] if n.endswith(".offset") and n in held["detectable"]]
    assert offsets and all(held["detectable"][n] < refit["detectable"][n] for n in offsets)


def test_a_xacro_reference_whose_expanded_urdf_is_gone_is_expanded_again(tmp_path, monkeypatch):
    """A reference calibrated from a xacro (its result.json names the URDF expanded into the cache): with that file
    gone (a cleared cache), the check expands the xacro again with the recorded arguments and package folders."""
    pytest.importorskip("xacro")
    from test_ros_export import _ur10_xacro

    monkeypatch.setenv("KINECAL_CACHE", str(tmp_path / "cache"))
    top, pkg = _ur10_xacro(tmp_path)
    df = pd.read_csv(UR10["data"])
    df.iloc[:15].to_csv(tmp_path / "ref.csv", index=False)
    df.iloc[15:].to_csv(tmp_path / "new.csv", index=False)
    assert main(["calibrate", "--robot", top, "--xacro-arg", "body:=ur10_body.xacro", "--package-dir",
                 f"ur10_cell={pkg}", "--data", str(tmp_path / "ref.csv"), "--base-frame", "universe",
                 "--tool-frame", "wrist_3_link", "--measure", "pose", "--out", str(tmp_path / "reference")]) == 0
    expanded = json.load(open(tmp_path / "reference" / "result.json"))["robot"]
    os.remove(expanded)
    assert main(["check", "--reference", str(tmp_path / "reference"), "--data", str(tmp_path / "new.csv"),
                 "--out", str(tmp_path / "out")]) == 0
    assert os.path.isfile(expanded)  # the same content: the same cache path
