"""The kinecal command: the default job, plugins, and every bad input as one line that names the culprit."""
import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from conftest import HERE, REAL
from kinecal.studies.cli import main

UR10 = [f"--robot={REAL}/ur10/ur10_robot.urdf", "--base-frame=universe", "--tool-frame=wrist_3_link"]


def run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_default_calibrate_writes_the_documented_result(tmp_path, capsys):
    code, out, err = run(["calibrate", "--out", str(tmp_path)], capsys)
    assert code == 0, err
    r = json.load(open(tmp_path / "result.json"))
    for k in ("problem", "robot", "model", "measure", "success", "status", "iterations", "build_s", "solve_s",
              "n_poses_train", "n_poses_holdout", "n_params", "n_params_free", "rank", "unidentifiable", "metrics",
              "parameters"):
        assert k in r
    assert r["robot"] == "ur5" and r["n_poses_train"] == 60 and r["n_poses_holdout"] == 30 and r["rank"] == 30
    assert set(r["metrics"]) >= {"nominal", "train", "holdout", "cv"}
    # noise 0.02 mm / 0.002 deg: calibrated held-out error near the noise, far below the nominal's
    assert r["metrics"]["holdout"]["pos_rms_mm"] < 0.1 < r["metrics"]["nominal"]["pos_rms_mm"]
    p = r["parameters"][0]
    assert set(p) == {"name", "unit", "nominal", "estimate", "std", "truth"}
    for f in ("parameters.csv", "residuals.csv", "residuals.png"):
        assert (tmp_path / f).exists()
    assert not (tmp_path / "residuals.pdf").exists()  # PNG only unless --pdf (test_pdf_on_request)
    assert "calibrated (held-out)" in out


def test_plugin_model_through_cli_and_python(tmp_path, capsys):
    plug = os.path.join(HERE, "plugin_model.py")
    code, out, err = run(["calibrate", "--plugin", plug, "--model", "test_offsets", "--poses", "30",
                          "--holdout", "10", "--out", str(tmp_path)], capsys)
    assert code == 0, err
    r = json.load(open(tmp_path / "result.json"))
    assert r["model"] == "test_offsets" and any(p["name"].endswith(".offset") for p in r["parameters"])
    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import solve

    chain = load_robot("ur5", model="test_offsets")
    rng = np.random.default_rng(3)
    truth = chain.params.vector({"wrist_2_joint.offset": 0.01, "shoulder_pan_joint.dz": 0.002})
    rows = simulate.measure(chain, simulate.random_configurations(chain, 20, rng), truth, "pose")
    spec = open_chain_ls(chain, rows, OpenChainOptions(fix="base.*,tool.*"))
    res = solve(spec)
    assert res.success
    Qh = simulate.random_configurations(chain, 10, rng)
    assert np.abs(chain.fk_many(Qh, res.x) - chain.fk_many(Qh, truth)).max() < 1e-9


def test_problems_lists_registry(capsys):
    code, out, _ = run(["problems"], capsys)
    assert code == 0 and "open_chain_ls" in out and "poe" in out and "mdh" in out


def _ur10_frame():
    return pd.read_csv(f"{REAL}/ur10/ur10_handeye_23.csv")


@pytest.mark.parametrize("mutate,needle", [
    (lambda d: d.drop(columns=["elbow_joint"]), "missing joint column(s) elbow_joint"),
    (lambda d: d.assign(x1=d["x1"].where(d.index != 3)), "column 'x1' has NaN"),
    (lambda d: d.assign(y1=d["y1"].astype(object).where(d.index != 2, "abc")), "column 'y1' is not numeric (row 3"),
    (lambda d: d.assign(z1=np.where(d.index == 5, np.inf, d["z1"])), "column 'z1' has NaN, missing or infinite"),
    (lambda d: d.drop(columns=["phiz1"]), "missing measurement column(s) phiz1"),
    (lambda d: d.iloc[:3], "3 rows give 18 measured components"),
])
def test_bad_data_is_one_line_naming_the_culprit(tmp_path, capsys, mutate, needle):
    path = tmp_path / "bad.csv"
    mutate(_ur10_frame()).to_csv(path, index=False)
    out_dir = tmp_path / "out"
    code, out, err = run(["calibrate", *UR10, "--data", str(path), "--prior", "none", "--out", str(out_dir)], capsys)
    assert code == 2
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (out_dir / "result.json").exists()


@pytest.mark.parametrize("args,needle", [
    (["--robot", "nosuchbot"], "unknown robot 'nosuchbot'"),
    (["--tool-frame", "hand"], "unknown tool frame 'hand'"),
    (["--model", "cpc"], "unknown model structure 'cpc'; registered:"),
    (["--fix", "elbow.*"], "'elbow.*' matches no parameter"),
    (["--measure", "x,q"], "unknown measured component(s) q"),
    (["--markers", "a"], "--markers must be a comma list"),
    (["--data", "nofile.csv"], "data file not found: nofile.csv"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, capsys, args, needle):
    code, out, err = run(["calibrate", *args, "--out", str(tmp_path)], capsys)
    assert code == 2 and needle in err and "Traceback" not in err


def test_joint_outside_limits_is_a_warning_when_small_and_an_error_when_large(tmp_path, capsys):
    d = _ur10_frame()
    d.loc[0, "elbow_joint"] = np.pi + 0.1  # 1.6 % of the range past the limit: the data may still be right
    d.to_csv(tmp_path / "w.csv", index=False)
    args = ["calibrate", *UR10, "--data", str(tmp_path / "w.csv"), "--prior", "none", "--out", str(tmp_path / "o")]
    code, out, err = run(args, capsys)
    assert code == 0 and "joint 'elbow_joint' outside its limits" in out
    d.loc[0, "elbow_joint"] = 9.0  # 93 % of the range past it: not a reading of this joint
    d.to_csv(tmp_path / "w.csv", index=False)
    code, out, err = run(args, capsys)
    assert code == 2 and "elbow_joint" in err and "--no-plausibility" in err and err.count("\n") == 1


def test_console_script_and_module_entry_points(tmp_path):
    r = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "calibrate", "--robot", "nosuchbot"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "unknown robot" in r.stderr and "Traceback" not in r.stderr


def test_dh_table_csv_robot(tmp_path, capsys):
    from kinecal.models.robots import STANFORD_DH

    pd.DataFrame(STANFORD_DH, columns=["joint", "type", "theta_deg", "d", "a", "alpha_deg"]).to_csv(
        tmp_path / "stanford.csv", index=False)
    code, out, err = run(["calibrate", "--robot", str(tmp_path / "stanford.csv"), "--model", "mdh", "--noise-mm", "0",
                          "--noise-deg", "0", "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
    r = json.load(open(tmp_path / "o" / "result.json"))
    assert r["rank"] == 4 * 5 + 2 * 1 + 6 and r["metrics"]["holdout"]["pos_rms_mm"] < 1e-6
    bad = pd.DataFrame(STANFORD_DH, columns=["joint", "type", "theta_deg", "d", "a", "alpha_deg"])
    bad.loc[2, "type"] = "X"
    bad.to_csv(tmp_path / "bad.csv", index=False)
    code, out, err = run(["calibrate", "--robot", str(tmp_path / "bad.csv")], capsys)
    assert code == 2 and "row 3 (joint3): type must be R or P" in err


def test_a_failed_solve_is_reported_not_dressed_up(rng):
    from kinecal.models import load_robot
    from kinecal.problems import OpenChainOptions, open_chain_ls, simulate
    from kinecal.solvers import IpoptGaussNewton, SolveError, solve

    chain = load_robot("ur5")
    truth = simulate.perturbed_parameters(chain, 0.05, 0.2, rng)
    rows = simulate.measure(chain, simulate.random_configurations(chain, 30, rng), truth, "pose")
    spec = open_chain_ls(chain, rows, OpenChainOptions())
    res = solve(spec, IpoptGaussNewton(ipopt_options={"ipopt.max_iter": 1}))
    assert not res.success and "Maximum_Iterations" in res.status
    with pytest.raises(SolveError, match="did not converge"):
        res.raise_on_failure()
