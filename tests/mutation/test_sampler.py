"""The mutation runner's sampler (tests/mutation/run.py --sample): deterministic, stratified by file, a subset of --ids,
at least --sample-min a file, recorded in the results file and reused by a resumed run; the score's Wilson interval.
No mutant is run (the end-to-end test uses a line map in which no line is covered)."""
import importlib.util
import json
import math
import os
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location("kinecal_mutation_run", os.path.join(HERE, "run.py"))
run = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run)


def test_same_seed_same_ids_across_processes():
    ids = run.sample_ids("problems/measurements.py", range(1, 2001), 0.05, 3, seed=7)
    assert ids == run.sample_ids("problems/measurements.py", list(range(2000, 0, -1)), 0.05, 3, seed=7)
    # a resumed run is another process, with another string-hash seed: the draw must not depend on it
    code = ("import importlib.util, sys; s = importlib.util.spec_from_file_location('r', sys.argv[1]); "
            "r = importlib.util.module_from_spec(s); s.loader.exec_module(r); "
            "print(r.sample_ids('problems/measurements.py', range(1, 2001), 0.05, 3, seed=7))")
    out = subprocess.run([sys.executable, "-c", code, os.path.join(HERE, "run.py")], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONHASHSEED="12345"), check=True).stdout
    assert out.strip() == str(ids)
    assert len(ids) == 100 and len(set(ids)) == 100 and ids == sorted(ids)
    assert ids != run.sample_ids("problems/measurements.py", range(1, 2001), 0.05, 3, seed=8)


def test_stratified_each_file_on_its_own():
    counts = {"problems/a.py": 600, "problems/b.py": 600, "problems/c.py": 41}
    drawn = {f: run.sample_ids(f, range(1, n + 1), 0.05, 3) for f, n in counts.items()}
    assert {f: len(v) for f, v in drawn.items()} == {"problems/a.py": 30, "problems/b.py": 30, "problems/c.py": 3}
    assert drawn["problems/a.py"] != drawn["problems/b.py"]  # the same count, a generator of its own
    assert all(1 <= i <= counts[f] for f, v in drawn.items() for i in v)
    # a file's draw is that of random.Random(f"{seed}:{file}") alone, whatever else is sampled
    import random
    assert drawn["problems/a.py"] == sorted(random.Random("0:problems/a.py").sample(list(range(1, 601)), 30))


def test_each_id_equally_likely():
    """Over many seeds each of 40 ids is drawn with probability 4/40: counts within 5 binomial sd of 200."""
    hits = [0] * 41
    seeds = 2000
    for s in range(seeds):
        for i in run.sample_ids("problems/x.py", range(1, 41), 0.1, 1, seed=s):
            hits[i] += 1
    sd = math.sqrt(seeds * 0.1 * 0.9)
    assert max(abs(h - 200) for h in hits[1:]) < 5 * sd
    assert sum(hits) == 4 * seeds


def test_ids_restrict_the_population():
    ids = run.parse_ids("1-830,907-1412,1498-1803", 1803)
    smp = run.chosen_ids("studies/calibration.py", 1803, "1-830,907-1412,1498-1803", 0.03, 3, seed=0)
    assert set(smp) <= set(ids) and len(smp) == math.ceil(0.03 * len(ids))
    assert run.chosen_ids("studies/calibration.py", 1803, "5-9") == [5, 6, 7, 8, 9]  # no sample: the ids
    assert run.chosen_ids("x.py", 50, "", 0.1, 1) == run.sample_ids("x.py", range(1, 51), 0.1, 1)
    # 0.05 x 100 is exactly 5 (not 6 by the float's rounding)
    assert len(run.sample_ids("x.py", range(1, 101), 0.05, 1)) == 5


def test_at_least_k_a_file_and_at_most_all():
    assert len(run.sample_ids("problems/metrics.py", range(1, 11), 0.05, 3)) == 3
    assert run.sample_ids("problems/registry.py", [4, 9], 0.05, 3) == [4, 9]
    assert run.sample_ids("problems/registry.py", [], 0.05, 3) == []
    assert len(run.sample_ids("f.py", range(1, 1001), 0.05, 3)) == 50
    with pytest.raises(ValueError, match="--sample must be in"):
        run.sample_ids("f.py", range(1, 11), 0.0, 3)
    with pytest.raises(ValueError, match="--sample-min must be"):
        run.sample_ids("f.py", range(1, 11), 0.5, -1)


def test_wilson_interval():
    z = run.Z95
    # closed forms at the ends: k = 0 gives [0, z^2/(n+z^2)], k = n gives [n/(n+z^2), 1]
    assert run.wilson(0, 10) == pytest.approx((0.0, z * z / (10 + z * z)), abs=1e-15)
    assert run.wilson(10, 10) == pytest.approx((10 / (10 + z * z), 1.0), abs=1e-15)
    # inside: the ends are the two roots of the score test's equality (p_hat - p)^2 = z^2 p (1 - p) / n
    for k, n in ((7, 9), (31, 40), (1, 3)):
        for p in run.wilson(k, n):
            assert (k / n - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, rel=1e-12)
        lo, hi = run.wilson(k, n)
        assert lo < k / n < hi
    assert all(math.isnan(v) for v in run.wilson(0, 0))


def test_resumed_run_records_and_reuses_the_sample(tmp_path, capsys):
    """main() with a line map covering no line: every sampled mutant is 'not covered' (none runs), the sample is
    recorded, only its ids have results, and a second run (resumed) draws the same ids and adds nothing. Needs
    mutmut (the mutation extra, which `make mutation` installs and `make test` does not) to number the mutants."""
    pytest.importorskip("mutmut", reason="mutmut numbers the mutants: pip install -e '.[mutation]'")
    f = "problems/metrics.py"
    key = run.tree_key(run.DEFAULT_TESTS)
    m = {"key": key, "tests": [], "seconds": {}, "not_passed": [], "lines": {}, "import_lines": {}}
    (tmp_path / "linemap.json").write_text(json.dumps(m))
    argv = ["--mutate", f, "--work", str(tmp_path), "--jobs", "1", "--sample", "0.05", "--sample-min", "3",
            "--seed", "11"]
    assert run.main(argv) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    e = res["files"][f]
    smp = e["sample"]
    assert smp["ids"] == run.sample_ids(f, range(1, e["count"] + 1), 0.05, 3, 11)
    assert (smp["fraction"], smp["min"], smp["seed"], smp["of_ids"], smp["population"]) == (0.05, 3, 11, "all",
                                                                                             e["count"])
    assert sorted(map(int, e["mutants"])) == smp["ids"]
    assert {v["status"] for v in e["mutants"].values()} <= {"not covered", "invalid"}
    before = (tmp_path / "results.json").read_text()
    assert run.main(argv) == 0
    assert json.loads((tmp_path / "results.json").read_text()) == json.loads(before)
    capsys.readouterr()
    assert run.main(["--mutate", f, "--work", str(tmp_path), "--summary"]) == 0
    out = capsys.readouterr().out
    n = len(smp["ids"])
    assert f"{n:5d}/{e['count']:<5d}" in out and "(0.05, 3, 11)" in out
    # a sample of the ids --ids names: drawn from those, and said so
    assert run.main(argv + ["--ids", "2-9"]) == 0
    smp = json.loads((tmp_path / "results.json").read_text())["files"][f]["sample"]
    assert smp["of_ids"] == "2-9" and smp["population"] == 8 and len(smp["ids"]) == 3 and set(smp["ids"]) <= set(
        range(2, 10))


def test_summary_estimate(capsys):
    ms = {str(i): {"status": s} for i, s in
          enumerate(["killed"] * 8 + ["timeout"] + ["survived"] * 2 + ["not covered", "invalid"], start=1)}
    res = {"files": {"p.py": {"count": 200, "mutants": ms, "sample": {
        "fraction": 0.05, "min": 3, "seed": 0, "of_ids": "all", "ids": list(range(1, 15))}}}}
    run.summary(res, ["p.py"])
    out = capsys.readouterr().out
    lo, hi = run.wilson(9, 11)
    line = [ln for ln in out.splitlines() if ln.startswith("p.py") and "/" in ln][0]
    assert line.split()[1:10] == ["14/200", "8", "1", "2", "1", "1", "0", "1", f"{9 / 11:.1%}"]
    assert f"[{lo:5.1%}, {hi:5.1%}] of 11" in line
