"""Mutation check with a per-line test selection (issue 24): each mutant runs only the tests that execute its line.

    python tests/mutation/run.py --mutate solvers/nlp.py,solvers/profile.py --jobs 2      # or: make mutation
    python tests/mutation/run.py --mutate solvers/nlp.py --summary                         # the results so far
    python tests/mutation/run.py --show solvers/nlp.py:12                                  # one mutant's diff

1. The line-to-test map: one coverage.py run of the chosen tests (`--tests`, default the suite without
   tests/test_mutants.py) with pytest-cov's dynamic contexts (`--cov-context=test`), which records for each executed
   (file, line) the node ids of the tests that executed it (in setup, call or teardown); the same run records each
   test's duration and outcome (tests/mutation/durations_plugin.py). The pass runs on an unmutated copy of the
   package laid out as the mutants' copies are. The map is kept in the work folder and built again when a source
   or test file changes (--keep-map keeps it; --extra adds tests the map does not know yet). Lines executed only
   at import (module constants, `def` lines and their defaults, decorators) are mapped to every test that executes
   some line of the module. Code run only in subprocesses (the CLI tests that start `kinecal`) is not seen.
2. The mutants: mutmut 2.5.1's own mutation code (`list_mutations`, `mutate`) on the file's source, so the i-th
   mutant of a file here is the i-th of a fresh mutmut cache holding that file alone (the ids of MUTANTS.md's
   earlier sections). Each is written into a worker's copy of the package (`<work>/copies/wN/kinecal/...`, first on
   PYTHONPATH, as tests/test_mutants.py does; the tree is never edited), and `pytest -x` runs the tests mapped to
   its line, fastest first (tests that did not pass without the mutant are left out).
   Outcome: "killed" (pytest exit 1, or 2: the mutant broke collection), "survived" (exit 0), "timeout" (no
   result within --timeout-base + --timeout-factor x the tests' recorded time: a mutant that loops forever, killed
   as mutmut counts it), "not covered" (no test executes the line: nothing run; a gap to list), "invalid" (the
   mutated file is not valid Python: any import of it fails, nothing run), "error" (pytest exit 3-5: see `detail`).
   A mutant whose tests exceed --budget seconds of recorded time runs the fastest ones within it and records
   `tests_run` < `tests_selected`.
3. Results: `<work>/results.json`, written after every mutant; a rerun resumes (a file whose source changed is
   started again: its ids no longer mean the same mutants). Ctrl-C or SIGTERM stops the workers' pytest process
   groups and keeps what was finished.
4. Sampling (`--sample FRACTION --sample-min K --seed S`): a stratified random sample of each file's mutant ids,
   drawn by `random.Random(f"{S}:{file}")` from the file's ids that `--ids` names (all by default): ceil(FRACTION x
   their number), at least K, at most all. It depends only on (seed, file, those ids, fraction, K), so a resumed run
   draws the same ids; the results file records it (`sample`: fraction, min, seed, of_ids, population, ids) and
   `--summary` estimates each file's mutation score from the sample's run mutants, (killed + timeout) / (killed +
   timeout + survived + error), with a 95 % Wilson interval. Mutants reviewed as equivalent are counted as
   survivors: the runner does not know the review (tests/MUTANTS.md does). An estimate, not a census.
"""
import argparse
import difflib
import hashlib
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PACKAGES = ("models", "problems", "solvers", "studies")
DEFAULT_TESTS = ["tests"]
IGNORED_TESTS = ["tests/test_mutants.py"]  # it runs its own mutated copies in subprocesses: no line map, minutes


def _sha(*texts):
    h = hashlib.sha256()
    for t in texts:
        h.update(t.encode() if isinstance(t, str) else t)
        h.update(b"\0")
    return h.hexdigest()[:20]


def _read(path):
    with open(path) as fh:
        return fh.read()


def expand(mutate):
    """The package files named by a comma- or space-separated list of files and folders (relative to the root)."""
    out = []
    for item in mutate.replace(",", " ").split():
        path = os.path.join(ROOT, item)
        if os.path.isdir(path):
            for d, subs, files in os.walk(path):
                subs[:] = sorted(s for s in subs if s != "__pycache__")
                out += [os.path.relpath(os.path.join(d, f), ROOT) for f in sorted(files) if f.endswith(".py")]
        elif os.path.isfile(path) and item.endswith(".py"):
            out.append(os.path.relpath(path, ROOT))
        else:
            sys.exit(f"--mutate: {item!r} is neither a .py file nor a folder under the repository root")
    bad = [f for f in out if f.split(os.sep)[0] not in PACKAGES]
    if bad:
        sys.exit(f"--mutate: {bad[0]!r} is not in the package folders {', '.join(PACKAGES)}")
    return out


# ---------------------------------------------------------------------------------------------------- the line map
def tree_key(tests):
    """A hash of every source and test file and of the test selection: the map is valid while it is unchanged."""
    parts = [" ".join(tests)]
    for top in PACKAGES + ("tests",):
        for d, subs, files in os.walk(os.path.join(ROOT, top)):
            # the runner's own folder is not part of what the map describes
            subs[:] = sorted(s for s in subs if s not in ("__pycache__", "data", "mutation"))
            for f in sorted(files):
                if f.endswith(".py"):
                    p = os.path.join(d, f)
                    parts += [os.path.relpath(p, ROOT), _read(p)]
    return _sha(*parts)


def build_map(work, tests, jobs, keep=False):
    """Runs the coverage pass (unless the stored map is current) and returns the map:
    {"tests": [node ids], "seconds": {id: s}, "not_passed": [...], "lines": {file: {line: [test index]}},
    "import_lines": {file: [lines executed outside any test]}}."""
    key = tree_key(tests)
    path = os.path.join(work, "linemap.json")
    if os.path.exists(path):
        m = json.load(open(path))
        if m.get("key") == key or keep:
            if m.get("key") != key:
                print("line map out of date (a source or test file changed), kept as asked (--keep-map)")
            return m
        print("line map out of date (a source or test file changed): running the coverage pass again")
    cov_file = os.path.join(work, "coverage.sqlite")
    dur_file = os.path.join(work, "durations.json")
    for f in (cov_file, dur_file):
        if os.path.exists(f):
            os.remove(f)
    # the pass runs on an unmutated copy of the package laid out as the mutants' copies are (first on PYTHONPATH)
    base = os.path.join(work, "copies", "base")
    copy_package(base)
    env = dict(os.environ, COVERAGE_FILE=cov_file, KINECAL_MUTATION_DURATIONS=dur_file,
               KINECAL_CACHE=os.path.join(work, "kinecal-cache"), PYTHONDONTWRITEBYTECODE="1",
               PYTHONPATH=os.pathsep.join([base, HERE, os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "durations_plugin",
           *[f"--cov={os.path.join(base, 'kinecal', p)}" for p in PACKAGES], "--cov-context=test", "--cov-report=",
           *[f"--ignore={t}" for t in IGNORED_TESTS], *(["-n", str(jobs)] if jobs > 1 else []), *tests]
    print("coverage pass:", " ".join(cmd[3:]), flush=True)
    t0 = time.time()
    p = subprocess.run(cmd, cwd=ROOT, env=env)
    print(f"coverage pass: pytest exit {p.returncode} after {time.time() - t0:.0f} s", flush=True)
    if not os.path.exists(cov_file) or not os.path.exists(dur_file):
        sys.exit("the coverage pass wrote no data (see its output above)")
    m = read_coverage(cov_file, dur_file, os.path.join(base, "kinecal"))
    m["key"] = key
    with open(path + ".tmp", "w") as fh:
        json.dump(m, fh)
    os.replace(path + ".tmp", path)
    return m


def copy_package(dst):
    """The package folders copied to dst/kinecal/ (as installed: `import kinecal.solvers` reads dst's first on
    PYTHONPATH), replacing an older copy."""
    if os.path.exists(dst):
        shutil.rmtree(dst)
    for p in PACKAGES:
        shutil.copytree(os.path.join(ROOT, p), os.path.join(dst, "kinecal", p),
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))


def read_coverage(cov_file, dur_file, base=ROOT):
    """The map of build_map from a coverage data file with pytest-cov's test contexts ("<node id>|run", "|setup",
    "|teardown"; "" for lines executed outside any test: imports at collection) and the durations file; the files
    are named relative to `base` (the measured copy's kinecal/ folder)."""
    import coverage

    data = coverage.CoverageData(basename=cov_file)
    data.read()
    dur = json.load(open(dur_file))
    tests, index, lines, import_lines = [], {}, {}, {}
    for f in data.measured_files():
        rel = os.path.relpath(f, base)
        if rel.startswith(".."):
            continue
        by_line = {}
        imp = []
        for ln, ctxs in data.contexts_by_lineno(f).items():
            ids = set()
            for c in ctxs:
                node = c.rsplit("|", 1)[0] if "|" in c else c
                if node:
                    ids.add(node)
            if not ids:
                imp.append(ln)
                continue
            for node in ids:
                if node not in index:
                    index[node] = len(tests)
                    tests.append(node)
            by_line[str(ln)] = sorted(index[n] for n in ids)
        lines[rel] = by_line
        import_lines[rel] = sorted(imp)
    return {"tests": tests, "seconds": dur["seconds"], "not_passed": dur["not_passed"], "lines": lines,
            "import_lines": import_lines}


# ------------------------------------------------------------------------------------------------------ mutants
def mutants_of(src, filename):
    """mutmut's mutation ids of `src`, in its order (id i is element i - 1)."""
    from mutmut import Context, list_mutations

    return list_mutations(Context(source=src, filename=filename))


def mutated(src, filename, mid):
    from mutmut import Context, mutate

    return mutate(Context(source=src, mutation_id=mid, filename=filename))[0]


def _compiles(new, filename):
    try:
        compile(new, filename, "exec")
        return True
    except SyntaxError:
        return False


def diff_of(src, new):
    return "".join(l for l in difflib.unified_diff(src.splitlines(True), new.splitlines(True), n=0)
                   if l[:1] in "+-" and not l.startswith(("+++", "---"))).rstrip("\n")


_PARSED = {}


def statement_line(src, line):
    """The first line of the statement holding `line` (coverage records statements by their first line), or None
    when `line` is in no statement (a docstring, a blank)."""
    from coverage.python import PythonParser

    key = _sha(src)
    p = _PARSED.get(key)
    if p is None:  # one parse a file (a parse a mutant made preparing a module's mutants take minutes)
        p = _PARSED[key] = PythonParser(text=src)
        p.parse_source()
    first = p.first_line(line)
    return first if first in p.statements else None


def select_tests(m, file, line, budget, whole=False):
    """(all tests executing `file`'s statement at `line`, the fastest of them within `budget` seconds of recorded
    time, "line" | "import" | None): a line executed only outside tests maps to every test executing the file."""
    bad = set(m["not_passed"])
    ids = m["lines"].get(file, {}).get(str(line))
    how = "line"
    if ids is None and not whole:
        if line not in set(m["import_lines"].get(file, [])):
            return [], [], None
        ids = sorted({i for v in m["lines"].get(file, {}).values() for i in v})
        how = "import"
    if whole:  # mutmut's way, for comparison: every passing test of the pass, in its order
        every = sorted(n for n in m["seconds"] if n not in bad)
        return every, every, "all"
    names = sorted((m["tests"][i] for i in ids if m["tests"][i] not in bad),
                   key=lambda n: (m["seconds"].get(n, 0.0), n))
    chosen, total = [], 0.0
    for n in names:
        s = m["seconds"].get(n, 0.0)
        if chosen and total + s > budget:
            break
        chosen.append(n)
        total += s
    return names, chosen, how


class Workers:
    """Package copies (one a worker) and the running pytest process groups (to stop them together)."""

    def __init__(self, work, jobs):
        self.free = []
        self.lock = threading.Lock()
        self.procs = set()
        self.stopping = False
        for k in range(jobs):
            dst = os.path.join(work, "copies", f"w{k}")
            copy_package(dst)
            self.free.append(dst)

    def take(self):
        with self.lock:
            return self.free.pop()

    def give(self, dst):
        with self.lock:
            self.free.append(dst)

    def stop(self):
        self.stopping = True
        with self.lock:
            for p in list(self.procs):
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


def run_one(workers, work, file, src, new, tests, timeout):
    """(status, detail, seconds) of `tests` on a copy whose `file` holds `new`."""
    copy = workers.take()
    target = os.path.join(copy, "kinecal", file)
    top = file.split(os.sep)[0]
    try:
        with open(target, "w") as fh:
            fh.write(new)
        code = ("import importlib.util, sys\n"
                f"spec = importlib.util.find_spec('kinecal.{top}')\n"
                f"if spec is None or not spec.origin.startswith({os.path.join(copy, 'kinecal')!r}): sys.exit(7)\n"
                "import pytest\n"
                "sys.exit(pytest.main(['-q', '-x', '-p', 'no:cacheprovider', *sys.argv[1:]]))\n")
        env = dict(os.environ, PYTHONPATH=copy + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONDONTWRITEBYTECODE="1", KINECAL_CACHE=os.path.join(work, "kinecal-cache"))
        t0 = time.time()
        p = subprocess.Popen([sys.executable, "-c", code, *tests], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True)
        with workers.lock:
            workers.procs.add(p)
        try:
            out, _ = p.communicate(timeout=timeout)
            rc = p.returncode
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
            return "timeout", f"no result after {timeout:.0f} s", time.time() - t0
        finally:
            with workers.lock:
                workers.procs.discard(p)
        dt = time.time() - t0
        if workers.stopping:
            return None, "", dt
        if rc == 7:
            raise RuntimeError(f"the package copy {copy} did not shadow the installed kinecal")
        tail = out.strip().splitlines()[-1:] if out.strip() else [""]
        if rc in (1, 2) or (rc == 4 and "found no collectors" in out):
            # 2: interrupted by collection errors; 4 with "no collectors": a test module (whose ids ran without the
            # mutant) failed to import with it
            return "killed", tail[0][:200] if rc == 1 else f"pytest exit {rc}: collection failed", dt
        if rc == 0:
            return "survived", tail[0][:200], dt
        if rc < 0:
            return "error", f"pytest ended by signal {-rc}", dt
        return "error", f"pytest exit {rc}: " + " | ".join(out.strip().splitlines()[-3:])[:400], dt
    finally:
        with open(target, "w") as fh:
            fh.write(src)
        workers.give(copy)


# ------------------------------------------------------------------------------------------------------ results
def load_results(path):
    return json.load(open(path)) if os.path.exists(path) else {"files": {}}


def save_results(res, path):
    with open(path + ".tmp", "w") as fh:
        json.dump(res, fh, indent=1, sort_keys=True)
    os.replace(path + ".tmp", path)


def parse_ids(text, n):
    if not text:
        return list(range(1, n + 1))
    out = set()
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.update(range(int(a), int(b or a) + 1))
    return sorted(i for i in out if 1 <= i <= n)


def sample_ids(file, ids, fraction, k=1, seed=0):
    """The stratified sample of `file`'s mutant ids `ids` (a file's own: all of them, or those --ids names):
    ceil(fraction x len(ids)) of them, at least k (all when there are no more than k), drawn without replacement by
    random.Random(f"{seed}:{file}") (a generator of its own a file: the other files change nothing here), sorted."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"--sample must be in (0, 1], got {fraction}")
    if k < 0:
        raise ValueError(f"--sample-min must be >= 0, got {k}")
    ids = sorted(set(ids))
    size = min(len(ids), max(k, math.ceil(fraction * len(ids) - 1e-9)))  # 1e-9: 0.05 x 100 is 5, not 6
    return sorted(random.Random(f"{seed}:{file}").sample(ids, size))


def chosen_ids(file, count, ids_text="", fraction=None, k=1, seed=0):
    """The ids a run takes of `file` (ids 1..count): --ids (all by default), or the sample of those when asked."""
    ids = parse_ids(ids_text, count)
    return ids if fraction is None else sample_ids(file, ids, fraction, k, seed)


Z95 = 1.959963984540054  # the normal quantile of 0.975


def wilson(k, n, z=Z95):
    """The Wilson score interval (lo, hi) of a proportion k / n (nan, nan when n = 0)."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


STATUSES = ("killed", "survived", "not covered", "timeout", "invalid", "error")


def summary(res, files):
    print(f"{'module':40s} {'mutants':>7s} {'run':>5s} " + " ".join(f"{s:>11s}" for s in STATUSES))
    for f in files:
        e = res["files"].get(f)
        if not e:
            print(f"{f:40s} (not run)")
            continue
        ms = e["mutants"]
        counts = {s: sum(1 for v in ms.values() if v["status"] == s) for s in STATUSES}
        print(f"{f:40s} {e['count']:7d} {len(ms):5d} " + " ".join(f"{counts[s]:11d}" for s in STATUSES))
        for s in ("survived", "not covered", "timeout", "error"):
            ids = sorted(int(i) for i, v in ms.items() if v["status"] == s)
            if ids:
                print(f"    {s}: " + ", ".join(
                    f"{i}" + ("*" if ms[str(i)].get("tests_run", 0) < ms[str(i)].get("tests_selected", 0) else "")
                    for i in ids))
    print("(* a survivor that ran only the fastest of its tests, within --budget)")
    sampled = [f for f in files if res["files"].get(f, {}).get("sample")]
    if sampled:
        sample_summary(res, sampled)


def sample_counts(e):
    """Counts of the statuses over the ids of e's recorded sample (those run so far)."""
    ids = [str(i) for i in e["sample"]["ids"]]
    ms = e["mutants"]
    counts = {s: sum(1 for i in ids if i in ms and ms[i]["status"] == s) for s in STATUSES}
    counts["pending"] = sum(1 for i in ids if i not in ms)
    return counts


def sample_summary(res, files):
    """Per file: sampled / the ids drawn from (all, or those --ids named), the outcomes, and the estimated score
    (killed + timeout over the run mutants: killed, timeout, survived, error) with its 95 % Wilson interval."""
    print("\nsampled run: score = (killed + timeout) / run, run = killed + timeout + survived + error; "
          "equivalent mutants count as survivors (the runner does not know the review)")
    print(f"{'module':40s} {'sampled':>11s} {'killed':>6s} {'timeout':>7s} {'survived':>8s} {'not cov':>7s} "
          f"{'invalid':>7s} {'error':>5s} {'pending':>7s}  score [95 % Wilson]")
    tot = {s: 0 for s in STATUSES + ("pending",)}
    for f in files:
        e = res["files"][f]
        smp = e["sample"]
        c = sample_counts(e)
        for s in tot:
            tot[s] += c[s]
        drawn_from = smp.get("population", e["count"])
        print(f"{f:40s} {len(smp['ids']):5d}/{drawn_from:<5d} {c['killed']:6d} {c['timeout']:7d} "
              f"{c['survived']:8d} {c['not covered']:7d} {c['invalid']:7d} {c['error']:5d} {c['pending']:7d}  "
              + _score_text(c))
    if len(files) > 1:
        print(f"{'all (pooled)':40s} {'':11s} {tot['killed']:6d} {tot['timeout']:7d} {tot['survived']:8d} "
              f"{tot['not covered']:7d} {tot['invalid']:7d} {tot['error']:5d} {tot['pending']:7d}  " + _score_text(tot))
    seeds = sorted({(res["files"][f]["sample"]["fraction"], res["files"][f]["sample"]["min"],
                     res["files"][f]["sample"]["seed"]) for f in files})
    print("samples (fraction, min, seed): " + ", ".join(str(x) for x in seeds))


def _score_text(c):
    k = c["killed"] + c["timeout"]
    n = k + c["survived"] + c["error"]
    if n == 0:
        return "-"
    lo, hi = wilson(k, n)
    return f"{k / n:5.1%} [{lo:5.1%}, {hi:5.1%}] of {n}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mutate", default="solvers/", help="files or folders, comma- or space-separated")
    ap.add_argument("--tests", nargs="*", default=None, help="test files or folders of the coverage pass")
    ap.add_argument("--ids", default="", help="mutant ids of each file, e.g. 55-149,160 (default all)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", default=os.path.join(ROOT, ".mutation"), help="work folder (map, copies, results)")
    ap.add_argument("--timeout-base", type=float, default=60.0, help="seconds added to every mutant's timeout")
    ap.add_argument("--timeout-factor", type=float, default=4.0, help="times the tests' recorded seconds")
    ap.add_argument("--budget", type=float, default=300.0, help="recorded seconds of tests run at most a mutant")
    ap.add_argument("--summary", action="store_true", help="print the results of --mutate and stop")
    ap.add_argument("--show", metavar="FILE:ID", help="print one mutant's diff and its tests, and stop")
    ap.add_argument("--whole", action="store_true",
                    help="no selection: every mutant runs every passing test of the pass (mutmut's way; to compare)")
    ap.add_argument("--results", default="results.json", help="results file in the work folder")
    ap.add_argument("--keep-map", action="store_true",
                    help="use the stored line map even if a file changed since (e.g. tests added for survivors)")
    ap.add_argument("--extra", nargs="*", default=[],
                    help="tests run after the selected ones for every mutant (new tests, not in the map yet)")
    ap.add_argument("--extra-only", action="store_true",
                    help="run only the --extra tests (to check that new tests kill given survivors)")
    ap.add_argument("--sample", type=float, default=None, metavar="FRACTION",
                    help="a stratified random sample of each file's ids (of those --ids names)")
    ap.add_argument("--sample-min", type=int, default=1, metavar="K", help="at least K sampled ids a file")
    ap.add_argument("--seed", type=int, default=0, help="the sample's seed (random.Random(f'{seed}:{file}'))")
    ap.add_argument("--retry", default="", help="statuses to run again, comma-separated (e.g. survived,error)")
    a = ap.parse_args(argv)
    if a.sample is not None and not 0.0 < a.sample <= 1.0:
        ap.error(f"--sample must be a fraction in (0, 1], got {a.sample}")
    if a.sample_min < 0:
        ap.error(f"--sample-min must be >= 0, got {a.sample_min}")
    tests = a.tests if a.tests else DEFAULT_TESTS
    a.work = os.path.abspath(a.work)  # the copies' paths are compared with the imported modules' (absolute)
    os.makedirs(a.work, exist_ok=True)
    rpath = os.path.join(a.work, a.results)
    res = load_results(rpath)

    if a.show:
        f, _, i = a.show.rpartition(":")
        src = _read(os.path.join(ROOT, f))
        mid = mutants_of(src, f)[int(i) - 1]
        print(f"{f}:{i} line {mid.line_number + 1}\n{diff_of(src, mutated(src, f, mid))}")
        r = res["files"].get(f, {}).get("mutants", {}).get(i)
        if r:
            print(json.dumps(r, indent=1))
        return 0
    files = expand(a.mutate)
    if a.summary:
        summary(res, files)
        return 0

    m = build_map(a.work, tests, a.jobs, a.keep_map)
    jobs = []
    for f in files:
        src = _read(os.path.join(ROOT, f))
        sha = _sha(src)
        e = res["files"].get(f)
        if e is None or e["sha"] != sha:
            e = res["files"][f] = {"sha": sha, "count": 0, "mutants": {}}
        mids = mutants_of(src, f)
        e["count"] = len(mids)
        retry = set(a.retry.split(",")) - {""}
        if a.sample is not None:
            smp = {"fraction": a.sample, "min": a.sample_min, "seed": a.seed, "of_ids": a.ids or "all",
                   "population": len(parse_ids(a.ids, len(mids))),  # the ids the sample was drawn from
                   "ids": chosen_ids(f, len(mids), a.ids, a.sample, a.sample_min, a.seed)}
            old = e.get("sample")
            if old and old["ids"] != smp["ids"]:
                print(f"{f}: the recorded sample (fraction {old['fraction']}, min {old['min']}, seed {old['seed']}, of "
                      f"{old.get('of_ids', 'all')}) replaced by this run's (finished mutants kept; --summary "
                      "estimates over the new one)")
            e["sample"] = smp
        for i in (e["sample"]["ids"] if a.sample is not None else parse_ids(a.ids, len(mids))):
            old = e["mutants"].get(str(i))
            if old and old["status"] not in retry:
                continue
            mid = mids[i - 1]
            line = mid.line_number + 1
            stmt = statement_line(src, line)
            names, chosen, how = select_tests(m, f, stmt, a.budget, a.whole) if stmt or a.whole else ([], [], None)
            if not chosen and not a.extra:
                new = mutated(src, f, mid)
                status = "invalid" if not _compiles(new, f) else "not covered"
                e["mutants"][str(i)] = {"line": line, "diff": diff_of(src, new), "status": status,
                                        "tests_selected": len(names)}
                continue
            if a.extra_only:
                chosen = []
            chosen = chosen + [t for t in a.extra if t not in chosen]
            rec = {"line": line, "tests_selected": len(names), "tests_run": len(chosen), "selected_by": how}
            if a.extra:
                rec["extra"] = list(a.extra)
            t = sum(m["seconds"].get(n, 0.0) for n in chosen)
            # the mutated source is made by the worker thread (a parse a mutant: minutes for a few modules)
            jobs.append((f, i, src, mid, chosen, rec, a.timeout_base + a.timeout_factor * t))
    save_results(res, rpath)
    print(f"{len(jobs)} mutants to run with {a.jobs} workers", flush=True)
    workers = Workers(a.work, a.jobs)
    lock = threading.Lock()
    done = [0]

    def one(job):
        f, i, src, mid, chosen, rec, timeout = job
        if workers.stopping:
            return
        new = mutated(src, f, mid)
        rec = dict(rec, diff=diff_of(src, new))
        if not _compiles(new, f):
            status, detail, dt = "invalid", "the mutated file does not compile", 0.0
        else:
            status, detail, dt = run_one(workers, a.work, f, src, new, chosen, timeout)
        if status is None:
            return
        with lock:
            res["files"][f]["mutants"][str(i)] = dict(rec, status=status, detail=detail, seconds=round(dt, 1))
            save_results(res, rpath)
            done[0] += 1
            print(f"[{done[0]}/{len(jobs)}] {f}:{i} line {rec['line']} {status} ({dt:.0f} s, {len(chosen)} tests)",
                  flush=True)

    def stop(signum, frame):
        print("stopping: the running pytest processes are killed, finished results kept", flush=True)
        workers.stop()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    with ThreadPoolExecutor(a.jobs) as ex:
        for fut in [ex.submit(one, j) for j in jobs]:
            fut.result()
    summary(res, files)
    return 130 if workers.stopping else 0


if __name__ == "__main__":
    sys.exit(main())
