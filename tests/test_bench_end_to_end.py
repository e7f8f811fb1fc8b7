"""bench_end_to_end --quick: whole kinecal processes timed, ratios printed, and the UR10 run's numbers are those of
the calibrate command itself (the benchmark measures the real job, not a shortcut)."""
import json

import pytest

from kinecal.studies.bench_end_to_end import main


def test_bench_end_to_end_quick(tmp_path, capsys):
    s = main(str(tmp_path), quick=True)
    out = capsys.readouterr().out
    assert json.load(open(tmp_path / "summary.json")) == json.loads(json.dumps(s))
    assert set(s["median_wall_s"]) == {"kinecal_ur10", "kinecal_tiago_head_warm", "kinecal_ur5_500"}  # kinecal alone
    assert s["target1_kinecal_over_figaroh"] is None and "target 1: FIGAROH" in out
    assert s["median_wall_s"]["kinecal_ur10"] > 0.5  # a whole process: interpreter, imports, pinocchio, the fits
    assert s["target2_tiago_warm_over_ur10"] == pytest.approx(
        s["median_wall_s"]["kinecal_tiago_head_warm"] / s["median_wall_s"]["kinecal_ur10"], rel=1e-12)
    # the UR10 run is the README's calibration (its pooled CV numbers, test_real_data holds them exactly)
    assert s["ur10_cv"]["calibrated"]["pos_rms_mm"] == pytest.approx(3.8128680543585705, abs=1e-6)
    # the head-camera chain: 9 joints up the head and down the arm, 66 placement parameters + the two frames
    assert s["tiago_head"]["rows"] == 30 and s["tiago_head"]["cv"]["calibrated"]["pos_rms_mm"] < \
        s["tiago_head"]["cv"]["frames_only"]["pos_rms_mm"]
    assert s["target5_whole_over_solve"] == pytest.approx(s["median_wall_s"]["kinecal_ur5_500"] / s["target5_solve_s"])


def test_each_process_gets_its_own_peak_memory(tmp_path):
    """timed() reports each process's own max RSS, also after a larger process has run (getrusage's children
    maximum would hide the smaller one): a 300 MB allocation, then a bare interpreter, whose peak is at most this
    process's (Linux carries the spawner's high-water mark through fork and exec: the documented upper bound)."""
    import resource
    import sys

    from kinecal.studies.bench_end_to_end import timed

    big = timed([sys.executable, "-c", "import numpy as np; a = np.ones(300 * 2**20 // 8); print(a.sum())"])
    small = timed([sys.executable, "-c", "print('ok')"])
    assert big["maxrss_mb"] > 300 and big["stdout"].strip() == str(float(300 * 2**20 // 8))
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    assert 1 < small["maxrss_mb"] <= own + 50 and small["stdout"] == "ok\n" and small["wall_s"] > 0
    assert big["maxrss_mb"] > small["maxrss_mb"] or own > 300
    with pytest.raises(RuntimeError, match="failed \\(3\\): no such thing"):
        timed([sys.executable, "-c", "import sys; sys.exit('no such thing' and 3) if print('no such thing', "
                                     "file=sys.stderr) is None else 0"])
