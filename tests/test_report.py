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
    # two sections (nominal, dropout) x trajectory, error, NEES/NIS, innovations, bias
    assert len(srcs) == 10
    for title in ("trajectories", "errors", "NEES and NIS", "innovations", "gyro bias"):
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
