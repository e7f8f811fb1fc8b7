"""kinecal as a user installs it: the wheel (built without a warning), installed with --no-deps into a fresh venv, run
from a temporary directory: the demo, and a real-data calibration by the data set's installed name
(kinecal-data:NAME). Plus the names themselves and the Parquet extra, in-process."""
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pandas as pd
import pytest

from conftest import HERE, REAL
from kinecal.studies import datasets
from kinecal.studies.cli import main

ROOT = os.path.dirname(HERE)
VERSION = re.search(r'^version = "(.+)"', open(os.path.join(ROOT, "pyproject.toml")).read(), re.M).group(1)


def _sha256(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _source_files():
    """The files of the source tree that a clone has (git's list; the whole tree less build products without git)."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                             text=True, check=True, timeout=60).stdout.split("\n")
        return [f for f in out if f and os.path.isfile(os.path.join(ROOT, f))]
    except (OSError, subprocess.SubprocessError):
        skip = {".venv", "kinecal-out", "build", ".pytest_cache", "__pycache__", ".git"}
        files = []
        for d, dirs, fs in os.walk(ROOT):
            dirs[:] = [x for x in dirs if x not in skip and not x.endswith(".egg-info")]
            files += [os.path.relpath(os.path.join(d, f), ROOT) for f in fs]
        return files


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv bin folder, wheel path, build log): the wheel built from a copy of the source tree (so that nothing
    is written into it) and installed with --no-deps into a venv that sees the test venv's packages."""
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    for f in _source_files():
        os.makedirs(src / os.path.dirname(f), exist_ok=True)
        shutil.copy2(os.path.join(ROOT, f), src / f)
    # the test venv has setuptools >= 77 (the test extra): no isolated build env to download
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation",
                            "--disable-pip-version-check", "-w", str(tmp / "wheel"), str(src)],
                           capture_output=True, text=True, timeout=300)
    log = build.stdout + build.stderr
    assert build.returncode == 0, log[-3000:]
    (wheel,) = (tmp / "wheel").glob("kinecal-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True,
                   timeout=120)
    # --system-site-packages from a venv reaches the base interpreter's packages, not the test venv's: a .pth
    # line adds those (casadi, pinocchio, ... installed by make test) after the new venv's own site-packages, and
    # the test venv's other .pth hooks are copied (pinocchio's cmeel prefix is one), all but the editable kinecal's
    purelib = subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()"
                              "['purelib'])"], capture_output=True, text=True, check=True).stdout.strip()
    test_purelib = sysconfig.get_paths()["purelib"]
    with open(os.path.join(purelib, "_kinecal_test_venv.pth"), "w") as f:  # '_' sorts before the copied hooks
        f.write(test_purelib + "\n")
    for pth in os.listdir(test_purelib):
        if pth.endswith(".pth") and "kinecal" not in pth:
            shutil.copy(os.path.join(test_purelib, pth), os.path.join(purelib, pth))
    inst = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install",
                           "--no-deps", "--disable-pip-version-check", str(wheel)], capture_output=True, text=True,
                          timeout=300)
    assert inst.returncode == 0, (inst.stdout + inst.stderr)[-3000:]
    return venv / "bin", wheel, log, purelib


def run_installed(bin_dir, cwd, *args):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run([str(bin_dir / "kinecal"), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.install
def test_the_wheel_builds_without_warnings_and_holds_the_data_and_licences(installed):
    _, wheel, log, _ = installed
    assert "would be ignored" not in log and "BuildBackendWarning" not in log and "Deprecat" not in log
    names = set(zipfile.ZipFile(wheel).namelist())
    data = [f for f in _source_files() if f.startswith("studies/data/")]
    assert len(data) >= 5
    missing = [f for f in data if "kinecal/" + f not in names]
    assert not missing, f"data files not in the wheel: {missing}"
    info = f"kinecal-{VERSION}.dist-info"
    assert {f"{info}/licenses/LICENSE", f"{info}/licenses/NOTICE"} <= names
    meta = zipfile.ZipFile(wheel).read(f"{info}/METADATA").decode()
    assert "License-Expression: Apache-2.0" in meta and "Provides-Extra: parquet" in meta
    requires = re.findall(r"^Requires-Dist: (.*)$", meta, re.M)
    assert any(r.startswith("pyarrow") and 'extra == "parquet"' in r for r in requires)
    assert not any(r.startswith("pyarrow") and "extra ==" not in r for r in requires)  # optional, not required
    assert not any(n.startswith(("models/", "tests/", "studies/")) for n in names)  # only the kinecal package


@pytest.mark.install
def test_the_installed_demo_and_a_real_data_set_by_its_installed_name(installed, tmp_path):
    bin_dir, _, _, purelib = installed
    # the demo as `make demo` runs it, in an empty folder: at most 15 lines with make's echo
    demo = run_installed(bin_dir, tmp_path, "calibrate", "--out", "kinecal-out/demo")
    assert demo.returncode == 0, demo.stderr[-3000:]
    assert len((demo.stdout + demo.stderr).splitlines()) + 1 <= 15
    r = json.load(open(tmp_path / "kinecal-out" / "demo" / "result.json"))
    assert r["metrics"]["holdout"]["pos_rms_mm"] < 0.1 * r["metrics"]["nominal"]["pos_rms_mm"]
    # the data sets as installed: `kinecal data` lists them inside the new venv
    listing = run_installed(bin_dir, tmp_path, "data")
    assert listing.returncode == 0, listing.stderr
    installed_root = os.path.join(purelib, "kinecal", "studies", "data", "real")
    for name, rec in datasets.DATASETS.items():
        for f in (rec["robot"], rec["data"]):
            assert os.path.join(installed_root, name, f) in listing.stdout
    # a real-data calibration by the installed names (no outer cross-validation: the cheapest real run; the UR10's
    # compiled residuals are in the session's cache when the suite's other UR10 tests ran first)
    cal = run_installed(bin_dir, tmp_path, "calibrate", "--robot", "kinecal-data:ur10", "--data",
                        "kinecal-data:ur10", "--base-frame", "universe", "--tool-frame", "wrist_3_link",
                        "--measure", "pose", "--out", "ur10")
    assert cal.returncode == 0, cal.stderr[-3000:]
    r = json.load(open(tmp_path / "ur10" / "result.json"))
    files = r["provenance"]["files"]
    assert files["data"]["path"] == os.path.join(installed_root, "ur10", "ur10_handeye_23.csv")
    assert files["data"]["sha256"] == _sha256(os.path.join(REAL, "ur10", "ur10_handeye_23.csv"))
    assert files["robot"]["sha256"] == _sha256(os.path.join(REAL, "ur10", "ur10_robot.urdf"))
    m = r["metrics"]
    assert r["n_poses_train"] == 23 and r["prior"]["mode"] == "auto"
    assert m["train"]["pos_rms_mm"] < m["train_frames_only"]["pos_rms_mm"]
    # every kinecal-data: name in the README resolves in the installed package, and no README command names a
    # path of the source tree (which an installed kinecal does not have)
    readme = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    commands = [l for l in readme.splitlines() if l.strip().startswith("kinecal ")]
    assert not [l for l in commands if "studies/data" in l]
    names = sorted(set(re.findall(r"--(robot|data)[ =](kinecal-data:[\w./-]+)", readme)))
    assert len(names) >= 4
    probe = ("import sys, importlib.metadata as md; from kinecal.studies.datasets import resolve; "
             "print(md.version('kinecal')); "
             "print('\\n'.join(resolve(v, r) for r, v in zip(sys.argv[1::2], sys.argv[2::2])))")
    out = subprocess.run([str(bin_dir / "python"), "-c", probe, *[x for pair in names for x in pair]], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    version, *paths = out.stdout.split()
    assert version == VERSION  # the wheel's metadata, not the test venv's editable install
    assert len(paths) == len(names) and all(p.startswith(installed_root) and os.path.isfile(p) for p in paths)


# ------------------------------------------------------------------------------------------------ in-process
def test_data_set_names_resolve_to_the_files_and_bad_names_are_one_line(tmp_path, capsys):
    assert os.path.samefile(datasets.resolve("kinecal-data:ur10", "robot"), f"{REAL}/ur10/ur10_robot.urdf")
    assert os.path.samefile(datasets.resolve("kinecal-data:ur10", "data"), f"{REAL}/ur10/ur10_handeye_23.csv")
    assert os.path.samefile(datasets.resolve("kinecal-data:tiago/tiago_48_schunk.urdf", "robot"),
                            f"{REAL}/tiago/tiago_48_schunk.urdf")
    assert datasets.resolve("ur10", "robot") == "ur10"  # example-robot-data's name is untouched
    with pytest.raises(datasets.DataSetError, match="--robot kinecal-data:ur1: no installed data set 'ur1'.*tiago"):
        datasets.resolve("kinecal-data:ur1", "robot")
    with pytest.raises(datasets.DataSetError, match="has no file 'x.csv'; its files: .*ur10_handeye_23.csv"):
        datasets.resolve("kinecal-data:ur10/x.csv", "data")
    with pytest.raises(datasets.DataSetError, match="has no file"):
        datasets.resolve("kinecal-data:ur10/../tiago/tiago_48_schunk.urdf", "robot")
    for args in (["calibrate", "--robot", "kinecal-data:nope"], ["identify", "--robot", "kinecal-data:"],
                 ["calibrate", "--data", "kinecal-data:ur10/none.csv"], ["data", "nope"]):
        assert main([*args, "--out", str(tmp_path)] if args[0] == "calibrate" else args) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("kinecal: error: ") and "Traceback" not in err
    assert main(["data"]) == 0
    out = capsys.readouterr().out
    for name, rec in datasets.installed().items():
        assert rec["robot"] in out and rec["data"] in out and datasets.command(name, rec) in out
    assert main(["data", "kinecal-data:tiago"]) == 0
    assert os.path.samefile(capsys.readouterr().out.strip(), f"{REAL}/tiago")


def test_parquet_without_pyarrow_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    from kinecal.problems import DataError, read_table, write_table

    df = pd.read_csv(f"{REAL}/ur10/ur10_handeye_23.csv")
    write_table(df, str(tmp_path / "t.parquet"))  # with pyarrow (the test extra installs it)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "t.parquet"), df)
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # `import pyarrow` now fails as if it were not installed
    with pytest.raises(DataError, match=r"t.parquet: Parquet files need pyarrow.*pip install 'kinecal\[parquet\]'"):
        read_table(str(tmp_path / "t.parquet"))
    with pytest.raises(DataError, match=r"u.parquet: Parquet files need pyarrow"):
        write_table(df, str(tmp_path / "u.parquet"))
    assert not (tmp_path / "u.parquet").exists()
    assert main(["convert", f"{REAL}/ur10/ur10_handeye_23.csv", str(tmp_path / "v.parquet")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kinecal[parquet]" in err
    assert main(["convert", str(tmp_path / "t.parquet"), str(tmp_path / "t.csv")]) == 2
    assert "kinecal[parquet]" in capsys.readouterr().err
    # CSV needs no pyarrow
    assert main(["convert", f"{REAL}/ur10/ur10_handeye_23.csv", str(tmp_path / "w.csv")]) == 0
