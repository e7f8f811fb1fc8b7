"""The closed-chain calibration as a Python object (issue 14 item 6): calibrate_closed -> ClosedCalibration."""

import hashlib
import json
import os
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from kinecal.models.closed import Mechanism
from kinecal.solvers import solve as real_solve
from kinecal.solvers.methods import Ipopt
from kinecal.studies import closed_calibration as cc
from kinecal.studies import five_bar as fb
from kinecal.studies.calibration import kinecal_version
from kinecal.studies.cli import main as cli_main

ONE_ITERATION = Ipopt(ipopt_options={"ipopt.max_iter": 1})  # stops before convergence: a failed solve


def _mechanism_file(path, free_only=True):
    """The five-bar as a TOML file, its free flags on fb.FREE (identifiable) or on every parameter."""
    mech = fb.five_bar()
    free = set(mech.params.match(fb.FREE)) if free_only else set(mech.params.names)
    d = mech.to_dict()
    for p in d["param"]:
        p["free"] = p["name"] in free
    Mechanism.from_dict(d).to_toml(str(path))
    return str(path)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("closed_cal")
    rows = d / "rows.csv"
    pd.DataFrame(fb.TABLE, columns=["q0_deg", "q1_deg", "q5_deg", "P.x", "P.y", "P.z"]).to_csv(rows, index=False)
    return SimpleNamespace(dir=d, mech=_mechanism_file(d / "five_bar.toml"),
                           mech_all=_mechanism_file(d / "five_bar_all.toml", free_only=False), rows=str(rows))


@pytest.fixture(scope="module")
def lagrange(files):
    return cc.calibrate_closed(mechanism=files.mech, data=files.rows, enforce="lagrange")


@pytest.mark.parametrize("enforce", ["lagrange", "penalty:1e6", "eliminate"])
def test_object_estimates_equal_the_cli_result(files, tmp_path, enforce, capsys):
    out = tmp_path / "cli"
    assert cli_main(["calibrate", "--mechanism", files.mech, "--data", files.rows, "--enforce", enforce,
                     "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    cal = cc.calibrate_closed(mechanism=files.mech, data=files.rows, enforce=enforce)
    assert capsys.readouterr().out == ""  # nothing printed without a log
    est = pd.read_csv(out / "parameters.csv").set_index("name")["estimate"]
    mine = cal.parameters.set_index("name")["estimate"]
    assert list(est.index) == list(mine.index) == cal.mechanism.params.names
    np.testing.assert_allclose(mine.to_numpy(), est.to_numpy(), rtol=0, atol=1e-12)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["enforce"] == cal.answer.enforce == cal.options.enforce
    for k in ("rms_residual", "max_abs_residual", "objective"):
        assert abs(summary[k] - getattr(cal.answer, k)) <= 1e-12 * max(1.0, abs(summary[k]))
    assert summary["iterations"] == cal.metrics["iterations"] and summary["success"] is True
    # the CLI's text is the object's log
    lines = []
    cc.calibrate_closed(mechanism=files.mech, data=files.rows, enforce=enforce, log=lines.append)
    assert printed.splitlines() == lines


def test_save_round_trips(lagrange, tmp_path):
    cal = lagrange
    paths = cal.save(tmp_path / "out")
    assert [os.path.basename(p) for p in paths] == ["parameters.csv", "summary.json", "result.json"]
    assert sorted(os.listdir(tmp_path / "out")) == ["parameters.csv", "result.json", "summary.json"]  # no temp files
    # the two files `kinecal calibrate --mechanism` always wrote, columns and values unchanged
    table = pd.read_csv(tmp_path / "out" / "parameters.csv")
    assert list(table.columns) == ["name", "unit", "initial", "estimate"]
    pd.testing.assert_frame_equal(table, cal.parameters_table(), check_exact=True)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary == json.loads(json.dumps(cal.summary(), default=float)) and "passive" not in summary
    # result.json: strict JSON, the summary's keys with their values, and the additions
    text = (tmp_path / "out" / "result.json").read_text()
    result = json.loads(text, parse_constant=lambda c: pytest.fail(f"result.json holds {c}"))
    assert {k: result[k] for k in summary} == summary
    assert result["kinecal_version"] == kinecal_version() == result["provenance"]["kinecal_version"]
    prov = result["provenance"]
    assert set(prov) == {"kinecal_version", "command", "config", "date", "files", "options"}
    assert prov["files"]["data"] == {"path": cal.options.data,
                                     "sha256": hashlib.sha256(open(cal.options.data, "rb").read()).hexdigest()}
    assert prov["files"]["robot"]["sha256"] == hashlib.sha256(open(cal.options.mechanism, "rb").read()).hexdigest()
    assert prov["options"] == cal.options.to_dict() and prov["options"]["enforce"] == "lagrange"
    assert prov["date"].endswith("+00:00")
    assert result["n_observations"] == 45 and result["identifiability"] == {**cal.identifiability}
    back = pd.DataFrame(result["parameters"])
    pd.testing.assert_frame_equal(back[["name", "unit"]], cal.parameters[["name", "unit"]])
    np.testing.assert_array_equal(back["estimate"].to_numpy(float), cal.parameters["estimate"].to_numpy())
    np.testing.assert_array_equal(back["std"].to_numpy(float), cal.parameters["std"].to_numpy())  # NaN <-> null
    rows = pd.DataFrame(result["rows"])
    pd.testing.assert_frame_equal(rows, cal.rows, check_dtype=False, check_exact=True)


def test_failed_solve_raises_and_writes_no_result_json(files, tmp_path, monkeypatch, capsys):
    with pytest.raises(cc.ClosedSolveFailed, match="did not converge") as err:
        cc.calibrate_closed(mechanism=files.mech, data=files.rows, method=ONE_ITERATION)
    failed = err.value.calibration
    assert not failed.success and err.value.summary["success"] is False
    from kinecal.studies.calibration import SolveFailed

    assert isinstance(err.value, SolveFailed)  # what the CLI maps to exit status 3
    failed.save(tmp_path / "failed")  # the attempt is described, not claimed as a result
    assert sorted(os.listdir(tmp_path / "failed")) == ["parameters.csv", "summary.json"]
    # a failed rerun into the folder of a successful run leaves no result.json behind
    ok = cc.calibrate_closed(mechanism=files.mech, data=files.rows)
    ok.save(tmp_path / "rerun")
    assert os.path.exists(tmp_path / "rerun" / "result.json")
    failed.save(tmp_path / "rerun")
    assert sorted(os.listdir(tmp_path / "rerun")) == ["parameters.csv", "summary.json"]
    assert json.loads((tmp_path / "rerun" / "summary.json").read_text())["success"] is False
    # the wrapper the CLI calls: exit status 3, the same files, no result.json
    monkeypatch.setattr(cc, "solve", lambda problem, method=None: real_solve(problem, ONE_ITERATION))
    args = SimpleNamespace(mechanism=files.mech, data=files.rows, enforce="lagrange", free=None, fix=None,
                           out=str(tmp_path / "cli"))
    assert fb.run(args) == 3
    assert sorted(os.listdir(tmp_path / "cli")) == ["parameters.csv", "summary.json"]
    assert "Maximum_Iterations_Exceeded" in capsys.readouterr().out


def test_report_is_a_self_contained_page_with_the_parameters(lagrange, tmp_path):
    path = lagrange.report(tmp_path / "report.html")
    page = open(path).read()
    for name in lagrange.mechanism.params.names:
        assert f">{name}<" in page
    assert "Solve_Succeeded" in page and "data:image/png;base64," in page
    assert "<script" not in page and 'src="http' not in page and "<link" not in page
    assert f"{lagrange.metrics['n_rows']} rows" in page
    html = lagrange._repr_html_()
    assert html.startswith("<table") and "five_bar" in html and "lagrange" in html


def test_plot_returns_figures_without_saving(lagrange, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    figs = lagrange.plot()
    assert len(figs) == 2 and all(hasattr(f, "savefig") for f in figs)
    assert os.listdir(tmp_path) == []
    import matplotlib.pyplot as plt

    for f in figs:
        plt.close(f)


def test_identification_jacobian_is_the_eliminated_problems_and_gives_the_same_std(files, lagrange):
    """J_k = r_theta - r_a c_a^-1 c_theta equals CasADi's Jacobian of the Eliminate problem's residuals (the
    rootfinder differentiated by the implicit function theorem); the standard errors do not depend on the
    enforcement, and the free set of the file (fb.FREE) has full rank 13."""
    elim = cc.calibrate_closed(mechanism=files.mech, data=files.rows, enforce="eliminate")
    p, x = elim.problem, np.asarray(elim.solution.x)
    xs = ca.MX.sym("x", len(x))
    J_ref = np.asarray(ca.Function("J_ref", [xs], [ca.jacobian(ca.vec(p.residuals(xs, p.p)), xs)])(x))[:, p.free]
    J = cc.identification_jacobian(p, x, elim.answer.passive)
    np.testing.assert_allclose(J, J_ref, rtol=0, atol=1e-10 * np.abs(J_ref).max())
    assert lagrange.identifiability["rank"] == lagrange.identifiability["n_free"] == 13
    assert lagrange.identifiability["unidentifiable"] == []
    s_l, s_e = lagrange.parameters["std"].to_numpy(), elim.parameters["std"].to_numpy()
    free = lagrange.parameters["free"].to_numpy()
    assert np.all(np.isfinite(s_l[free])) and np.all(np.isnan(s_l[~free]))
    np.testing.assert_allclose(s_l[free], s_e[free], rtol=1e-8)


def test_unidentifiable_parameters_are_named_with_what_absorbs_them(files):
    cal = cc.calibrate_closed(mechanism=files.mech_all, data=files.rows, enforce="lagrange")
    ident = cal.identifiability
    assert ident["n_free"] == 19 and ident["rank"] < 19
    unid = {u["name"]: u for u in ident["unidentifiable"]}
    assert len(unid) == 19 - ident["rank"]
    assert all(u["reason"] in ("unobserved", "confounded") and u["handled"] is None for u in unid.values())
    assert "link3.length" in unid["link3.ty"]["confounded_with"]
    assert cal.parameters["std"].isna().all()  # not defined for a rank-deficient Jacobian
    flagged = cal.parameters.set_index("name")["identifiable"]
    assert not any(flagged[n] for n in unid) and flagged["link5.length"]


def test_in_memory_inputs_are_hashed_and_left_unchanged(files, lagrange):
    mech = Mechanism.from_toml(files.mech)
    table = pd.read_csv(files.rows)
    before = table.copy()
    cal = cc.calibrate_closed(mechanism=mech, data=table, enforce="lagrange", command=["kinecal", "calibrate"])
    pd.testing.assert_frame_equal(table, before)  # the _deg columns were converted on a copy
    assert cal.options.mechanism is None and cal.options.data is None
    assert cal.provenance["files"]["robot"]["path"] is None and cal.provenance["command"] == ["kinecal", "calibrate"]
    assert cal.provenance["files"]["robot"]["sha256"] == hashlib.sha256(mech.to_toml().encode()).hexdigest()
    np.testing.assert_allclose(cal.parameters["estimate"], lagrange.parameters["estimate"], rtol=0, atol=1e-12)
    # the rows table: the model minus the measurement is the residual, per component
    r = cal.rows
    for c in cal.mechanism.measurement_names:
        np.testing.assert_allclose(r[f"{c}_model"] - r[c], r[f"{c}_residual"], atol=1e-15)
    np.testing.assert_allclose(np.sqrt(np.mean(r[["P.x_residual", "P.y_residual", "P.z_residual"]] ** 2)),
                               cal.answer.rms_residual, rtol=1e-12)
    assert r["closure_violation"].max() == pytest.approx(cal.answer.closure_violation, abs=1e-18)
    assert list(r["branch"]) == list(cal.answer.branch) and not r["other_branch"].any()


def test_bad_inputs_name_the_culprit(files):
    with pytest.raises(ValueError, match="penalty weight 'x'"):
        cc.calibrate_closed(mechanism=files.mech, data=files.rows, enforce="penalty:x")
    with pytest.raises(ValueError, match="mechanism must be a TOML path or"):
        cc.calibrate_closed(mechanism=42, data=files.rows)
    with pytest.raises(ValueError, match="missing column 'P.z'"):
        cc.calibrate_closed(mechanism=files.mech, data=pd.read_csv(files.rows).drop(columns=["P.z"]))


def test_the_cli_refuses_options_a_closed_chain_does_not_use_and_reads_parquet(files, tmp_path, capsys):
    out = tmp_path / "o"
    code = cli_main(["calibrate", "--mechanism", files.mech, "--data", files.rows, "--cv", "5", "--export-urdf",
                     str(tmp_path / "x.urdf"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "not used with it: --cv, --export-urdf" in err and err.count("\n") == 1
    assert not out.exists() and not (tmp_path / "x.urdf").exists()
    pq = tmp_path / "rows.parquet"
    pd.read_csv(files.rows).to_parquet(pq, index=False)
    a = cc.calibrate_closed(mechanism=files.mech, data=str(pq))
    b = cc.calibrate_closed(mechanism=files.mech, data=files.rows)
    np.testing.assert_array_equal(a.solution.x, b.solution.x)
    (tmp_path / "bin.csv").write_bytes(b"\x00\x01\x02")
    with pytest.raises(cc.DataError, match="binary content"):
        cc.calibrate_closed(mechanism=files.mech, data=str(tmp_path / "bin.csv"))
