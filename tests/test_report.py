"""The HTML report: self-contained, every image renders in a real browser (headless Debian Chromium, installed here
when missing), and the check itself catches a broken image."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from graphfuse import study, summary
from graphfuse.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "study_tiny.toml"
CHROMIUM = Path("/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--virtual-time-budget=20000"]
# Appended to a copy of the report: after load, write what every <img> decoded to into the DOM.
CHECK = """<script>window.addEventListener('load', function () {
  var imgs = Array.from(document.images);
  var out = {n: imgs.length, bad: imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); })
                                     .map(function (i) { return i.alt; }),
             widths: imgs.map(function (i) { return i.naturalWidth; })};
  var pre = document.createElement('pre'); pre.id = 'imgcheck'; pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});</script>"""


@pytest.fixture(scope="module")
def chromium() -> Path:
    if not CHROMIUM.exists():
        if os.geteuid() != 0:
            pytest.fail(f"{CHROMIUM} is missing and installing it needs root: run "
                        f"`apt-get update && apt-get install -y chromium` as root")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium"]):
            r = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if r.returncode != 0:
                pytest.fail(f"installing Chromium failed: `{' '.join(cmd)}` exited {r.returncode}:\n"
                            f"{r.stderr[-2000:]}")
        if not CHROMIUM.exists():
            pytest.fail(f"apt-get installed chromium but {CHROMIUM} is still missing")
    return CHROMIUM


def image_check(browser: Path, page: Path, tmp: Path) -> dict:
    probe = page.with_name(page.stem + ".check.html")
    probe.write_text(page.read_text().replace("</body>", CHECK + "</body>"))
    profile = tmp / f"profile-{page.stem}"
    r = subprocess.run([str(browser), *FLAGS, f"--user-data-dir={profile}", "--dump-dom", probe.as_uri()],
                       capture_output=True, text=True, timeout=300)
    m = re.search(r'<pre id="imgcheck">(.*?)</pre>', r.stdout, re.S)
    assert m, f"Chromium did not run the check (exit {r.returncode}): {r.stderr[-2000:]}"
    return json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    plan = study.plan_study(study.load_study(TINY), root)
    plan = dataclasses.replace(plan, jobs=[j for j in plan.jobs if j.fault in ("nominal", "imu_dropout_10s")])
    study.write_plan(plan)
    res = study.run_plan(plan, workers=2)
    assert not res.failed, res.failed
    summary.write_summary(plan.results_dir)
    assert main(["report", str(plan.results_dir)]) == 0
    return plan.results_dir / "report.html"


def test_report_is_self_contained_with_every_plot(report):
    text = report.read_text()
    srcs = re.findall(r'<img [^>]*src="([^"]*)"', text)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert not re.search(r'(src|href)="(https?:|//|file:)', text)
    # two sections (nominal, dropout) x trajectories, errors with NEES, innovations with NIS, gyro bias
    assert len(srcs) == 8
    for title in ("trajectories", "errors", "innovations", "gyro bias"):
        assert text.count(f'{title}"') == 2, title
    full = text[text.index("id='all-numbers'"):]
    assert "<table>" in full and full.count("<tr>") == 3      # header + 2 rows
    assert "dropout windows / kidnaps (s from bag start): 12.0–22.0" in text


def test_report_leads_with_findings_whose_numbers_are_the_summary_rows(report):
    text = report.read_text()
    order = [text.index(mark) for mark in ("id='findings'", "class='matrix'", "id='contents'",
                                           "id='straight_turn_straight-nominal'", "id='all-numbers'")]
    assert order == sorted(order), order
    rows = {(r["fault"], r["estimator"]): r for r in json.loads((report.parent / "summary.json").read_text())["rows"]}
    cells = re.findall(r"data-ate='([^']*)' data-ratio='([^']*)' data-case='([^']*)' data-estimator='([^']*)'", text)
    assert len(cells) == len(rows) == 2
    for ate, ratio, case, est in cells:
        assert float(ate) == pytest.approx(rows[(case, est)]["ate_m"], rel=1e-12)
        assert float(ratio) == pytest.approx(rows[(case, est)]["ate_m"] / rows[("nominal", est)]["ate_m"], rel=1e-12)
    for case in ("nominal", "imu_dropout_10s"):         # the table of contents links every case
        assert f"<a href='#straight_turn_straight-{case}'>" in text[order[2]:order[3]]
    md = (report.parent / "summary.md").read_text()
    assert md.index("## Findings") < md.index("## All numbers")


def test_every_image_renders_in_chromium(report, chromium, tmp_path):
    n_img = len(re.findall(r"<img ", report.read_text()))
    got = image_check(chromium, report, tmp_path)
    assert got["n"] == n_img > 0
    assert got["bad"] == [], got
    assert all(w > 100 for w in got["widths"])


def test_the_browser_check_catches_a_broken_image(report, chromium, tmp_path):
    broken = tmp_path / "broken.html"
    text = report.read_text()
    i = text.index("data:image/png;base64,") + len("data:image/png;base64,")
    broken.write_text(text[:i] + "AAAA" + text[i + 200:])      # corrupt the first PNG
    got = image_check(chromium, broken, tmp_path)
    assert len(got["bad"]) == 1 and got["n"] == len(re.findall(r"<img ", text))


def test_report_command_names_a_missing_study(tmp_path, capsys):
    assert main(["report", "nothing-here", "--results", str(tmp_path)]) != 0
    assert "no results for study 'nothing-here'" in capsys.readouterr().err


# ---- the figures themselves: no empty panels, the bias panel zoomed on the truth, the page small

def _case_jobs(results_dir: Path, fault: str) -> list:
    from graphfuse.report.figures import JobData
    rows = [r for r in json.loads((results_dir / "summary.json").read_text())["rows"] if r["fault"] == fault]
    return [j for j in (JobData(results_dir / r["dir"], r) for r in rows) if j.ok]


def _fake_job(name: str, sensors: dict, bias=None, truth_bias=5e-3):
    """A JobData without files: states, innovations per sensor ({topic: variable names}), a gyro-z bias
    estimate (rad/s per state, with its sigma) and the truth; 100 s at 10 Hz."""
    import numpy as np
    from graphfuse.estimate_log import EstimateLog, InnovationTable, StateTable
    from graphfuse.report.figures import JobData
    n = 1001
    t = np.arange(n, dtype=np.int64) * 100_000_000
    pose = np.zeros((n, 6))
    pose[:, 0] = np.linspace(0, 10, n)
    b = np.full((n, 6), np.nan)
    bc = np.full((n, 6, 6), np.nan)
    if bias is not None:
        b[:, 5], bc[:, 5, 5] = bias[0], bias[1] ** 2
    states = StateTable(t, pose, np.tile(np.eye(6) * 1e-2, (n, 1, 1)), np.zeros((n, 6)), np.zeros((n, 6, 6)), b, bc)
    rows = [(s, v) for s, v in sensors.items() for _ in range(n)]
    m = len(rows)
    rng = np.random.default_rng(0)
    inn = InnovationTable(np.tile(t, len(sensors)), np.array([r[0] for r in rows]),
                          np.array([",".join(r[1]) for r in rows]), rng.normal(size=(m, 3)) * 0.1,
                          np.tile(np.eye(3) * 0.01, (m, 1, 1)), np.full(m, 3), rng.chisquare(3, m),
                          np.ones(m, bool))
    job = JobData.__new__(JobData)
    job.folder, job.row, job.start_ns, job.windows = None, {"estimator": name}, 0, [[40.0, 50.0]]
    job.metrics = {"status": "ok"}
    job._log = EstimateLog(name, "odom", "base_link", states, inn, None, None, {})
    err = np.zeros((n, 6))
    err[:, 0] = 0.1 * np.sin(np.arange(n) / 50)
    job._series = {"truth.t": t, "truth.pose": pose - err, "online.t": t, "online.err": err,
                   "online.sigma": np.full((n, 6), 0.05), "online.nees": rng.chisquare(3, n),
                   "truth.gyro_bias.t": t, "truth.gyro_bias": np.tile([0, 0, truth_bias], (n, 1))}
    return job


def _data_panels(fig) -> list:
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def _has_data(ax) -> bool:
    from matplotlib.collections import LineCollection, PathCollection
    return any(len(ln.get_xdata()) > 2 for ln in ax.lines) or \
        any(isinstance(c, (LineCollection, PathCollection)) for c in ax.collections)


def _nothing_cut(fig) -> None:
    """Every panel (its title, tick labels, axis labels, legend, notes) and every figure legend and label lies
    inside the figure: no label is cut off at the edge."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    w, h = fig.bbox.width, fig.bbox.height
    boxes = [(ax.get_label() or ax.get_title(), ax.get_tightbbox(r)) for ax in fig.axes]
    boxes += [("legend", lg.get_window_extent(r)) for lg in fig.legends]
    boxes += [(t.get_text()[:30], t.get_window_extent(r)) for t in fig.texts if t.get_text()]
    for name, bb in boxes:
        assert bb.x0 >= -1 and bb.y0 >= -1 and bb.x1 <= w + 1 and bb.y1 <= h + 1, (name, bb, w, h)


def _text_boxes(ax, r) -> list:
    """(text, window box) of what a panel writes: titles, axis labels, notes, legend and the tick labels it draws
    (those along its side: the others lie outside the view and are not drawn)."""
    from matplotlib.text import Text
    texts = [c for c in ax.get_children() if isinstance(c, Text)] + [ax.xaxis.label, ax.yaxis.label]
    out = [(t.get_text(), t.get_window_extent(r)) for t in texts if t.get_visible() and t.get_text()]
    for axis, lo, hi, mid in ((ax.xaxis, ax.bbox.x0, ax.bbox.x1, lambda b: 0.5 * (b.x0 + b.x1)),
                              (ax.yaxis, ax.bbox.y0, ax.bbox.y1, lambda b: 0.5 * (b.y0 + b.y1))):
        for t in axis.get_ticklabels() + axis.get_ticklabels(minor=True):
            if t.get_visible() and t.get_text():
                bb = t.get_window_extent(r)
                if lo - 1 <= mid(bb) <= hi + 1:
                    out.append((t.get_text(), bb))
    if ax.get_legend():
        out.append(("legend", ax.get_legend().get_window_extent(r)))
    return out


def _nothing_overlaps(fig) -> None:
    """No text of a panel lies on another panel or on another panel's texts, and the figure legend and notes lie
    on no panel and no panel's text: the fixed layout leaves room for every label."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()

    def hit(a, b):
        return a.x0 < b.x1 - 0.5 and b.x0 < a.x1 - 0.5 and a.y0 < b.y1 - 0.5 and b.y0 < a.y1 - 0.5
    panels = [(ax, _text_boxes(ax, r)) for ax in fig.axes]
    figure = [("legend", lg.get_window_extent(r)) for lg in fig.legends]
    figure += [(t.get_text()[:30], t.get_window_extent(r)) for t in fig.texts if t.get_text()]
    for i, (ax, texts) in enumerate(panels):
        for name, bb in texts:
            for j, (other, others) in enumerate(panels):
                if j != i:
                    assert not hit(bb, other.bbox), (name, ax.get_title(), "on the panel", other.get_title())
                    assert not any(hit(bb, b2) for _, b2 in others), (name, ax.get_title(), other.get_title())
        for name, bb in figure:
            assert not hit(bb, ax.bbox) and not any(hit(bb, b2) for _, b2 in texts), (name, ax.get_title())


def test_innovation_and_nis_panels_only_for_the_sensors_an_estimator_has():
    from graphfuse.report.figures import draw_innovations
    jobs = [_fake_job("a", {"/imu/data": ["vyaw", "_", "_"], "/wheel/odom": ["vx", "vy", "vyaw"]}),
            _fake_job("b", {"/wheel/odom": ["vx", "vy", "vyaw"]}),
            _fake_job("c", {})]
    fig = draw_innovations(jobs)
    panels = _data_panels(fig)
    assert len(panels) == 2 * 3            # (a, imu), (a, wheel), (b, wheel): innovations + NIS each
    assert all(_has_data(ax) for ax in panels)
    assert not any(" c " in ax.get_title() or ax.get_title().startswith("c ") for ax in panels)
    _nothing_cut(fig)
    _nothing_overlaps(fig)


def test_trajectory_small_multiples_with_the_legend_outside_the_data():
    from graphfuse.report.figures import draw_trajectory
    jobs = [_fake_job(f"e{i}", {}) for i in range(5)]
    fig = draw_trajectory(jobs)
    panels = _data_panels(fig)
    assert len(panels) == 5 and all(_has_data(ax) for ax in panels)
    assert all(ax.get_legend() is None for ax in panels) and fig.legends        # one figure legend, outside
    assert any(ax.get_label() == "<colorbar>" for ax in fig.axes)
    _nothing_cut(fig)
    _nothing_overlaps(fig)


def test_bias_panel_is_zoomed_on_the_truth_and_marks_a_runaway_estimate():
    import numpy as np
    from graphfuse.report.figures import bias_window, draw_bias
    n = 1001
    settle = 5e-3 * (1 - np.exp(-np.arange(n) / 100.0))         # 0 -> truth over ~10 s
    good = _fake_job("good", {}, bias=(settle, np.full(n, 0.7e-3)))
    away = _fake_job("away", {}, bias=(np.linspace(5e-3, -0.3, n), np.full(n, 0.7e-3)))      # runs to -300
    none = _fake_job("none", {})
    fig = draw_bias([good, away, none])
    panels = _data_panels(fig)
    assert len(panels) == 2                 # only the estimators with a bias state
    for ax in panels:
        lo, hi = ax.get_ylim()
        assert lo < 5.0 < hi                                     # the truth, in mrad/s
        assert hi - lo < 2 * max(8 * 0.7, 2 * 5.0, 2.0) * 1.2     # a few sigma, not +-300
        assert "mrad/s" in (ax.get_ylabel() or panels[0].get_ylabel())
    lo, hi = panels[0].get_ylim()
    assert lo < 0.5 and hi > 5 + 2.8                             # the start-up transient and the settled band
    assert any("leaves below" in t.get_text() for t in panels[1].texts)
    _nothing_cut(fig)
    _nothing_overlaps(fig)
    lo, hi, settled = bias_window(np.full(10, 5.0), np.full(10, 5.0), np.full(10, 0.7))
    assert settled == 0.7 and lo < 5 - 4 * 0.7 and hi > 5 + 4 * 0.7 and hi - lo < 8 * 0.7 * 1.2


def test_no_figure_of_the_report_has_an_empty_panel(report):
    from graphfuse.report import figures
    for fault in ("nominal", "imu_dropout_10s"):
        jobs = _case_jobs(report.parent, fault)
        for draw in (figures.draw_trajectory, figures.draw_errors, figures.draw_innovations, figures.draw_bias):
            fig = draw(jobs)
            assert fig is not None, (fault, draw.__name__)
            assert all(_has_data(ax) for ax in _data_panels(fig)), (fault, draw.__name__)
            _nothing_cut(fig)
            _nothing_overlaps(fig)
