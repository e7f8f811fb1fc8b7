"""No traceback from any command on any input (issue 15, item 3).

Every subcommand of ``kinecal`` is driven with malformed inputs: missing files, text where a number belongs, empty
and binary files, unknown names (robot, frame, joint, model, problem, study, parameter globs), a URDF that is not
XML, a URDF whose frames share a name, result directories written by another version or edited by hand, plugins
that do not import, bad TOML configs. Each must end with a non-zero exit, exactly one line on stderr that starts
with "kinecal: error:" (argparse's own usage errors, exit 2, keep their 'usage:' + 'error:' lines), no Python
traceback, and no file written (nothing that could be taken for a result: no result.json, report.html, exported
URDF or table).
"""
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import REAL
from kinecal.studies.cli import main

UR10_URDF = os.path.join(REAL, "ur10", "ur10_robot.urdf")
UR10_CSV = os.path.join(REAL, "ur10", "ur10_handeye_23.csv")
UR10 = ["--robot", UR10_URDF, "--base-frame", "universe", "--tool-frame", "wrist_3_link"]
UR10_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
               "wrist_3_joint"]

USAGE_ERROR = re.compile(r"^kinecal( [a-z]+)?: error: ")


# ------------------------------------------------------------------------------------------------ input files
def _write(path, content):
    mode = "wb" if isinstance(content, bytes) else "w"
    with open(path, mode) as f:
        f.write(content)
    return str(path)


def _result_dir(root, name, edit=None, drop=()):
    """A copy of the good result directory, its result.json edited by `edit(dict) -> dict or str`, files dropped."""
    d = root / name
    shutil.copytree(root / "good_result", d)
    if edit is not None:
        r = json.load(open(d / "result.json"))
        r = edit(r)
        _write(d / "result.json", r if isinstance(r, (str, bytes)) else json.dumps(r))
    for f in drop:
        os.remove(d / f)
    return str(d)


def _without(*keys):
    def edit(r):
        for k in keys:
            r.pop(k, None)
        return r
    return edit


def _setting(key, value):
    def edit(r):
        r[key] = value
        return r
    return edit


@pytest.fixture(scope="module")
def f(tmp_path_factory):
    """Every malformed input, written once (read only by the cases; each case runs in its own folder)."""
    root = tmp_path_factory.mktemp("inputs")
    binary = bytes(range(256)) * 8
    F = {"root": root, "missing": str(root / "no_such_file.csv"), "missing_dir": str(root / "no_such_dir")}
    F["empty_csv"] = _write(root / "empty.csv", "")
    F["header_only_csv"] = _write(root / "header_only.csv", ",".join(["x", "y", "z"] + UR10_JOINTS) + "\n")
    F["binary_csv"] = _write(root / "binary.csv", binary)
    F["latin1_csv"] = _write(root / "latin1.csv", "x,y,z\n".encode() + "1,2,\xe9\n".encode("latin-1"))
    F["binary_parquet"] = _write(root / "binary.parquet", binary)
    F["text_parquet"] = _write(root / "text.parquet", "x,y,z\n1,2,3\n")
    lines = open(UR10_CSV).read().splitlines()
    F["text_numbers_csv"] = _write(root / "text_numbers.csv",
                                   "\n".join([lines[0], lines[1].replace(lines[1].split(",")[7], "abc", 1)]
                                             + lines[2:]) + "\n")
    F["no_joints_csv"] = _write(root / "no_joints.csv", "a,b,c\n1,2,3\n4,5,6\n")
    F["dir_as_file"] = str(root)
    # targets for compensate: joint columns, one row of text, an empty file, a binary one
    F["targets"] = _write(root / "targets.csv", ",".join(UR10_JOINTS) + "\n" + "0.1,-1.2,1.0,-1.3,-1.5,0.2\n")
    F["targets_text"] = _write(root / "targets_text.csv", ",".join(UR10_JOINTS) + "\n" + "0.1,abc,1.0,-1.3,-1.5,0.2\n")
    F["targets_nan"] = _write(root / "targets_nan.csv", ",".join(UR10_JOINTS) + "\n" + "0.1,,1.0,-1.3,-1.5,0.2\n")
    F["targets_wrong"] = _write(root / "targets_wrong.csv", "a,b\n1,2\n")
    # URDFs: not XML, empty, binary, XML that is not a robot, frames sharing a name
    F["notxml_urdf"] = _write(root / "notxml.urdf", "this is not XML at all\n")
    F["empty_urdf"] = _write(root / "empty.urdf", "")
    F["binary_urdf"] = _write(root / "binary.urdf", binary)
    F["xml_urdf"] = _write(root / "xml.urdf", "<?xml version='1.0'?><html><body/></html>\n")
    F["broken_urdf"] = _write(root / "broken.urdf", open(UR10_URDF).read()[:5000])
    urdf = open(UR10_URDF).read()
    # a fixed joint named as its child link (same placement) and a fixed joint named as a link elsewhere
    assert 'joint name="flange-tool0"' in urdf and 'joint name="wall_joint"' in urdf
    F["dup_same_urdf"] = _write(root / "dup_same.urdf", urdf.replace('joint name="flange-tool0"', 'joint name="tool0"'))
    F["dup_diff_urdf"] = _write(root / "dup_diff.urdf", urdf.replace('joint name="wall_joint"', 'joint name="tool0"'))
    # plugins
    F["plugin_syntax"] = _write(root / "plugin_syntax.py", "def broken(:\n    pass\n")
    F["plugin_raises"] = _write(root / "plugin_raises.py", "raise RuntimeError('the plugin is not ready')\n")
    F["plugin_import"] = _write(root / "plugin_import.py", "import kinecal_no_such_module\n")
    F["plugin_exit"] = _write(root / "plugin_exit.py", "import sys\nsys.exit(0)\n")
    F["plugin_binary"] = _write(root / "plugin_binary.py", binary)
    F["plugin_dup"] = _write(root / "plugin_dup.py", "from kinecal.models import Structure, register_model\n\n\n"
                                                     "@register_model('dh')\nclass Mine(Structure):\n    pass\n")
    F["plugin_txt"] = _write(root / "plugin.txt", "print('hello')\n")
    # configs
    F["toml_syntax"] = _write(root / "syntax.toml", "robot = 'ur5\nposes = \n")
    F["toml_unknown"] = _write(root / "unknown.toml", "robto = 'ur5'\n")
    F["toml_type"] = _write(root / "type.toml", "poses = 'many'\n")
    F["toml_list"] = _write(root / "list.toml", "robot = ['ur5', 'ur10']\n")
    F["toml_table"] = _write(root / "table.toml", "calibrate = 3\n")
    F["toml_nested"] = _write(root / "nested.toml", "[calibrate]\nrobot = {name = 'ur5'}\n")
    F["toml_binary"] = _write(root / "binary.toml", binary)
    F["toml_missing_data"] = _write(root / "missing_data.toml", "data = 'nothing_here.csv'\n")
    F["mechanism_bad"] = _write(root / "mechanism.toml", "[[links]\nname = 1\n")
    F["mechanism_binary"] = _write(root / "mechanism_binary.toml", binary)
    # result directories: one good, then hand-edited / other-version copies
    good = root / "good_result"
    assert main(["calibrate", "--poses", "12", "--holdout", "4", "--seed", "3", "--out", str(good)]) == 0
    F["result_bad_json"] = _result_dir(root, "r_bad_json", lambda r: "{not json")
    F["result_empty_json"] = _result_dir(root, "r_empty_json", lambda r: "")
    F["result_binary_json"] = _result_dir(root, "r_binary_json", lambda r: binary)
    F["result_list_json"] = _result_dir(root, "r_list_json", lambda r: "[1, 2]")
    F["result_no_metrics"] = _result_dir(root, "r_no_metrics", _without("metrics"))
    F["result_no_robot"] = _result_dir(root, "r_no_robot", _without("robot", "model"))
    F["result_no_params"] = _result_dir(root, "r_no_params", _without("parameters"))
    F["result_params_text"] = _result_dir(root, "r_params_text", _setting("parameters", "all of them"))
    F["result_param_keys"] = _result_dir(root, "r_param_keys", _setting("parameters", [{"name": "a"}]))
    F["result_estimate_text"] = _result_dir(
        root, "r_estimate_text", lambda r: {**r, "parameters": [{**p, "estimate": "big"} for p in r["parameters"]]})
    F["result_unknown_robot"] = _result_dir(root, "r_unknown_robot", _setting("robot", "no_such_robot_xyz"))
    F["result_unknown_model"] = _result_dir(root, "r_unknown_model", _setting("model", "no_such_model"))
    F["result_unknown_frame"] = _result_dir(root, "r_unknown_frame", _setting("tool_frame", "no_such_frame"))
    F["result_robot_number"] = _result_dir(root, "r_robot_number", _setting("robot", 5))
    F["result_metrics_text"] = _result_dir(root, "r_metrics_text", _setting("metrics", "good"))
    F["result_metrics_part"] = _result_dir(root, "r_metrics_part", _setting("metrics", {"train": {}}))
    F["result_measure"] = _result_dir(root, "r_measure", _setting("measure", 7))
    F["result_ntrain"] = _result_dir(root, "r_ntrain", _setting("n_poses_train", "sixty"))
    F["result_prov"] = _result_dir(root, "r_prov", _setting("provenance", "yesterday"))
    F["result_ident"] = _result_dir(root, "r_ident", _setting("identifiability", {"rank": "full"}))
    F["result_old"] = _result_dir(root, "r_old", _without("kinecal_version", "provenance", "identifiability",
                                                          "n_observations", "robust", "cv_rows", "prior"))
    F["result_no_residuals"] = _result_dir(root, "r_no_residuals", drop=["residuals.csv"])
    F["result_no_parameters_csv"] = _result_dir(root, "r_no_parameters_csv", drop=["parameters.csv"])
    d = _result_dir(root, "r_residuals_cols")
    _write(os.path.join(d, "residuals.csv"), "set,row\ntrain,0\n")
    F["result_residuals_cols"] = d
    d = _result_dir(root, "r_residuals_text")
    text = open(os.path.join(d, "residuals.csv")).read().splitlines()
    cols = text[0].split(",")
    cells = text[1].split(",")
    cells[cols.index("pos_mm_calibrated")] = "lots"
    _write(os.path.join(d, "residuals.csv"), "\n".join([text[0], ",".join(cells)] + text[2:]) + "\n")
    F["result_residuals_text"] = d
    d = _result_dir(root, "r_residuals_binary")
    _write(os.path.join(d, "residuals.csv"), binary)
    F["result_residuals_binary"] = d
    d = _result_dir(root, "r_residuals_empty")
    _write(os.path.join(d, "residuals.csv"), "")
    F["result_residuals_empty"] = d
    d = _result_dir(root, "r_cov_bad")
    _write(os.path.join(d, "covariance.csv"), "a,b\n1,2\n")
    F["result_cov_bad"] = d
    d = _result_dir(root, "r_cov_binary")
    _write(os.path.join(d, "covariance.csv"), binary)
    F["result_cov_binary"] = d
    F["result_good"] = str(good)
    # a UR10 result (for compensate with UR10 targets)
    ur10 = root / "ur10_result"
    assert main(["calibrate", *UR10, "--data", UR10_CSV, "--prior", "none", "--loss", "l2", "--out", str(ur10)]) == 0
    F["ur10_result"] = str(ur10)
    r = json.load(open(ur10 / "result.json"))
    r["parameters"] = r["parameters"][:3]
    d = root / "ur10_few_params"
    shutil.copytree(ur10, d)
    _write(d / "result.json", json.dumps(r))
    F["ur10_few_params"] = str(d)
    F["file_as_out"] = _write(root / "a_file", "not a folder\n")
    return F


# ------------------------------------------------------------------------------------------------ cases
def R(*a):
    """An argv."""
    return list(a)


def _on_result_dir(cmd, name):
    """argv of `report` or `compensate --model` on the result directory f[name]."""
    if cmd == "report":
        return lambda f: R("report", f[name], "--out", "report.html")
    return lambda f: R("compensate", "--model", f[name], "--targets", f["targets"], "--out", "comp.csv")


# (case id, argv from the inputs f); every command's outputs go to the case's own folder (relative paths)
CASES = [
    # kinecal itself
    ("kinecal-no-args", lambda f: R()),
    ("kinecal-unknown-command", lambda f: R("frobnicate")),
    ("kinecal-unknown-flag", lambda f: R("--frobnicate")),
    # calibrate: files
    ("calibrate-data-missing", lambda f: R("calibrate", *UR10, "--data", f["missing"], "--out", "out")),
    ("calibrate-data-empty", lambda f: R("calibrate", *UR10, "--data", f["empty_csv"], "--out", "out")),
    ("calibrate-data-header-only", lambda f: R("calibrate", *UR10, "--data", f["header_only_csv"], "--out", "out")),
    ("calibrate-data-binary", lambda f: R("calibrate", *UR10, "--data", f["binary_csv"], "--out", "out")),
    ("calibrate-data-latin1", lambda f: R("calibrate", *UR10, "--data", f["latin1_csv"], "--out", "out")),
    ("calibrate-data-parquet-binary", lambda f: R("calibrate", *UR10, "--data", f["binary_parquet"], "--out", "out")),
    ("calibrate-data-parquet-text", lambda f: R("calibrate", *UR10, "--data", f["text_parquet"], "--out", "out")),
    ("calibrate-data-text-numbers", lambda f: R("calibrate", *UR10, "--data", f["text_numbers_csv"], "--out", "out")),
    ("calibrate-data-no-joints", lambda f: R("calibrate", *UR10, "--data", f["no_joints_csv"], "--out", "out")),
    ("calibrate-data-directory", lambda f: R("calibrate", *UR10, "--data", f["dir_as_file"], "--out", "out")),
    ("calibrate-robot-missing-urdf", lambda f: R("calibrate", "--robot", f["missing"][:-4] + ".urdf", "--out", "out")),
    ("calibrate-robot-missing-dh", lambda f: R("calibrate", "--robot", f["missing"], "--out", "out")),
    ("calibrate-robot-unknown", lambda f: R("calibrate", "--robot", "no_such_robot_xyz", "--out", "out")),
    ("calibrate-robot-not-xml", lambda f: R("calibrate", "--robot", f["notxml_urdf"], "--out", "out")),
    ("calibrate-robot-empty-urdf", lambda f: R("calibrate", "--robot", f["empty_urdf"], "--out", "out")),
    ("calibrate-robot-binary-urdf", lambda f: R("calibrate", "--robot", f["binary_urdf"], "--out", "out")),
    ("calibrate-robot-xml-not-robot", lambda f: R("calibrate", "--robot", f["xml_urdf"], "--out", "out")),
    ("calibrate-robot-truncated-urdf", lambda f: R("calibrate", "--robot", f["broken_urdf"], "--out", "out")),
    ("calibrate-robot-dh-binary", lambda f: R("calibrate", "--robot", f["binary_csv"], "--out", "out")),
    ("calibrate-robot-dh-empty", lambda f: R("calibrate", "--robot", f["empty_csv"], "--out", "out")),
    ("calibrate-robot-dh-wrong", lambda f: R("calibrate", "--robot", f["no_joints_csv"], "--out", "out")),
    ("calibrate-tool-frame-unknown", lambda f: R("calibrate", "--tool-frame", "no_such_frame", "--out", "out")),
    ("calibrate-base-frame-unknown", lambda f: R("calibrate", "--base-frame", "no_such_frame", "--out", "out")),
    ("calibrate-model-unknown", lambda f: R("calibrate", "--model", "no_such_model", "--out", "out")),
    ("calibrate-measure-unknown", lambda f: R("calibrate", "--measure", "sideways", "--out", "out")),
    ("calibrate-free-unknown", lambda f: R("calibrate", "--free", "no_such_param*", "--out", "out")),
    ("calibrate-fix-unknown", lambda f: R("calibrate", "--fix", "no_such_param*", "--out", "out")),
    ("calibrate-compliance-unknown", lambda f: R("calibrate", "--compliance", "no_such_joint", "--out", "out")),
    ("calibrate-loss-unknown", lambda f: R("calibrate", "--loss", "wobbly", "--out", "out")),
    ("calibrate-loss-text", lambda f: R("calibrate", "--loss", "huber:abc", "--out", "out")),
    ("calibrate-markers-text", lambda f: R("calibrate", "--markers", "one", "--out", "out")),
    ("calibrate-markers-zero", lambda f: R("calibrate", "--markers", "0", "--out", "out")),
    ("calibrate-poses-text", lambda f: R("calibrate", "--poses", "many", "--out", "out")),
    ("calibrate-poses-zero", lambda f: R("calibrate", "--poses", "0", "--out", "out")),
    ("calibrate-poses-negative", lambda f: R("calibrate", "--poses", "-3", "--out", "out")),
    ("calibrate-holdout-negative", lambda f: R("calibrate", "--holdout", "-1", "--out", "out")),
    ("calibrate-noise-negative", lambda f: R("calibrate", "--noise-mm", "-1", "--out", "out")),
    ("calibrate-cv-one", lambda f: R("calibrate", "--cv", "1", "--out", "out")),
    ("calibrate-prior-mm-negative", lambda f: R("calibrate", "--prior-mm", "-1", "--out", "out")),
    ("calibrate-export-dh-placement", lambda f: R("calibrate", "--poses", "12", "--holdout", "0", "--export-dh",
                                                  "cal.csv", "--out", "out")),
    ("calibrate-export-urdf-dh-robot", lambda f: R("calibrate", "--robot", "puma7", "--model", "dh", "--poses", "20",
                                                   "--holdout", "0", "--export-urdf", "cal.urdf", "--out", "out")),
    ("calibrate-export-urdf-under-a-file", lambda f: R("calibrate", "--poses", "12", "--holdout", "0", "--export-urdf",
                                                       os.path.join(f["file_as_out"], "cal.urdf"), "--out", "out")),
    ("calibrate-export-urdf-is-a-dir", lambda f: R("calibrate", "--poses", "12", "--holdout", "0", "--export-urdf",
                                                   f["dir_as_file"], "--out", "out")),
    ("calibrate-out-under-a-file", lambda f: R("calibrate", "--poses", "12", "--holdout", "0", "--out",
                                               os.path.join(f["file_as_out"], "out"))),
    ("calibrate-out-is-a-file", lambda f: R("calibrate", "--poses", "12", "--holdout", "0", "--out",
                                            f["file_as_out"])),
    ("calibrate-dup-frame-same", lambda f: R("calibrate", "--robot", f["dup_same_urdf"], "--base-frame", "universe",
                                             "--tool-frame", "tool0", "--data", UR10_CSV, "--prior", "none",
                                             "--loss", "l2", "--out", "out")),
    ("calibrate-dup-frame-diff", lambda f: R("calibrate", "--robot", f["dup_diff_urdf"], "--base-frame", "universe",
                                             "--tool-frame", "tool0", "--data", UR10_CSV, "--prior", "none",
                                             "--loss", "l2", "--out", "out")),
    # calibrate: plugins and configs
    ("calibrate-plugin-missing", lambda f: R("calibrate", "--plugin", f["missing"][:-4] + ".py", "--out", "out")),
    ("calibrate-plugin-syntax", lambda f: R("calibrate", "--plugin", f["plugin_syntax"], "--out", "out")),
    ("calibrate-plugin-raises", lambda f: R("calibrate", "--plugin", f["plugin_raises"], "--out", "out")),
    ("calibrate-plugin-import", lambda f: R("calibrate", "--plugin", f["plugin_import"], "--out", "out")),
    ("calibrate-plugin-exit", lambda f: R("calibrate", "--plugin", f["plugin_exit"], "--out", "out")),
    ("calibrate-plugin-binary", lambda f: R("calibrate", "--plugin", f["plugin_binary"], "--out", "out")),
    ("calibrate-plugin-duplicate-name", lambda f: R("calibrate", "--plugin", f["plugin_dup"], "--out", "out")),
    ("calibrate-plugin-directory", lambda f: R("calibrate", "--plugin", f["dir_as_file"], "--out", "out")),
    ("calibrate-plugin-not-py", lambda f: R("calibrate", "--plugin", f["plugin_txt"], "--out", "out")),
    ("calibrate-config-missing", lambda f: R("calibrate", "--config", f["missing"][:-4] + ".toml", "--out", "out")),
    ("calibrate-config-syntax", lambda f: R("calibrate", "--config", f["toml_syntax"], "--out", "out")),
    ("calibrate-config-unknown-key", lambda f: R("calibrate", "--config", f["toml_unknown"], "--out", "out")),
    ("calibrate-config-wrong-type", lambda f: R("calibrate", "--config", f["toml_type"], "--out", "out")),
    ("calibrate-config-list", lambda f: R("calibrate", "--config", f["toml_list"], "--out", "out")),
    ("calibrate-config-not-table", lambda f: R("calibrate", "--config", f["toml_table"], "--out", "out")),
    ("calibrate-config-nested", lambda f: R("calibrate", "--config", f["toml_nested"], "--out", "out")),
    ("calibrate-config-binary", lambda f: R("calibrate", "--config", f["toml_binary"], "--out", "out")),
    ("calibrate-config-directory", lambda f: R("calibrate", "--config", f["dir_as_file"], "--out", "out")),
    ("calibrate-config-missing-data", lambda f: R("calibrate", "--config", f["toml_missing_data"], "--out", "out")),
    ("calibrate-mechanism-missing", lambda f: R("calibrate", "--mechanism", f["missing"][:-4] + ".toml", "--data",
                                                UR10_CSV, "--out", "out")),
    ("calibrate-mechanism-bad", lambda f: R("calibrate", "--mechanism", f["mechanism_bad"], "--data", UR10_CSV,
                                            "--out", "out")),
    ("calibrate-mechanism-binary", lambda f: R("calibrate", "--mechanism", f["mechanism_binary"], "--data", UR10_CSV,
                                               "--out", "out")),
    ("calibrate-mechanism-no-data", lambda f: R("calibrate", "--mechanism", f["mechanism_bad"], "--out", "out")),
    # solve
    ("solve-unknown-problem", lambda f: R("solve", "no_such_problem", "--out", "out")),
    ("solve-data-missing", lambda f: R("solve", "open_chain_ls", *UR10, "--data", f["missing"], "--out", "out")),
    ("solve-data-binary", lambda f: R("solve", "open_chain_ls", *UR10, "--data", f["binary_csv"], "--out", "out")),
    ("solve-data-empty", lambda f: R("solve", "open_chain_ls", *UR10, "--data", f["empty_csv"], "--out", "out")),
    ("solve-data-text-numbers", lambda f: R("solve", "open_chain_ls", *UR10, "--data", f["text_numbers_csv"],
                                            "--out", "out")),
    ("solve-data-no-joints", lambda f: R("solve", "open_chain_ls", *UR10, "--data", f["no_joints_csv"],
                                         "--out", "out")),
    ("solve-data-wrong-problem", lambda f: R("solve", "pose_design", *UR10, "--data", UR10_CSV, "--out", "out")),
    ("solve-data-wrong-problem-2", lambda f: R("solve", "closed_loop", *UR10, "--data", UR10_CSV, "--out", "out")),
    ("solve-data-text-joints", lambda f: R("solve", "pose_design", *UR10, "--data", f["targets_text"],
                                           "--out", "out")),
    ("solve-robot-unknown", lambda f: R("solve", "open_chain_ls", "--robot", "no_such_robot_xyz", "--data", UR10_CSV,
                                        "--out", "out")),
    ("solve-robot-not-xml", lambda f: R("solve", "open_chain_ls", "--robot", f["notxml_urdf"], "--data", UR10_CSV,
                                        "--out", "out")),
    ("solve-model-unknown", lambda f: R("solve", "open_chain_ls", *UR10, "--model", "no_such_model", "--data",
                                        UR10_CSV, "--out", "out")),
    ("solve-plugin-syntax", lambda f: R("solve", "open_chain_ls", "--plugin", f["plugin_syntax"], "--out", "out")),
    ("solve-method-unknown", lambda f: R("solve", "open_chain_ls", "--method", "magic", "--out", "out")),
    ("solve-out-is-a-file", lambda f: R("solve", "open_chain_ls", "--out", f["file_as_out"])),
    ("solve-out-under-a-file", lambda f: R("solve", "open_chain_ls", "--out", os.path.join(f["file_as_out"], "o"))),
    # identify
    ("identify-robot-unknown", lambda f: R("identify", "--robot", "no_such_robot_xyz")),
    ("identify-robot-not-xml", lambda f: R("identify", "--robot", f["notxml_urdf"])),
    ("identify-robot-binary", lambda f: R("identify", "--robot", f["binary_urdf"])),
    ("identify-tool-frame-unknown", lambda f: R("identify", "--tool-frame", "no_such_frame")),
    ("identify-model-unknown", lambda f: R("identify", "--model", "no_such_model")),
    ("identify-poses-text", lambda f: R("identify", "--poses", "many")),
    ("identify-poses-zero", lambda f: R("identify", "--poses", "0")),
    ("identify-poses-negative", lambda f: R("identify", "--poses", "-5")),
    ("identify-data-missing", lambda f: R("identify", *UR10, "--data", f["missing"])),
    ("identify-data-empty", lambda f: R("identify", *UR10, "--data", f["empty_csv"])),
    ("identify-data-binary", lambda f: R("identify", *UR10, "--data", f["binary_csv"])),
    ("identify-data-parquet-binary", lambda f: R("identify", *UR10, "--data", f["binary_parquet"])),
    ("identify-data-text-numbers", lambda f: R("identify", *UR10, "--data", f["text_numbers_csv"])),
    ("identify-data-no-joints", lambda f: R("identify", *UR10, "--data", f["no_joints_csv"])),
    ("identify-data-directory", lambda f: R("identify", *UR10, "--data", f["dir_as_file"])),
    ("identify-plugin-raises", lambda f: R("identify", "--plugin", f["plugin_raises"])),
    ("identify-dup-frame-diff", lambda f: R("identify", "--robot", f["dup_diff_urdf"], "--tool-frame", "tool0")),
    # design
    ("design-robot-unknown", lambda f: R("design", "--robot", "no_such_robot_xyz", "--poses", "10", "--out", "out")),
    ("design-robot-not-xml", lambda f: R("design", "--robot", f["notxml_urdf"], "--poses", "10", "--out", "out")),
    ("design-model-unknown", lambda f: R("design", "--model", "no_such_model", "--poses", "10", "--out", "out")),
    ("design-poses-missing", lambda f: R("design", "--out", "out")),
    ("design-poses-text", lambda f: R("design", "--poses", "ten", "--out", "out")),
    ("design-poses-zero", lambda f: R("design", "--poses", "0", "--method", "random", "--out", "out")),
    ("design-poses-negative", lambda f: R("design", "--poses", "-2", "--method", "random", "--out", "out")),
    ("design-tool-mm-text", lambda f: R("design", "--poses", "10", "--tool-mm", "a,b,c", "--out", "out")),
    ("design-tool-mm-two", lambda f: R("design", "--poses", "10", "--tool-mm", "1,2", "--out", "out")),
    ("design-workspace-text", lambda f: R("design", "--poses", "10", "--workspace-lo-mm", "x", "--out", "out")),
    ("design-workspace-inverted", lambda f: R("design", "--poses", "10", "--method", "random", "--workspace-lo-mm",
                                              "100,100,100", "--workspace-hi-mm=-100,-100,-100", "--out", "out")),
    ("design-noise-negative", lambda f: R("design", "--poses", "10", "--method", "random", "--noise-mm", "-1",
                                          "--out", "out")),
    ("design-candidates-zero", lambda f: R("design", "--poses", "10", "--method", "greedy", "--candidates", "0",
                                           "--out", "out")),
    ("design-candidates-few", lambda f: R("design", "--poses", "10", "--method", "greedy", "--candidates", "3",
                                          "--out", "out")),
    ("design-test-poses-zero", lambda f: R("design", "--poses", "10", "--method", "random", "--test-poses", "0",
                                           "--out", "out")),
    ("design-starts-zero", lambda f: R("design", "--poses", "10", "--starts", "0", "--out", "out")),
    ("design-method-unknown", lambda f: R("design", "--poses", "10", "--method", "magic", "--out", "out")),
    ("design-out-is-a-file", lambda f: R("design", "--poses", "10", "--method", "random", "--out", f["file_as_out"])),
    ("design-out-under-a-file", lambda f: R("design", "--poses", "10", "--method", "random", "--out",
                                            os.path.join(f["file_as_out"], "out"))),
    # compensate
    ("compensate-model-missing", lambda f: R("compensate", "--model", f["missing_dir"], "--targets", f["targets"],
                                             "--out", "comp.csv")),
    ("compensate-model-is-file", lambda f: R("compensate", "--model", f["targets"], "--targets", f["targets"],
                                             "--out", "comp.csv")),
    ("compensate-targets-missing", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["missing"],
                                               "--out", "comp.csv")),
    ("compensate-targets-empty", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["empty_csv"],
                                             "--out", "comp.csv")),
    ("compensate-targets-binary", lambda f: R("compensate", "--model", f["ur10_result"], "--targets",
                                              f["binary_csv"], "--out", "comp.csv")),
    ("compensate-targets-text", lambda f: R("compensate", "--model", f["ur10_result"], "--targets",
                                            f["targets_text"], "--out", "comp.csv")),
    ("compensate-targets-nan", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["targets_nan"],
                                           "--out", "comp.csv")),
    ("compensate-targets-no-joints", lambda f: R("compensate", "--model", f["ur10_result"], "--targets",
                                                 f["targets_wrong"], "--out", "comp.csv")),
    ("compensate-targets-directory", lambda f: R("compensate", "--model", f["ur10_result"], "--targets",
                                                 f["dir_as_file"], "--out", "comp.csv")),
    ("compensate-targets-default-out", lambda f: R("compensate", "--model", f["ur10_result"], "--targets",
                                                   f["targets_text"])),
    ("compensate-joints-unknown", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["targets"],
                                              "--joints", "no_such_joint", "--out", "comp.csv")),
    ("compensate-joints-empty", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["targets"],
                                            "--joints", ",", "--out", "comp.csv")),
    ("compensate-out-under-a-file", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["targets"],
                                                "--out", os.path.join(f["file_as_out"], "comp.csv"))),
    ("compensate-out-is-a-dir", lambda f: R("compensate", "--model", f["ur10_result"], "--targets", f["targets"],
                                            "--out", f["dir_as_file"])),
    ("compensate-result-few-params", lambda f: R("compensate", "--model", f["ur10_few_params"], "--targets",
                                                 f["targets"], "--out", "comp.csv")),
] + [
    (f"{cmd}-{name.replace('_', '-')}", _on_result_dir(cmd, name))
    for cmd in ("report", "compensate")
    for name in ("result_bad_json", "result_empty_json", "result_binary_json", "result_list_json",
                 "result_no_metrics", "result_no_robot", "result_no_params", "result_params_text",
                 "result_param_keys", "result_estimate_text", "result_unknown_robot", "result_unknown_model",
                 "result_unknown_frame", "result_robot_number", "result_metrics_text", "result_metrics_part",
                 "result_measure", "result_ntrain", "result_prov", "result_ident", "result_old",
                 "result_no_residuals", "result_no_parameters_csv", "result_residuals_cols",
                 "result_residuals_text", "result_residuals_binary", "result_residuals_empty", "result_cov_bad",
                 "result_cov_binary")
    # what each command does not read cannot make it fail: compensate reads result.json only, report does not
    # load the robot
    if not (cmd == "compensate" and name in ("result_no_metrics", "result_metrics_text", "result_metrics_part",
                                              "result_measure", "result_ntrain", "result_prov", "result_ident",
                                              "result_old", "result_no_residuals", "result_no_parameters_csv",
                                              "result_residuals_cols", "result_residuals_text",
                                              "result_residuals_binary", "result_residuals_empty", "result_cov_bad",
                                              "result_cov_binary"))
    and not (cmd == "report" and name in ("result_no_robot", "result_unknown_robot", "result_unknown_model",
                                          "result_unknown_frame", "result_robot_number", "result_old"))
] + [
    # check (a reference folder and a new table)
    ("check-reference-missing", lambda f: R("check", "--reference", f["missing_dir"], "--data", f["targets"])),
    ("check-reference-is-file", lambda f: R("check", "--reference", f["targets"], "--data", f["targets"])),
    ("check-reference-bad-json", lambda f: R("check", "--reference", f["result_bad_json"], "--data", f["targets"])),
    ("check-reference-no-params", lambda f: R("check", "--reference", f["result_no_params"], "--data",
                                              f["targets"])),
    ("check-data-missing", lambda f: R("check", "--reference", f["ur10_result"], "--data", f["missing"])),
    ("check-data-no-measurements", lambda f: R("check", "--reference", f["ur10_result"], "--data", f["targets"])),
    ("check-alpha-out-of-range", lambda f: R("check", "--reference", f["ur10_result"], "--data", f["targets"],
                                             "--alpha", "2")),
    ("report-missing-dir", lambda f: R("report", f["missing_dir"])),
    ("report-dir-is-file", lambda f: R("report", f["targets"])),
    ("report-out-no-folder", lambda f: R("report", f["result_good"], "--out",
                                         os.path.join(f["missing_dir"], "report.html"))),
    ("report-out-under-a-file", lambda f: R("report", f["result_good"], "--out",
                                            os.path.join(f["file_as_out"], "report.html"))),
    ("report-out-is-dir", lambda f: R("report", f["result_good"], "--out", f["dir_as_file"])),
    # convert
    ("convert-missing", lambda f: R("convert", f["missing"], "out.csv")),
    ("convert-empty", lambda f: R("convert", f["empty_csv"], "out.csv")),
    ("convert-binary", lambda f: R("convert", f["binary_csv"], "out.csv")),
    ("convert-parquet-binary", lambda f: R("convert", f["binary_parquet"], "out.csv")),
    ("convert-directory", lambda f: R("convert", f["dir_as_file"], "out.csv")),
    ("convert-output-under-a-file", lambda f: R("convert", UR10_CSV, os.path.join(f["file_as_out"], "out.csv"))),
    ("convert-output-unknown-extension", lambda f: R("convert", UR10_CSV, "out.xlsx")),
    ("convert-output-is-dir", lambda f: R("convert", UR10_CSV, f["dir_as_file"])),
    ("convert-missing-argument", lambda f: R("convert", UR10_CSV)),
    # study
    ("study-unknown", lambda f: R("study", "no_such_study", "--out", "out")),
    ("study-executor-unknown", lambda f: R("study", "five_bar", "--quick", "--executor", "magic", "--out", "out")),
    ("study-executor-unknown-tasks", lambda f: R("study", "mc_open_chain", "--quick", "--executor", "magic",
                                                 "--out", "out")),
    ("study-executor-zero-workers", lambda f: R("study", "mc_open_chain", "--quick", "--executor", "processes:0",
                                                "--out", "out")),
    ("study-out-is-a-file", lambda f: R("study", "five_bar", "--quick", "--out", f["file_as_out"])),
    ("study-out-under-a-file", lambda f: R("study", "five_bar", "--quick", "--out",
                                           os.path.join(f["file_as_out"], "o"))),
    # problems
    ("problems-plugin-missing", lambda f: R("problems", "--plugin", f["missing"][:-4] + ".py")),
    ("problems-plugin-syntax", lambda f: R("problems", "--plugin", f["plugin_syntax"])),
    ("problems-plugin-raises", lambda f: R("problems", "--plugin", f["plugin_raises"])),
    ("problems-plugin-import", lambda f: R("problems", "--plugin", f["plugin_import"])),
    ("problems-plugin-binary", lambda f: R("problems", "--plugin", f["plugin_binary"])),
    ("problems-plugin-directory", lambda f: R("problems", "--plugin", f["dir_as_file"])),
    ("problems-extra-argument", lambda f: R("problems", "extra")),
]

# the duplicated-frame URDF (two frames of one name) is being fixed elsewhere: a one-line error or success
MAY_SUCCEED = {"calibrate-dup-frame-same", "calibrate-dup-frame-diff", "identify-dup-frame-diff"}
assert len({c for c, _ in CASES}) == len(CASES)
# every subcommand is driven
assert {c.split("-")[0] for c, _ in CASES} >= {"kinecal", "calibrate", "solve", "identify", "design", "compensate",
                                               "report", "convert", "study", "problems"}


def _snapshot(*folders):
    out = {}
    for folder in folders:
        for d, _, files in os.walk(folder):
            for n in files:
                p = os.path.join(d, n)
                out[p] = os.stat(p).st_mtime_ns
    return out


def check_one_line_error(code, out, err, case=""):
    """Non-zero exit, one 'kinecal: error:' line on stderr (or argparse's usage + error, exit 2), no traceback."""
    assert "Traceback" not in out + err, f"{case}: traceback\n{err}"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code != 0, f"{case}: exit 0 on malformed input\nstdout: {out[-2000:]}\nstderr: {err}"
    if lines and lines[0].startswith("usage:"):  # argparse's own usage error
        assert code == 2 and USAGE_ERROR.match(lines[-1]), f"{case}: {err}"
        return lines[-1]
    assert len(lines) == 1, f"{case}: expected exactly one line on stderr, got {len(lines)}:\n{err}"
    assert lines[0].startswith("kinecal: error: "), f"{case}: {err}"
    return lines[0]


@pytest.mark.parametrize("case,argv", [
    pytest.param(c, a, id=c)
    for c, a in CASES])
def test_malformed_input_gives_one_line(case, argv, f, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = argv(f)
    before = _snapshot(f["root"], tmp_path)
    try:
        code = main(args)
    except SystemExit as e:  # argparse
        code = e.code
    except Exception as e:  # a traceback: the test fails with it
        raise AssertionError(f"{case}: {type(e).__name__} escaped the command: {e}") from e
    out = capsys.readouterr()
    after = _snapshot(f["root"], tmp_path)
    new = sorted(p for p in after if p not in before or after[p] != before[p])
    if case in MAY_SUCCEED and code == 0:
        return
    line = check_one_line_error(code, out.out, out.err, case)
    # stricter than "nothing that looks like a result": a failed command writes no file at all
    assert not new, f"{case}: failed ({line}) but wrote {new}"


# ------------------------------------------------------------------------------------------------ real processes
# what only a process shows: C++ libraries (pinocchio, CasADi, Ipopt) writing to the file descriptors themselves,
# Python warnings, the exit status of the console script
PROCESS_CASES = [
    ("kinecal-no-args", lambda f: R()),
    ("kinecal-unknown-command", lambda f: R("frobnicate")),
    ("calibrate-robot-not-xml", lambda f: R("calibrate", "--robot", f["notxml_urdf"], "--out", "out")),
    ("calibrate-robot-binary-urdf", lambda f: R("calibrate", "--robot", f["binary_urdf"], "--out", "out")),
    ("calibrate-dup-frame-diff", lambda f: R("calibrate", "--robot", f["dup_diff_urdf"], "--base-frame", "universe",
                                             "--tool-frame", "tool0", "--data", UR10_CSV, "--out", "out")),
    ("calibrate-plugin-syntax", lambda f: R("calibrate", "--plugin", f["plugin_syntax"], "--out", "out")),
    ("calibrate-robot-dh-binary", lambda f: R("calibrate", "--robot", f["binary_csv"], "--out", "out")),
    ("report-result-bad-json", lambda f: R("report", f["result_bad_json"], "--out", "report.html")),
    ("compensate-result-no-robot", lambda f: R("compensate", "--model", f["result_no_robot"], "--targets",
                                               f["targets"], "--out", "comp.csv")),
    ("convert-binary", lambda f: R("convert", f["binary_csv"], "out.csv")),
]


@pytest.mark.parametrize("case,argv", [
    pytest.param(c, a, id=c) for c, a in PROCESS_CASES])
def test_malformed_input_in_a_real_process(case, argv, f, tmp_path):
    before = _snapshot(f["root"])
    p = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", *argv(f)], cwd=tmp_path, capture_output=True,
                       text=True, errors="replace", timeout=120, check=False)
    after = _snapshot(f["root"], tmp_path)
    check_one_line_error(p.returncode, p.stdout, p.stderr, case)
    written = [q for q in after if q not in before or after[q] != before[q]]
    assert not written, f"{case}: wrote {written}"
    if case == "kinecal-no-args":  # the commands are still shown
        assert "calibrate" in p.stdout and p.returncode == 2
