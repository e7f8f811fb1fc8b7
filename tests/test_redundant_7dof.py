"""002 section 2.2: the redundant 7-joint arm (prismatic joint 4) is calibrated exactly from noise-free poses."""
import json

from kinecal.studies import redundant_7dof


def test_redundant_7dof_quick(tmp_path):
    s = redundant_7dof.main(tmp_path, quick=True)
    assert (tmp_path / "summary.json").exists() and (tmp_path / "redundant_7dof.csv").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["expected_rank"] == 32
    assert s["param_error_norm"] < 1e-10
    assert s["expected_rank"] == 4 * 6 + 2 * 1 + 6
    # DH is one parameter short at each of the two pairs of parallel consecutive axes (joint2|joint3,
    # joint4|joint5); the complete models reach N = 4R + 2P + 6
    assert s["rank"] == s["per_model"][0]["expected_rank_model"] == s["expected_rank"] - 2
    for r in s["per_model"]:
        assert r["success"] and r["success_gn"]
        assert r["param_error_norm"] < 1e-10 and r["param_error_norm_gn"] < 1e-10
        assert r["holdout_max_pos_m"] < 1e-9
        assert r["rank"] == r["expected_rank_model"]
        if r["model"] != "dh":
            assert r["rank"] == r["expected_rank"]
    assert s["revolute_reading"]["expected_rank"] == 34
