"""Smoke test of the open-chain benchmark (quick mode): files written, keys present, times positive.
No timing thresholds: the numbers depend on the machine."""
import json
import math

from kinecal.studies.bench_open_chain import main


def test_bench_open_chain_quick(tmp_path):
    main(str(tmp_path), quick=True)
    for name in ("summary.json", "bench.csv", "bench.png", "bench.pdf"):
        assert (tmp_path / name).exists(), name
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in ("speedup_vs_scipy", "build_s", "solve_s", "scipy_s", "gn_s", "iterations", "peak_mem_mb",
                "growth", "targets", "estimates_agree"):
        assert key in s, key
    Ns = [str(n) for n in s["poses"]]
    assert Ns == ["100", "1000"]
    for key in ("solve_s", "scipy_s", "gn_s", "speedup_vs_scipy", "peak_mem_mb"):
        for n in Ns:
            v = s[key][n]
            assert math.isfinite(v) and v > 0, (key, n, v)
    for n in Ns:
        assert s["build_s"][n]["warm"] > 0
    assert s["build_s"][Ns[0]]["cold"] > 0
    assert s["growth"] and all(v > 0 for v in s["growth"].values())
    for key in ("speedup_at_10000_ge_3", "never_slower_at_100", "linear_growth_le_12x"):
        assert isinstance(s["targets"][key], bool)
    assert isinstance(s["estimates_agree"], bool)
    assert s["estimates_agree"]  # both solvers succeed and land on the same estimate
    # the targets it prints, on what does not depend on the machine: Ipopt with the Gauss-Newton Hessian takes the
    # plain Gauss-Newton loop's steps (README: 3 iterations; a mis-scaled Hessian takes ten times more), and it
    # passes over the data fewer times than scipy's LM evaluates residuals (where the speed-up comes from)
    import pandas as pd

    df = pd.read_csv(tmp_path / "bench.csv")
    for r in df.itertuples():
        assert r.kinecal_iter <= r.gn_iter + 1 and r.kinecal_iter <= 4, (r.poses, r.kinecal_iter, r.gn_iter)
        assert r.kinecal_passes <= r.gn_passes + 1 and r.kinecal_passes < r.scipy_nfev, r
        # the residual-only passes (f alone, after a rejected trial point) are counted beside the full ones
        assert isinstance(r.kinecal_f_passes, int) and r.kinecal_f_passes >= 0, r
        assert r.kinecal_passes + r.kinecal_f_passes < r.scipy_nfev, r
        assert s["iterations"][str(r.poses)]["kinecal"] == r.kinecal_iter
