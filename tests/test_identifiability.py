"""002 section 2.4: N = 4R + 2P + 6, complete models, redundant parameters, the joint-motion remark."""
import json

import numpy as np
import pytest

from kinecal.problems import simulate
from kinecal.studies import model_study as ms
from kinecal.studies.cli import main

CASES = [("arm3r", 3, 0), ("stanford", 5, 1), ("puma7", 6, 1), ("ur5", 6, 0)]


@pytest.mark.parametrize("robot,R,P", CASES)
@pytest.mark.parametrize("model", ["complete", "placement", "poe"])
def test_complete_models_have_rank_4R_2P_6(robot, R, P, model):
    chain = ms._chain(robot, None, None, model)
    Q = simulate.random_configurations(chain, 40, np.random.default_rng(0))
    pose, *_ = ms.identify(chain, "pose", Q)
    pos, *_ = ms.identify(chain, "position", Q)
    assert pose["rank"] == 4 * R + 2 * P + 6
    assert pos["rank"] == 4 * R + 2 * P + 3  # a point off the last axis: the 3 tool rotations are not seen


def test_dh_loses_one_per_parallel_pair_and_mdh_restores_it():
    Q = simulate.random_configurations(ms._chain("ur5", None, None, "dh"), 40, np.random.default_rng(0))
    dh, *_ = ms.identify(ms._chain("ur5", None, None, "dh"), "pose", Q)
    mdh, *_ = ms.identify(ms._chain("ur5", None, None, "mdh"), "pose", Q)
    assert dh["rank"] == 28 and mdh["rank"] == 30  # ur5 joints 2-3-4 are parallel: two pairs


def test_complete_model_reproduces_another_models_kinematics_an_incomplete_one_does_not():
    rb = ("ur5", None, None, "ur5")
    rms_complete, res = ms.fk_fit(rb, "complete", np.random.default_rng(1))
    rms_dh, _ = ms.fk_fit(rb, "dh", np.random.default_rng(1))
    assert res.success and rms_complete < 1e-10
    assert rms_dh > 1e-5  # DH cannot tilt one of two parallel axes


def test_rank_does_not_depend_on_the_pose_set_once_it_is_large_enough():
    chain = ms._chain("arm3r", None, None, "complete")
    ranks = {ms.identify(chain, "pose", simulate.random_configurations(chain, n, np.random.default_rng(s)))[0]["rank"]
             for n, s in [(3, 0), (5, 1), (12, 2), (40, 3)]}  # 3 poses x 6 components = 18 = N
    assert ranks == {18}


def test_a_joint_never_moved_loses_the_parameters_just_before_it():
    chain = ms._chain("ur5", None, None, "complete")
    Q = simulate.random_configurations(chain, 40, np.random.default_rng(0))
    full, ident_full, *_ = ms.identify(chain, "pose", Q)
    Q[:, 2] = 0.3
    frozen, ident, *_ = ms.identify(chain, "pose", Q, preference=("base.*", "tool*.*", "wrist_1_joint.*"))
    lost = set(ident.unidentifiable) - set(ident_full.unidentifiable)
    assert full["rank"] - frozen["rank"] == 4
    assert lost == {n for n in chain.params.names if n.startswith("elbow_joint.")}  # its whole block of 4


def test_identify_command_and_warnings_name_what_absorbs_a_redundant_parameter(capsys, tmp_path):
    assert main(["identify", "--robot", "ur5", "--model", "dh"]) == 0
    out = capsys.readouterr().out
    assert "rank = 28" in out and "expected 4R + 2P + 6 = 30" in out and "wrist_3_joint.d" in out
    assert "with tool.z" in out
    # the calibrate job's warning names them under --verbose (one short line without it, tests/test_terminal.py)
    assert main(["calibrate", "--poses", "20", "--holdout", "5", "--verbose", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "shoulder_pan_joint.z (with base.z)" in out


def test_model_study_quick(tmp_path):
    s = ms.main(str(tmp_path), quick=True)
    rows = json.load(open(tmp_path / "summary.json"))["rows"]
    assert all("rank" in r and "expected" in r for r in rows)
    assert s["all_complete_models_full_rank"]
    assert s["joint_motion"]["rank_moving"] - s["joint_motion"]["rank_fixed"] == 4
    assert (tmp_path / "spectra.png").exists()
