"""The calibration as a Python object: the README's notebook example runs, the object and the CLI agree, the
options are declared once (flags, config file, keyword arguments), provenance and structured facts are fields."""
import json
import os
import re

import numpy as np
import pandas as pd
import pytest

from conftest import HERE, REAL

ROOT = os.path.dirname(HERE)
UR10 = dict(robot=f"{REAL}/ur10/ur10_robot.urdf", data=f"{REAL}/ur10/ur10_handeye_23.csv", base_frame="universe",
            tool_frame="wrist_3_link", measure="pose")


def _readme_example():
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    m = re.search(r"<!-- readme-example: calibration -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README lost its calibration example"
    return m.group(1)


def test_the_readme_notebook_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(_readme_example(), "README.md", "exec"), ns)
    cal, mdh, paired = ns["cal"], ns["mdh"], ns["paired"]
    assert (tmp_path / "ur10_cv_rows.png").stat().st_size > 1000
    assert (tmp_path / "ur10_calibrated.urdf").exists()
    for f in ("result.json", "parameters.csv", "covariance.csv", "residuals.csv", "residuals_cv.csv",
              "residuals.png"):
        assert (tmp_path / "kinecal-out" / "ur10" / f).exists(), f
    # the pooled per-row held-out errors are the cross-validated metrics
    for c, key in ((cal, "pos_rms_mm"), (mdh, "pos_rms_mm")):
        assert np.sqrt(np.mean(c.cv_rows.pos_mm_calibrated ** 2)) == pytest.approx(
            c.metrics["cv"]["calibrated"][key], rel=1e-12)
        assert np.sqrt(np.mean(c.cv_rows.rot_deg_calibrated ** 2)) == pytest.approx(
            c.metrics["cv"]["calibrated"]["rot_rms_deg"], rel=1e-12)
    assert len(paired) == 23 and set(cal.cv_rows.fold) == set(range(5))
    assert (cal.cv_rows.fold == cal.cv_rows.row % 5).all()  # row i in fold i mod 5
    assert "<table" in cal._repr_html_() and "cv calibrated" in cal._repr_html_()


def test_the_object_equals_the_command_line_and_saves_what_the_cli_writes(tmp_path, capsys):
    from kinecal.studies import Calibration, calibrate
    from kinecal.studies.cli import main

    cal = calibrate(poses=30, holdout=10, seed=3)
    assert isinstance(cal, Calibration)
    assert capsys.readouterr().out == ""  # nothing printed unless asked
    code = main(["calibrate", "--poses", "30", "--holdout", "10", "--seed", "3", "--out", str(tmp_path / "cli")])
    assert code == 0
    cli = json.load(open(tmp_path / "cli" / "result.json"))
    cal.save(str(tmp_path / "py"))
    py = json.load(open(tmp_path / "py" / "result.json"))
    assert cli["metrics"] == py["metrics"] and cli["parameters"] == py["parameters"]
    for f in ("parameters.csv", "residuals.csv", "covariance.csv"):
        assert open(tmp_path / "cli" / f).read() == open(tmp_path / "py" / f).read(), f
    est = dict(zip(cal.parameters.name, cal.parameters.estimate))
    assert all(est[n] == pytest.approx(cal.solution.value(n), abs=0) for n in cal.solution.free_names)
    # parameters: truth for simulated data, identifiable flags, what absorbs an unidentifiable parameter
    p = cal.parameters
    unid = p[~p.identifiable & p.name.isin(cal.solution.unidentifiable)]
    assert len(unid) == 18 and all(len(c) > 0 for c in unid.confounded_with)
    assert np.abs(p[p.identifiable].estimate - p[p.identifiable].truth).max() < 5e-3
    # provenance
    assert cli["kinecal_version"] == cli["provenance"]["kinecal_version"] != "unknown"
    assert cli["provenance"]["command"][:2] == ["kinecal", "calibrate"]
    assert re.match(r"\d{4}-\d\d-\d\dT", cli["provenance"]["date"])
    # structured facts
    ident = cli["identifiability"]
    assert ident["rank"] == cli["rank"] and {u["name"] for u in ident["unidentifiable"]} == set(cli["unidentifiable"])
    assert all(u["handled"] == "fixed" for u in ident["unidentifiable"])
    assert cli["n_observations"] == 30 * 6


def test_measured_data_provenance_and_structured_robust_weights(tmp_path):
    from kinecal.studies import calibrate

    cal = calibrate(**UR10, prior="none")
    cal.save(str(tmp_path))
    r = json.load(open(tmp_path / "result.json"))
    import hashlib

    assert r["provenance"]["files"]["data"]["sha256"] == hashlib.sha256(open(UR10["data"], "rb").read()).hexdigest()
    assert r["provenance"]["files"]["robot"]["sha256"] == hashlib.sha256(open(UR10["robot"], "rb").read()).hexdigest()
    w = {d["row"]: d["weight"] for d in r["robust"]["row_weights"]}
    assert r["robust"]["loss"] == r["loss"] == "cauchy" and len(w) == 23
    assert [o["row"] for o in r["outliers"]] == sorted(k for k, v in w.items() if v < 0.5)
    train = cal.rows[cal.rows["set"] == "train"]
    assert np.allclose(train.robust_weight, [w[int(k)] for k in train.row])


def test_a_config_file_gives_the_same_result_as_the_same_flags(tmp_path):
    from kinecal.studies.cli import main

    os.symlink(UR10["data"], tmp_path / "ur10.csv")  # a relative path in the file: read from the file's folder
    (tmp_path / "ur10.toml").write_text(
        f'robot = "{UR10["robot"]}"\ndata = "ur10.csv"\nbase_frame = "universe"\ntool-frame = "wrist_3_link"\n'
        'measure = "pose"\ncv = 3\nprior = "none"\nloss = "l2"\n')
    assert main(["calibrate", "--config", str(tmp_path / "ur10.toml"), "--out", str(tmp_path / "cfg")]) == 0
    assert main(["calibrate", "--robot", UR10["robot"], "--data", UR10["data"], "--base-frame", "universe",
                 "--tool-frame", "wrist_3_link", "--measure", "pose", "--cv", "3", "--prior", "none", "--loss", "l2",
                 "--out", str(tmp_path / "flags")]) == 0
    a = json.load(open(tmp_path / "cfg" / "result.json"))
    b = json.load(open(tmp_path / "flags" / "result.json"))
    for k in ("metrics", "parameters", "rank", "cv_rows", "unidentifiable", "loss", "prior"):
        assert a[k] == b[k], k
    assert a["provenance"]["config"]["path"].endswith("ur10.toml")
    # a flag overrides the file
    assert main(["calibrate", "--config", str(tmp_path / "ur10.toml"), "--cv", "0", "--out", str(tmp_path / "o")]) == 0
    assert json.load(open(tmp_path / "o" / "result.json"))["metrics"]["cv"] is None


@pytest.mark.parametrize("toml,msg", [('robbot = "ur5"\n', "unknown option 'robbot'"),
                                      ("poses = \"many\"\n", "--poses: expected int"),
                                      ("prior = \"sometimes\"\n", "'sometimes' is not one of default, auto, none"),
                                      ("cv = [\n", "not valid TOML")])
def test_bad_config_files_are_one_line_errors(tmp_path, capsys, toml, msg):
    from kinecal.studies.cli import main

    (tmp_path / "bad.toml").write_text(toml)
    assert main(["calibrate", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1
    assert not (tmp_path / "o" / "result.json").exists()


def test_unknown_keyword_and_version():
    import subprocess
    import sys

    from kinecal.studies import calibrate
    from kinecal.studies.calibration import OptionError

    with pytest.raises(OptionError, match="unknown option 'tool_fram'"):
        calibrate(tool_fram="tool0")
    out = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "--version"], capture_output=True, text=True)
    from importlib.metadata import version

    assert out.stdout.strip() == f"kinecal {version('kinecal')}"


def test_every_option_is_declared_once():
    """The flags of `kinecal calibrate` are the CalibrateOptions fields (plus --config), with their help."""
    from dataclasses import fields

    from kinecal.studies.calibration import CalibrateOptions
    from kinecal.studies.cli import _parser

    sub = next(a for a in _parser()._actions if a.dest == "cmd").choices["calibrate"]
    flags = {a.dest for a in sub._actions if a.dest not in ("help", "config")}
    assert flags == {f.name for f in fields(CalibrateOptions)}
    assert all(a.help for a in sub._actions)


def _short_chain_csv(tmp_path):
    """Simulated position data of a chain of one prismatic joint (TIAGo's torso lift) written as a measured table."""
    from kinecal.models import load_robot
    from kinecal.problems import simulate

    urdf = f"{REAL}/tiago/tiago_48_schunk.urdf"
    chain = load_robot(urdf, "universe", "torso_lift_link", "placement")
    rng = np.random.default_rng(0)
    Q = simulate.random_configurations(chain, 20, rng)
    truth = simulate.perturbed_parameters(chain, 1e-3, np.radians(0.1), rng)
    truth[chain.params.index("tool.x")] += 0.05
    rows = simulate.measure(chain, Q, truth, "position", 1e-4, 0, rng)
    path = tmp_path / "short.csv"
    pd.DataFrame({"torso_lift_joint": Q[:, 0], "x": rows.y[:, 0], "y": rows.y[:, 1], "z": rows.y[:, 2]}).to_csv(
        path, index=False)
    return urdf, path


def test_the_default_never_refuses_what_plain_least_squares_solves(tmp_path, capsys):
    """One prismatic joint between base and marker: frame parameters that neither the data nor the prior
    determine are fixed (one line says which), as --prior none does; the two fits agree."""
    from kinecal.studies.cli import main

    urdf, csv = _short_chain_csv(tmp_path)
    args = ["calibrate", "--robot", urdf, "--base-frame", "universe", "--tool-frame", "torso_lift_link",
            "--measure", "position", "--data", str(csv)]
    assert main(args + ["--out", str(tmp_path / "auto")]) == 0
    out = capsys.readouterr().out
    assert main(args + ["--prior", "none", "--out", str(tmp_path / "none")]) == 0
    a = json.load(open(tmp_path / "auto" / "result.json"))
    b = json.load(open(tmp_path / "none" / "result.json"))
    fixed = {u["name"] for u in a["identifiability"]["unidentifiable"] if u["handled"] == "fixed"}
    assert {"base.rz", "tool.x", "tool.y", "tool.z"} <= fixed
    # one short line says how many and where the list is; --verbose names them
    assert f"warning: {len(fixed)} unidentifiable parameters fixed" in out and "--verbose, result.json" in out
    capsys.readouterr()
    assert main(args + ["--verbose", "--out", str(tmp_path / "verbose")]) == 0
    # (the nested choice may return the frames-only model: then its fit's notice says it)
    assert "not identifiable from these data, fixed at their initial values: base.rz" in capsys.readouterr().out
    assert a["metrics"]["train"]["pos_rms_mm"] == pytest.approx(b["metrics"]["train"]["pos_rms_mm"], rel=1e-3)


def test_too_few_rows_for_the_nested_prior_choice_is_a_one_line_error(tmp_path, capsys):
    from kinecal.studies.cli import main

    df = pd.read_csv(UR10["data"]).iloc[:3]
    df.to_csv(tmp_path / "three.csv", index=False)
    args = ["calibrate", "--robot", UR10["robot"], "--base-frame", "universe", "--tool-frame", "wrist_3_link",
            "--data", str(tmp_path / "three.csv"), "--out", str(tmp_path / "o")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "at least 5 rows are needed" in err and "--prior-mm" in err and err.count("\n") == 1
    assert not (tmp_path / "o" / "result.json").exists()
    # a stated width needs no nested choice
    assert main(args + ["--prior-mm", "1", "--prior-deg", "0.06"]) == 0


def test_result_json_is_strict_json_and_save_never_leaves_a_stale_result(tmp_path, monkeypatch):
    """Position data with CV: cv_rows' rotation entries are null, not NaN; a failed calibration saved into the
    folder of a successful one leaves no result.json and nothing of the old run's cross-validation."""
    from kinecal.solvers import IpoptGaussNewton
    from kinecal.studies import calibrate
    from kinecal.studies.calibration import Calibrator, SolveFailed

    tiago = dict(robot=f"{REAL}/tiago/tiago_48_schunk.urdf", data=f"{REAL}/tiago/tiago_qualisys_34.csv",
                 base_frame="universe", tool_frame="wrist_ft_tool_link", measure="position", prior="none", loss="l2")
    calibrate(**tiago, cv=3).save(str(tmp_path))
    text = (tmp_path / "result.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in result.json"))
    assert all(r["rot_deg_calibrated"] is None for r in json.loads(text)["cv_rows"])
    # Ipopt stopped after one iteration: the calibrated solve cannot converge
    monkeypatch.setattr(Calibrator, "method", lambda self, backend=None, **o: IpoptGaussNewton(
        ipopt_options={"ipopt.max_iter": 1}, **o))
    with pytest.raises(SolveFailed) as e:
        calibrate(**tiago)
    e.value.calibration.save(str(tmp_path))
    assert not (tmp_path / "result.json").exists() and not (tmp_path / "residuals_cv.csv").exists()


def test_an_infinite_count_in_a_config_is_a_one_line_error(tmp_path, capsys):
    from kinecal.studies.cli import main

    (tmp_path / "c.toml").write_text("poses = inf\n")
    assert main(["calibrate", "--config", str(tmp_path / "c.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--poses: expected int" in err and err.count("\n") == 1
