"""What `make demo` and `kinecal calibrate` print: at most 15 lines, a long list summarised in one line that says how
many, why and where the list is, and the full list under --verbose."""
import json
import os
import re
import shlex

from conftest import HERE
from kinecal.solvers import Notice, ParameterNote
from kinecal.studies.cli import main
from kinecal.studies.terminal import LINE, notice_line, outliers_line

ROOT = os.path.dirname(HERE)


def demo_args(out):
    """The arguments of `make demo`'s kinecal command (read from the Makefile), with --out replaced by `out`."""
    recipe = open(os.path.join(ROOT, "Makefile")).read().split("\ndemo:", 1)[1].split("\n\n", 1)[0]
    line = next(l for l in recipe.splitlines() if "kinecal " in l)
    args = shlex.split(line.split("kinecal", 1)[1].replace("$(BIN)/", ""))
    if "--out" in args:
        args[args.index("--out") + 1] = str(out)
    return args


def test_the_demo_prints_at_most_15_short_lines(tmp_path, capsys):
    args = demo_args(tmp_path)
    assert args[0] == "calibrate"
    assert main(args) == 0
    cap = capsys.readouterr()
    # measured with the Makefile's own output folder in place of pytest's long temporary one
    lines = (cap.out + cap.err).replace(str(tmp_path), "kinecal-out/demo").splitlines()
    assert len(lines) + 1 <= 15, "\n".join(lines)  # + make's echo of the command
    assert max(map(len, lines)) <= LINE, max(lines, key=len)
    r = json.load(open(tmp_path / "result.json"))
    unid = [u["name"] for u in r["identifiability"]["unidentifiable"]]
    assert len(unid) == 18  # the over-complete placement model of the UR5 against 6D data
    (warning,) = [l for l in lines if l.startswith("warning:")]
    assert f"{len(unid)} unidentifiable parameters fixed" in warning and "confounded" in warning
    assert "result.json" in warning and "kinecal identify" in warning and "--verbose" in warning
    assert not any(n in warning for n in unid)

    # --verbose: every one of them named, with what absorbs it (the same warning path on fewer poses)
    assert main(["calibrate", "--poses", "20", "--holdout", "0", "--verbose", "--out", str(tmp_path / "v")]) == 0
    out = capsys.readouterr().out
    full = next(l for l in out.splitlines() if l.startswith("warning: 18 parameter(s) not identifiable"))
    named = re.findall(r"([\w.]+) \(with ", full)
    assert named == [u["name"] for u in json.load(open(tmp_path / "v" / "result.json"))["identifiability"]
                     ["unidentifiable"]]


def test_long_notices_are_one_line_that_counts_them_by_reason():
    params = tuple(ParameterNote(f"joint{k}.x", "confounded", ("base.x", "base.y")) for k in range(9)) + tuple(
        ParameterNote(f"tool.r{a}", "unobserved") for a in "xy")
    long = Notice("fixed_unidentifiable", "11 parameter(s) not identifiable ...: " + "; ".join(map(str, params)),
                  params)
    line = notice_line(long)
    assert len(line) <= LINE and "11 unidentifiable parameters fixed" in line and "(9 confounded, 2 unobserved)" in line
    assert notice_line(long, verbose=True) == "warning: " + long.message
    prior = Notice("prior_only", "11 parameter(s) set by their prior alone: " + "; ".join(map(str, params)), params)
    assert "11 parameters set by their prior alone" in notice_line(prior)
    short = Notice("fixed_unidentifiable", "1 parameter(s) ...: tool.rx (not seen by the data)", params[-1:])
    assert notice_line(short) == "warning: " + short.message  # a short message is printed whole
    plain = Notice("singular_hessian", "the Hessian is singular at the solution: no standard errors")
    assert notice_line(plain) == "warning: " + plain.message


def test_many_down_weighted_rows_are_one_short_line():
    outliers = [{"row": 3 * k, "weight": 0.1} for k in range(40)]
    line = outliers_line(outliers, "cauchy:1.2")
    assert line.startswith("40 row(s) down-weighted by the cauchy:1.2 loss: 0 (0.1), 3 (0.1)")
    assert "37 more" in line and "result.json" in line and len(line) <= LINE
    assert outliers_line(outliers, "cauchy:1.2", verbose=True).count("(0.1)") == 40
    assert outliers_line(outliers[:2], "huber") == "2 row(s) down-weighted by the huber loss: 0 (0.1), 3 (0.1)"
