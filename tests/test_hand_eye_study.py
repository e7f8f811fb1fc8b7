"""The hand_eye study (studies/hand_eye.py): OpenCV's conventions, the UR10 comparison, robustness (quick).

References: OpenCV's solvers (an independent implementation) on noise-free data with a known truth; the refined
results from seven different starts (each OpenCV method) must reach one least-squares minimum, and so must kinecal's
own closed-form start; the study's fold loop against ``kinecal handeye --cv 5`` (checked inside the study)."""
import numpy as np
import pytest

from kinecal.studies import hand_eye as study


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    pytest.importorskip("cv2")  # the '.[handeye]' extra (make test installs it)
    return study.main(str(tmp_path_factory.mktemp("hand_eye")), quick=True)


def test_conventions_reproduced(quick):
    assert len(quick["conventions_max_error"]) == 7
    assert max(quick["conventions_max_error"].values()) < 1e-9


def test_ur10_table(quick):
    t = {r["method"]: r for r in quick["ur10_cv"]}
    assert all(r["n_rows"] == 23 for r in t.values())
    refined = [r for m, r in t.items() if m.endswith("+ LS")]
    assert len(refined) == 7
    # seven starts, one minimum of the unweighted problem
    assert np.ptp([r["pos_rms_mm"] for r in refined]) < 1e-6 and np.ptp([r["rot_rms_deg"] for r in refined]) < 1e-6
    # kinecal's noise-weighted fit has the lowest held-out position RMS of all (issue 20's claim)
    assert quick["ur10_claims"]["lowest_position"] == study.PATH
    assert t[study.PATH]["pos_rms_mm"] < min(r["pos_rms_mm"] for m, r in t.items() if m.startswith("OpenCV"))


def test_robust_losses_resist_flipped_detections(quick):
    r = {(x["method"], x["outlier_fraction"]): x for x in quick["robustness"]}
    for loss in ("cauchy", "trim:0.2"):
        # flipped detections ruin the plain fit's marker rotation; a robust loss stays near its clean error
        assert r[(f"kinecal {loss}", 0.10)]["Z_rot_deg"] < 0.2 * r[("kinecal l2", 0.10)]["Z_rot_deg"]
        assert r[(f"kinecal {loss}", 0.10)]["Z_rot_deg"] < 3 * r[(f"kinecal {loss}", 0.0)]["Z_rot_deg"]


def test_wrong_convention_fails_loudly(monkeypatch):
    cv2 = pytest.importorskip("cv2")
    real = study.opencv_frames

    def swapped(cv2_, method, F, Tm):  # the camera frame returned the wrong way round
        X, Z = real(cv2_, method, F, Tm)
        return np.linalg.inv(X), Z

    monkeypatch.setattr(study, "opencv_frames", swapped)
    with pytest.raises(RuntimeError, match="conventions are not reproduced"):
        study.check_conventions(cv2)


def test_without_opencv_the_study_says_so(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(study, "opencv", lambda: None)
    monkeypatch.setattr(study, "FRACTIONS", (0.0, 0.1))
    s = study.main(str(tmp_path), quick=True)
    assert "OpenCV not installed" in capsys.readouterr().out
    assert s["opencv"] is None and all(not r["method"].startswith("OpenCV") for r in s["ur10_cv"])


def test_robust_losses_within_20_percent_of_clean(quick):
    """Issue 20: kinecal's robust losses stay within 20 % of their clean errors of X and Z up to 10 % flipped
    detections. Met in the 200-draw study by Cauchy and trimming (README; Huber is not claimed: its marker rotation
    grows 1.5x at 10 %); the quick study's 4 draws agree within three Monte Carlo errors of each paired ratio."""
    for loss in ("cauchy", "trim:0.2"):
        c = quick["robust_claims"][f"kinecal {loss}"]
        assert c["failed_up_to_10pct"] == 0
        assert c["within_20pct_at_mc_error"], c["worst_up_to_10pct_over_clean"]
    assert not quick["robust_claims"]["kinecal l2"]["within_20pct_at_mc_error"]  # the plain fit is 2-300x off


def test_a_fit_that_did_not_succeed_counts_as_failed(monkeypatch):
    """success=False (and an exception) is a failed draw in the robustness table, never averaged in."""
    from kinecal.studies import hand_eye_job

    real = hand_eye_job._fit

    def flaky(chain, rows, setup, form, loss):
        out = real(chain, rows, setup, form, loss)
        if loss.kind == "huber":
            from dataclasses import replace
            return out[0], replace(out[1], success=False), out[2], out[3]
        if loss.kind == "cauchy":
            raise RuntimeError("no convergence")
        return out

    monkeypatch.setattr(hand_eye_job, "_fit", flaky)
    monkeypatch.setattr(study, "FRACTIONS", (0.0,))
    rob = study.robustness(None, 1)
    by = rob.set_index("method")
    assert np.isnan(by.loc["kinecal huber", "X_pos_mm"]) and by.loc["kinecal huber", "ok"] == "success=False"
    assert np.isnan(by.loc["kinecal cauchy", "X_pos_mm"]) and "no convergence" in by.loc["kinecal cauchy", "ok"]
    assert np.isfinite(by.loc["kinecal l2", "X_pos_mm"])


def test_weighting_pareto_and_simulation(quick):
    """The rotation criterion's evidence: the Pareto's k = 1 is the path (the same fits as kinecal handeye --cv 5, to
    rounding); weighting rotation more (k = 0.5) trades position for rotation on the UR10 (lower rotation, higher
    position RMS), as any weighting must on a Pareto front; the simulation ran every variant on every seed."""
    par = {r["rotation_level_scale"]: r for r in quick["ur10_weighting_pareto"]}
    assert abs(par[1.0]["pos_rms_mm"] - quick["path_cv"]["pos_rms_mm"]) < 1e-9
    assert abs(par[1.0]["rot_rms_deg"] - quick["path_cv"]["rot_rms_deg"]) < 1e-9
    assert par[0.5]["rot_rms_deg"] < par[1.0]["rot_rms_deg"] < par[2.0]["rot_rms_deg"]
    assert par[0.5]["pos_rms_mm"] > par[1.0]["pos_rms_mm"]
    sim = {r["method"]: r for r in quick["weighting_simulation"]}
    assert set(study.SIM_VARIANTS) <= set(sim) and all(r["seeds"] == 1 for r in sim.values())
    c = quick["ur10_claims"]
    assert c["rotation_within_0.02_deg_of_best"] == (c["path_rotation_over_best_deg"] <= 0.02)


def test_chain_levels_simulation_ran_both_weightings(quick):
    """The full-chain noise levels (hand_eye_job levels="chain") beside the path's on the UR10-like simulation with
    joint errors: both fitted on the seed, and the paired difference is the difference of the two rows."""
    sim = {r["method"]: r for r in quick["chain_levels_simulation"]}
    assert {study.SIM_VARIANTS[0], study.CHAIN_LEVELS} <= set(sim) and all(r["seeds"] == 1 for r in sim.values())
    gap = quick["chain_levels_minus_path"]
    for c in ("pos_rms_mm", "rot_rms_deg"):
        assert abs(gap[c][0] - (sim[study.CHAIN_LEVELS][c] - sim[study.SIM_VARIANTS[0]][c])) < 1e-12
    # the joint errors the frames cannot absorb: the held-out position error is above the path's without them
    plain = {r["method"]: r for r in quick["weighting_simulation"]}
    assert sim[study.SIM_VARIANTS[0]]["pos_rms_mm"] > plain[study.SIM_VARIANTS[0]]["pos_rms_mm"]
