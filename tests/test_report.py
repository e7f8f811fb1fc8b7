"""`kinecal report DIR`: the HTML page of a calibration result, checked against the result it reports and rendered
by a real headless browser (Debian's chromium; installed with apt-get when missing, skipped only if that fails)."""
import base64
import re
import hashlib
import json
import math
import os
import shlex
import shutil
import subprocess
import tempfile
from argparse import Namespace
from html.parser import HTMLParser
from urllib.parse import unquote

import numpy as np
import pandas as pd
import pytest

from kinecal.studies import report
from kinecal.studies.cli import main

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("calib")
    assert main(["calibrate", "--poses", "20", "--holdout", "10", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def report_path(result_dir):
    return report.write_report(str(result_dir))


@pytest.fixture(scope="module")
def partial_dir(tmp_path_factory):
    """The simulated UR5 measured partially: position and the rotation about the measured z axis only."""
    out = tmp_path_factory.mktemp("partial")
    assert main(["calibrate", "--measure", "x,y,z,rz", "--out", str(out)]) == 0
    return out


def edited_copy(src, dst, edit):
    """A copy of the result directory `src` whose result.json is changed in place by edit(result)."""
    shutil.copytree(src, dst)
    for name in ("report.html",):
        if (dst / name).exists():
            os.remove(dst / name)
    r = json.load(open(dst / "result.json"))
    edit(r)
    (dst / "result.json").write_text(json.dumps(r))
    return dst


def status_of(dom):
    """{parameter: status cell} of the parameter table."""
    return {row[0]: row[-1] for row in dom.tables["param-table"][1:]}


@pytest.fixture(scope="module")
def chromium():
    path = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    if path:
        return path
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip("chromium is not installed at /usr/bin/chromium and we are not root, so the test cannot "
                    "`apt-get install chromium`: the headless-browser checks of the report are skipped")
    try:
        proc = subprocess.run("apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y chromium",
                              shell=True, capture_output=True, text=True, timeout=1200)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"installing chromium with apt-get failed ({e}): headless-browser checks skipped")
    if proc.returncode != 0 or not os.path.exists(CHROMIUM):
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        pytest.skip(f"`apt-get install -y chromium` failed (exit {proc.returncode}: {' | '.join(tail)}): "
                    f"headless-browser checks skipped")
    return CHROMIUM


def browse(chromium, *args):
    """Run headless chromium with a fresh profile; returns the completed process (stdout = --dump-dom output)."""
    with tempfile.TemporaryDirectory(prefix="kinecal-chromium-") as profile:
        return subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=60)


class Dom(HTMLParser):
    """Tables (by id: number of body rows and their cell texts), images (src), external resources (what a browser
    would fetch: src, <link href>), links (<a href> other than #anchors) and the ids in document order."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.external, self.ids, self.links, self.order = {}, [], [], set(), [], []
        self._table, self._row, self._cell = None, None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
            self.order.append(a["id"])
        if tag == "a" and "href" in a:
            if not str(a["href"]).startswith("#"):
                self.links.append(a["href"])
        else:
            for k in ("src", "href"):
                if k in a and not str(a[k]).startswith(("data:", "#")):
                    self.external.append(a[k])
        if tag == "table":
            self._table = a.get("id", f"table{len(self.tables)}")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "img":
            self.images.append(a.get("src", ""))

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None


def parse(text):
    d = Dom()
    d.feed(text)
    return d


# ------------------------------------------------------------------------------------------------ browser
def test_browser_dom_has_the_tables_and_embedded_figures(result_dir, report_path, chromium):
    proc = browse(chromium, "--dump-dom", "file://" + os.path.abspath(report_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    dom = parse(proc.stdout)
    r = json.load(open(result_dir / "result.json"))
    # parameter table: header + one row per parameter, in result.json's order
    params = dom.tables["param-table"]
    assert params[0][:4] == ["name", "unit", "nominal", "estimate"]
    assert [row[0] for row in params[1:]] == [p["name"] for p in r["parameters"]]
    # error table: frames-only and calibrated, training and held-out
    labels = [(row[0], row[1]) for row in dom.tables["error-table"][1:]]
    assert ("calibrated", "held-out") in labels and ("frames only", "training") in labels
    assert "accuracy-table" in dom.tables and "ident-table" in dom.tables
    # figures: histograms, parameter plot, calibrate's per-row figure; all inline PNGs that decode
    assert len(dom.images) >= 3
    for src in dom.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert dom.external == []  # self-contained: nothing fetched from anywhere
    # links to the exported files, relative to the page, each to a file of the result directory
    assert dom.links and all(os.path.isfile(os.path.join(os.path.dirname(report_path), unquote(h)))
                             for h in dom.links)
    assert {"result.json", "parameters.csv", "residuals.csv"} <= {os.path.basename(unquote(h)) for h in dom.links}
    # calibrate writes the residual vectors and the covariance: the 3D plot and the correlation check are there
    assert "fig-3d" in dom.ids and "no-3d" not in dom.ids
    assert "corr-note" in dom.ids or "corr-table" in dom.tables


def test_browser_screenshot_is_not_blank(report_path, tmp_path, chromium):
    from matplotlib.image import imread

    png = tmp_path / "shot.png"
    proc = browse(chromium, f"--screenshot={png}", "--window-size=1200,2000",
                  "file://" + os.path.abspath(report_path))
    assert png.exists(), proc.stderr[-2000:]
    img = imread(str(png))[..., :3]
    assert img.shape[:2] == (2000, 1200)
    non_white = np.mean(np.any(img < 0.94, axis=2))
    assert non_white > 0.05, f"only {non_white:.1%} of the screenshot is not white"
    assert img.std() > 0.05
    # keep it for a human to look at
    shutil.copy(png, os.path.join(os.path.dirname(report_path), "report_screenshot.png"))


# ------------------------------------------------------------------------------------------------ content
def test_statistics_from_residuals_agree_with_result_metrics(result_dir):
    """residuals.csv (per-row errors) and result.json (RMS computed by calibrate) are two records of one fit."""
    r, res, _ = report.load_result_dir(str(result_dir))
    stats = {(s["set"], s["fit"]): s for s in report.error_statistics(res)}
    m = r["metrics"]
    for key, metric in ((("train", "calibrated"), m["train"]), (("train", "frames_only"), m["train_frames_only"]),
                        (("holdout", "calibrated"), m["holdout"]), (("holdout", "frames_only"), m["nominal"])):
        assert stats[key]["pos"]["rms"] == pytest.approx(metric["pos_rms_mm"], rel=1e-9)
        assert stats[key]["rot"]["rms"] == pytest.approx(metric["rot_rms_deg"], rel=1e-9)
        assert stats[key]["pos"]["median"] <= stats[key]["pos"]["p95"] <= stats[key]["pos"]["max"]
    assert stats[("train", "calibrated")]["n"] == r["n_poses_train"]


def test_predicted_accuracy_matches_held_out_on_simulated_data(result_dir):
    """Simulated data with the true noise and a correct model: the held-out RMS is what the noise predicts."""
    r, res, _ = report.load_result_dir(str(result_dir))
    pred = report.predicted_accuracy(r, res)
    assert pred["m"] == 6 * r["n_poses_train"] == r["n_observations"] and pred["r"] == r["identifiability"]["rank"]
    assert 0.7 < r["metrics"]["holdout"]["pos_rms_mm"] / pred["pos_new_mm"] < 1.4
    assert 0.7 < r["metrics"]["holdout"]["rot_rms_deg"] / pred["rot_new_deg"] < 1.4
    assert pred["pos_train_mm"] < pred["pos_floor_mm"] < pred["pos_new_mm"]


def test_correlated_pair_is_flagged_when_a_covariance_is_given(result_dir, tmp_path):
    """Covariance (J'J)^-1 of a design with two nearly collinear columns: exactly that pair is flagged."""
    d = tmp_path / "with_cov"
    shutil.copytree(result_dir, d)
    r = json.load(open(d / "result.json"))
    names = [p["name"] for p in r["parameters"] if p["std"] is not None][:4]
    J = np.random.default_rng(3).normal(size=(200, 4))
    J[:, 3] = J[:, 2] + 0.01 * J[:, 3]
    pd.DataFrame(np.linalg.inv(J.T @ J), index=names, columns=names).to_csv(d / "covariance.csv")
    _, pairs = report.correlations(pd.read_csv(d / "covariance.csv", index_col=0))
    assert [(a, b) for a, b, _ in pairs] == [(names[2], names[3])] and pairs[0][2] < -0.95
    dom = parse(open(report.write_report(str(d))).read())
    assert dom.tables["corr-table"][1][:2] == [names[2], names[3]]
    flagged = {row[0] for row in dom.tables["param-table"][1:] if "correlated" in row[-1]}
    assert flagged == {names[2], names[3]}


def test_residual_vectors_give_the_3d_plot(result_dir, tmp_path):
    """Residual vectors recomputed from the chain (same simulation, estimates from result.json); their norms
    must equal residuals.csv's errors, and with them in residuals.csv the page has the 3D figure."""
    from kinecal.models import load_robot
    from kinecal.studies.calibration import CalibrateOptions, load_data

    r = json.load(open(result_dir / "result.json"))
    cfg = CalibrateOptions(poses=20, holdout=10)
    chain = load_robot(cfg.robot, cfg.base_frame, cfg.tool_frame, cfg.model, cfg.markers, cfg.compliance)
    train, hold, _ = load_data(cfg, chain, log=lambda *a: None)
    x = np.array([p["estimate"] for p in r["parameters"]])
    cols = []
    for rows in (train, hold):
        T = chain.fk_many(rows.q, x)
        cols.append(np.hstack([rows.y[:, :3] * 1e3, (T[:, :3, 3] - rows.y[:, :3]) * 1e3]))
    V = np.vstack(cols)
    d = tmp_path / "with_vectors"
    shutil.copytree(result_dir, d)
    res = pd.read_csv(d / "residuals.csv")
    np.testing.assert_allclose(np.linalg.norm(V[:, 3:], axis=1), res["pos_mm_calibrated"], rtol=1e-6)
    for k, c in enumerate(report.VECTOR_COLUMNS):
        res[c] = V[:, k]
    res.to_csv(d / "residuals.csv", index=False)
    dom = parse(open(report.write_report(str(d), str(tmp_path / "r.html"))).read())
    assert "fig-3d" in dom.ids and "no-3d" not in dom.ids


# ------------------------------------------------------------------------------------------------ partial data
def test_partial_measure_calibrates_to_the_noise_and_fixes_the_unseen_tool_rotations(partial_dir):
    """x, y, z and rz only: the tool frame's rotations about x and y change nothing measured (noise-free data are
    fitted exactly along them), so they are fixed and named; the rest calibrates down to the noise."""
    r = json.load(open(partial_dir / "result.json"))
    assert r["success"] and r["n_observations"] == 4 * r["n_poses_train"]
    ident = {u["name"]: u for u in r["identifiability"]["unidentifiable"]}
    assert ident["tool.rx"]["reason"] == "unobserved" and ident["tool.rx"]["handled"] == "fixed"
    assert ident["tool.ry"]["confounded_with"] == ["tool.rz"] and ident["tool.ry"]["handled"] == "fixed"
    assert "tool.rz" not in ident
    noise = r["noise_estimate"]
    hold = r["metrics"]["holdout"]
    assert 0.8 < hold["pos_rms_mm"] / (math.sqrt(3) * noise["pos_mm"]) < 1.3  # three position components
    assert 0.8 < hold["rot_rms_deg"] / noise["rot_deg_per_axis"][2] < 1.3  # one rotation component, about z


def test_partial_measure_report_shows_the_predicted_accuracy_with_m_of_the_measured_components(partial_dir):
    """The prediction of the page against the formula computed here from the noise estimate, the rank and
    m = 4 scalar observations per training row (x, y, z, rz): 6 per row (a pose) or none at all must fail."""
    r = json.load(open(partial_dir / "result.json"))
    noise, rank, n = r["noise_estimate"], r["identifiability"]["rank"], r["n_poses_train"]
    m = 4 * n
    grow, shrink = math.sqrt(1 + rank / m), math.sqrt(1 - rank / m)
    pos_floor = math.sqrt(3) * noise["pos_mm"]
    rot_floor = noise["rot_deg_per_axis"][2]  # only the z axis is measured
    _, res, _ = report.load_result_dir(str(partial_dir))
    pred = report.predicted_accuracy(r, res)
    assert pred["m"] == m and pred["r"] == rank
    assert pred["pos_new_mm"] == pytest.approx(pos_floor * grow, rel=1e-12)
    assert pred["pos_train_mm"] == pytest.approx(pos_floor * shrink, rel=1e-12)
    assert pred["rot_new_deg"] == pytest.approx(rot_floor * grow, rel=1e-12)
    dom = parse(open(report.write_report(str(partial_dir))).read())
    assert "no-prediction" not in dom.ids
    rows = {row[0]: row for row in dom.tables["accuracy-table"][1:]}
    head = dom.tables["accuracy-table"][0]
    new, held = head.index("predicted new poses"), head.index("achieved held-out")
    assert rows["position RMS [mm]"][new] == report._f(pos_floor * grow)
    assert rows["rotation RMS [deg]"][new] == report._f(rot_floor * grow)
    assert rows["position RMS [mm]"][held] == report._f(r["metrics"]["holdout"]["pos_rms_mm"])
    assert 0.7 < r["metrics"]["holdout"]["pos_rms_mm"] / (pos_floor * grow) < 1.4
    html = open(partial_dir / "report.html").read()
    assert f"m = {m} scalar" in html and f"rank r = {rank}" in html
    # the unidentifiable tool rotations, read from the identifiability record
    status = status_of(dom)
    assert status["tool.rx"] == "fixed (not seen by the data)"
    assert status["tool.ry"] == "fixed (unidentifiable)"
    assert status["tool.rz"].startswith("absorbs ") and "tool.ry" in status["tool.rz"]


# ------------------------------------------------------------------------------------------------ structured fields
def test_what_absorbs_a_parameter_comes_from_the_identifiability_record_not_the_warnings(partial_dir, tmp_path):
    def edit(r):
        for u in r["identifiability"]["unidentifiable"]:
            if u["name"] == "tool.ry":
                u["confounded_with"] = ["elbow_joint.z"]
        r["warnings"] = ["tool.ry (with wrist_1_joint.x)"]  # text that a parser would have believed

    before = status_of(parse(open(report.write_report(str(partial_dir), str(tmp_path / "a.html"))).read()))
    assert before["elbow_joint.z"] == before["wrist_1_joint.x"] == "" and "tool.ry" in before["tool.rz"]
    d = edited_copy(partial_dir, tmp_path / "edited", edit)
    status = status_of(parse(open(report.write_report(str(d))).read()))
    assert status["elbow_joint.z"] == "absorbs tool.ry"
    assert "tool.ry" not in status["tool.rz"] and status["wrist_1_joint.x"] == ""


def test_robust_row_weights_and_prior_per_fold_are_read_from_their_fields(result_dir, tmp_path):
    n_train = json.load(open(result_dir / "result.json"))["n_poses_train"]

    def edit(r):
        weights = [1.0] * n_train
        weights[3], weights[7] = 0.2, 0.9
        r["robust"] = {"loss": "huber:2", "row_weights": [{"row": i, "weight": w} for i, w in enumerate(weights)]}
        r["loss"] = "l2"  # the old key disagrees: the robust record wins
        r["outliers"] = [{"row": 3, "weight": 0.2}]
        r["metrics"]["cv"] = {"frames_only": r["metrics"]["train_frames_only"], "calibrated": r["metrics"]["train"]}
        r["cv_folds"] = [{"fold": k, "rows": list(range(k, n_train, 2)), "prior": {"sd_mm": None, "sd_deg": None},
                          "frames_only": r["metrics"]["train_frames_only"], "calibrated": r["metrics"]["train"],
                          "success": True} for k in range(2)]
        r["prior"]["per_fold"] = [{"fold": k, "sd_mm": 0.25 * (k + 1), "sd_deg": 0.01} for k in range(2)]

    d = edited_copy(result_dir, tmp_path / "robust", edit)
    page = open(report.write_report(str(d))).read()
    dom = parse(page)
    assert (f"Robust loss <code>huber:2</code>: 1 training row(s) down-weighted below 0.5 (row weights of all "
            f"{n_train} training rows: lowest 0.200, 2 below 1)") in page
    assert dom.tables["outlier-table"][1] == ["3", "0.200"]
    folds = dom.tables["cv-folds"]
    sd = folds[0].index("prior sd [mm]")
    assert [row[sd] for row in folds[1:]] == ["0.250", "0.500"]


def test_provenance_is_at_the_bottom_with_the_file_checksums(result_dir, tmp_path):
    data = tmp_path / "data.csv"
    data.write_text("q1,x\n0,1\n")
    sha = hashlib.sha256(data.read_bytes()).hexdigest()
    r0 = json.load(open(result_dir / "result.json"))
    prov = r0["provenance"]
    assert prov["command"] == ["kinecal", "calibrate", "--poses", "20", "--holdout", "10", "--out", str(result_dir)]
    page = open(report.write_report(str(result_dir), str(tmp_path / "a.html"))).read()
    cells = dict(row for row in parse(page).tables["provenance-table"][1:])
    assert cells["kinecal version"] == prov["kinecal_version"] and cells["date (UTC)"] == prov["date"]
    assert cells["command"] == shlex.join(prov["command"])
    assert cells["data"] == "simulated (no data file)" and cells["robot"] == "'ur5' (a named robot, no file)"
    assert page.rindex('id="provenance"') > page.rindex("<figure")  # the last section

    def edit(r):
        r["provenance"]["files"] = {"data": {"path": str(data), "sha256": sha}, "robot": None}
        r["provenance"]["options"]["data"] = str(data)
        r["provenance"]["command"] = None
        r["provenance"]["config"] = {"path": "job.toml", "sha256": "ab" * 32}

    d = edited_copy(result_dir, tmp_path / "with_files", edit)
    cells = dict(row for row in parse(open(report.write_report(str(d))).read()).tables["provenance-table"][1:])
    assert cells["data"] == f"{data} (sha256 {sha})"
    assert cells["config file"] == f"job.toml (sha256 {'ab' * 32})" and cells["command"] == "-"


def test_an_older_result_without_the_new_fields_still_gives_a_report(partial_dir, tmp_path):
    """result.json of kinecal < 0.2.0: no identifiability record, n_observations, robust, per-fold prior or
    provenance. The sections that need them are left out or say so; m falls back to rows x measured components."""
    new = ("kinecal_version", "provenance", "identifiability", "n_observations", "robust", "cv_rows")

    def edit(r):
        for k in new:
            r.pop(k, None)
        r["prior"].pop("per_fold", None)

    d = edited_copy(partial_dir, tmp_path / "old", edit)
    r, res, _ = report.load_result_dir(str(d))
    assert not any(k in r for k in new)
    pred = report.predicted_accuracy(r, res)
    assert pred["m"] == 4 * r["n_poses_train"] and pred["r"] == r["rank"]
    dom = parse(open(report.write_report(str(d))).read())
    assert "no-provenance" in dom.ids and "provenance-table" not in dom.tables and "accuracy-table" in dom.tables
    status = status_of(dom)
    assert status["tool.rx"] == "fixed (unidentifiable)"  # from the old name lists: no reason, no partners
    assert not any("absorbs" in v for v in status.values())


# ------------------------------------------------------------------------------------------------ bad input
def test_not_a_result_directory_is_a_clear_error(result_dir, tmp_path, capsys):
    with pytest.raises(report.ReportError, match="result.json"):
        report.write_report(str(tmp_path))
    with pytest.raises(report.ReportError, match="does not exist"):
        report.write_report(str(tmp_path / "nowhere"))
    d = tmp_path / "partial"
    shutil.copytree(result_dir, d)
    os.remove(d / "residuals.csv")
    if (d / "report.html").exists():  # the module's report of result_dir
        os.remove(d / "report.html")
    with pytest.raises(report.ReportError, match="residuals.csv is missing"):
        report.write_report(str(d))
    shutil.copy(result_dir / "residuals.csv", d / "residuals.csv")
    (d / "result.json").write_text('{"metrics": ')
    with pytest.raises(report.ReportError, match="result.json: not readable as JSON"):
        report.write_report(str(d))
    (d / "result.json").write_text('{"metrics": {}}')
    with pytest.raises(report.ReportError, match="missing key"):
        report.write_report(str(d))
    assert not (d / "report.html").exists() and not any(p.name.startswith(".report-") for p in d.iterdir())
    assert issubclass(report.ReportError, ValueError)
    # the command: one line on stderr, exit code 2
    assert report.run(Namespace(dir=str(tmp_path), out=None)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "result.json" in err


# ------------------------------------------------------------------------------------------------ the answer first
@pytest.fixture(scope="module")
def ur10_cv_dir(tmp_path_factory):
    """The real UR10 data set, 5-fold cross-validation, with an exported URDF (a file the page links to)."""
    out = tmp_path_factory.mktemp("ur10cv")
    real = os.path.join(os.path.dirname(__file__), "..", "studies", "data", "real", "ur10")
    assert main(["calibrate", "--robot", os.path.join(real, "ur10_robot.urdf"), "--data",
                 os.path.join(real, "ur10_handeye_23.csv"), "--base-frame", "universe", "--tool-frame",
                 "wrist_3_link", "--measure", "pose", "--cv", "5", "--export-urdf", str(out / "exported" / "c.urdf"),
                 "--out", str(out / "res")]) == 0
    return out / "res"


def _text(html_fragment):
    class T(HTMLParser):
        def __init__(self):
            super().__init__()
            self.out = []

        def handle_data(self, d):
            self.out.append(d)

    t = T()
    t.feed(html_fragment)
    return "".join(t.out)


def _element(page, elem_id):
    """The outer HTML of the element with this id (no nesting of the same tag inside it)."""
    start = page.index(f'id="{elem_id}"')
    start = page.rindex("<", 0, start)
    tag = re.match(r"<(\w+)", page[start:]).group(1)
    return page[start:page.index(f"</{tag}>", start) + len(tag) + 3]


def test_the_first_screen_answers_how_good_the_robot_is_now(ur10_cv_dir, tmp_path, chromium):
    """Cross-validated accuracy before and after in the first sentence, the figure under it, and both within the
    first 1000 px of a 1200 px wide window (screenshot); everything else comes after."""
    from matplotlib.image import imread

    r = json.load(open(ur10_cv_dir / "result.json"))
    path = report.write_report(str(ur10_cv_dir))
    page = open(path).read()
    dom = parse(page)
    order = [i for i in dom.order if i in ("headline", "fig-answer", "error-table", "rows", "row-table",
                                          "parameters", "param-table", "diagnostics", "files", "provenance")]
    assert order == ["headline", "fig-answer", "error-table", "rows", "row-table", "parameters", "param-table",
                     "diagnostics", "files", "provenance"]
    text = _text(_element(page, "headline"))
    cv = r["metrics"]["cv"]
    assert "5-fold cross-validation" in text
    for key, unit in (("pos_rms_mm", " mm"), ("rot_rms_deg", "°")):
        assert (f"{report._f(cv['frames_only'][key], 3)}{unit} → {report._f(cv['calibrated'][key], 3)}{unit}"
                in text)
    before, after = cv["frames_only"]["pos_rms_mm"], cv["calibrated"]["pos_rms_mm"]
    assert f"{100 * (1 - after / before):.0f} % smaller" in text
    # the screen: the calibrated bars of the answer figure (#1f77b4 at alpha 0.8 on white) are on it
    png = tmp_path / "first_screen.png"
    proc = browse(chromium, f"--screenshot={png}", "--window-size=1200,1000", "file://" + os.path.abspath(path))
    assert png.exists(), proc.stderr[-2000:]
    img = imread(str(png))[..., :3]
    bar = 0.8 * np.array([0x1f, 0x77, 0xb4]) / 255 + 0.2
    on_screen = np.all(np.abs(img - bar) < 0.03, axis=2)
    assert on_screen.sum() > 3000, f"{on_screen.sum()} pixels of the calibrated bars on the first screen"
    shutil.copy(png, ur10_cv_dir / "report_first_screen.png")  # for a human to look at


def test_the_headline_says_which_rows_it_is_measured_on(result_dir, tmp_path):
    """Simulated held-out rows: nominal -> calibrated on them; no held-out rows and no CV: training only, said so;
    a calibration that predicts worse than the nominal model: said so, in red."""
    r = json.load(open(result_dir / "result.json"))
    text = _text(_element(open(report.write_report(str(result_dir), str(tmp_path / "a.html"))).read(), "headline"))
    m = r["metrics"]
    assert f"{r['n_poses_holdout']} rows not used in the fit" in text
    assert (f"{report._f(m['nominal']['pos_rms_mm'], 3)} mm → {report._f(m['holdout']['pos_rms_mm'], 3)} mm"
            in text)
    assert f"{m['nominal']['pos_rms_mm'] / m['holdout']['pos_rms_mm']:.3g}× smaller" in text

    training = json.loads(json.dumps(r))
    training["metrics"]["holdout"] = training["metrics"]["nominal"] = None
    head = report.headline_html(training, pose=True)
    assert 'class="note headline"' in head and "Training accuracy only" in _text(head)
    assert f"{report._f(m['train']['pos_rms_mm'], 3)} mm" in _text(head)
    _, res, _ = report.load_result_dir(str(result_dir))
    assert report.held_out_rows(training, res[res["set"] == "train"], None) == (None, None)

    worse = json.loads(json.dumps(r))
    worse["metrics"]["holdout"] = {"pos_rms_mm": 2 * m["nominal"]["pos_rms_mm"], "rot_rms_deg": None}
    head = report.headline_html(worse, pose=True)
    assert 'class="bad headline"' in head and "100 % larger" in _text(head) and "worse" in _text(head)


def test_per_row_held_out_errors_are_residuals_cv(ur10_cv_dir):
    """The per-row table is residuals_cv.csv, largest calibrated position error first, folds counted from 1; its
    pooled RMS is the cross-validated metric of result.json (two records of one computation)."""
    r = json.load(open(ur10_cv_dir / "result.json"))
    cvr = pd.read_csv(ur10_cv_dir / "residuals_cv.csv")
    assert np.sqrt(np.mean(cvr.pos_mm_calibrated ** 2)) == pytest.approx(r["metrics"]["cv"]["calibrated"]["pos_rms_mm"],
                                                                         rel=1e-9)
    dom = parse(open(report.write_report(str(ur10_cv_dir))).read())
    table = dom.tables["row-table"]
    head = table[0]
    expect = cvr.sort_values("pos_mm_calibrated", ascending=False, kind="stable")
    assert len(table) - 1 == len(cvr) == 23
    assert [int(t[0]) for t in table[1:]] == expect.row.tolist()
    assert [int(t[head.index("fold")]) for t in table[1:]] == (expect.fold + 1).tolist()
    col = head.index("position calibrated [mm]")
    assert [t[col] for t in table[1:]] == [report._f(v) for v in expect.pos_mm_calibrated]
    weights = {w["row"]: w["weight"] for w in r["robust"]["row_weights"]}
    wcol = head.index("robust weight (final fit)")
    assert [t[wcol] for t in table[1:]] == [report._f(weights[i], 3) for i in expect.row]
    assert "fig-held-out-rows" in dom.ids


def test_unidentifiable_parameters_are_listed_once(ur10_cv_dir):
    r = json.load(open(ur10_cv_dir / "result.json"))
    page = open(report.write_report(str(ur10_cv_dir))).read()
    unid = [u["name"] for u in r["identifiability"]["unidentifiable"]]
    assert len(unid) == 18
    listed = _text(_element(page, "unidentifiable"))
    assert all(n in listed for n in unid) and "18, set by the prior alone" in listed
    prior_only = [n["message"] for n in r["notices"] if n["kind"] == "prior_only"]
    assert prior_only and not any(html_escape(msg) in page for msg in prior_only)  # not a second time as a warning


def html_escape(text):
    import html

    return html.escape(text)


def test_the_prior_grid_is_in_mm_and_degrees_whatever_its_shape(result_dir, tmp_path):
    """Today's {width: score} (s mm on lengths, s mrad on angles) and a two-dimensional grid of records with a
    column the report does not know: angles shown in deg (1 mrad = 0.0573 deg), the best score marked."""
    head, rows = report.prior_grid({"cv_scores": {"0.3": 5.0, "1.0": 2.0, "3.0": 4.0}})
    assert head[:3] == ["prior sd, lengths [mm]", "prior sd, angles [deg]", "CV score (normalised squared error)"]
    assert [row[1] for row in rows] == [report._f(math.degrees(s * 1e-3), 3) for s in (0.3, 1.0, 3.0)]
    assert [row[-1] for row in rows] == ["", "chosen", ""]

    def two_d(d):
        d["prior"].update(mode="auto", cv_scores=[
            {"sd_mm": 1.0, "sd_mrad": 0.3, "score": 3.0, "inner_fits": 25},
            {"sd_mm": 1.0, "sd_mrad": 3.0, "score": 1.5, "inner_fits": 25},
            {"sd_mm": 10.0, "sd_mrad": 3.0, "score": 2.5, "inner_fits": 25}])

    page = open(report.write_report(str(edited_copy(result_dir, tmp_path / "two_d", two_d)))).read()
    t = parse(page).tables["prior-scores"]
    assert t[0] == ["prior sd, lengths [mm]", "prior sd, angles [deg]", "CV score (normalised squared error)",
                    "inner_fits", ""]
    assert [row[:2] for row in t[1:]] == [["1.00", report._f(math.degrees(3e-4), 3)],
                                         ["1.00", report._f(math.degrees(3e-3), 3)],
                                         ["10.0", report._f(math.degrees(3e-3), 3)]]
    assert [row[-1] for row in t[1:]] == ["", "chosen", ""] and [row[3] for row in t[1:]] == ["25"] * 3
    assert "mrad" not in _text(page)
    # a grid as records under its own key, one marked chosen by the calibration itself
    head, rows = report.prior_grid({"grid": [{"sd_m": 1e-3, "sd_rad": 1e-3, "score": 1.0},
                                             {"sd_m": 3e-3, "sd_rad": 1e-3, "score": 2.0, "chosen": True}]})
    assert head[:2] == ["prior sd, lengths [mm]", "prior sd, angles [deg]"]
    assert rows[1][:2] == ["3.00", report._f(math.degrees(1e-3), 3)] and [r[-1] for r in rows] == ["", "chosen"]


def test_log_axes_where_errors_span_decades_and_the_3d_view_on_equal_axes(result_dir, ur10_cv_dir):
    """Simulated: frames-only 6 mm against calibrated 0.03 mm, a log axis; the real UR10's positions (1-8 mm per
    row), a linear one (its per-row rotation errors, 0.02-1.2 deg, span more than 30x: log). The 3D view: the same
    length per mm along x, y and z."""
    from kinecal.studies.style import plt

    for d, scales in ((result_dir, ["log", "log"]), (ur10_cv_dir, ["linear", None])):
        r, res, _ = report.load_result_dir(str(d))
        fig = report.accuracy_figure(r, res, report.load_cv_rows(str(d), r), "t", png=False)
        got = [ax.get_yscale() for ax in fig.axes]
        assert [g if want else None for g, want in zip(got, scales)] == scales
        plt().close(fig)
    _, res, _ = report.load_result_dir(str(ur10_cv_dir))
    fig = report.vector_figure(res, "t", png=False)
    ax = fig.axes[0]
    spans = [hi - lo for lo, hi in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())]
    assert spans == pytest.approx([spans[0]] * 3, rel=1e-9)
    assert ax.get_box_aspect() == pytest.approx(ax.get_box_aspect()[0] * np.ones(3), rel=1e-6)
    P = res[["x_mm", "y_mm", "z_mm"]].to_numpy()
    assert spans[0] >= np.ptp(P, axis=0).max()  # the whole workspace is in view
    plt().close(fig)


def test_the_links_reach_the_files_from_wherever_the_page_is_written(ur10_cv_dir, tmp_path):
    elsewhere = tmp_path / "pages" / "deep"
    elsewhere.mkdir(parents=True)
    path = report.write_report(str(ur10_cv_dir), str(elsewhere / "r.html"))
    links = parse(open(path).read()).links
    targets = {os.path.realpath(os.path.join(elsewhere, unquote(h))) for h in links}
    for name in ("result.json", "parameters.csv", "covariance.csv", "residuals.csv", "residuals_cv.csv",
                 "residuals.png"):
        assert os.path.realpath(ur10_cv_dir / name) in targets, name
    assert os.path.realpath(ur10_cv_dir.parent / "exported" / "c.urdf") in targets  # the exported URDF
    assert all(os.path.isfile(t) for t in targets)
