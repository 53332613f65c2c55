"""The run report in a real browser: headless Chromium loads ``report.html``, every image loads,
nothing is logged as an error, and fig. 9, fig. 10, the loops table and Table I are on the
first screen of a laptop (1440 x 900); a screenshot is saved.

The report is written the demo's way (:func:`dslam.eval.report.write_report_html` on
:func:`evaluate_run` of ``test_eval_report``'s run files, with the demo's figures) unless
``DSLAM_REPORT`` names a real one (``dslam demo``'s ``OUT/report.html``).
``DSLAM_SCREENSHOT`` (a ``.png`` path) keeps a copy of the screenshot. Chromium: Debian's
``chromium`` (``apt-get install chromium``); the test skips, saying so, where there is none.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from test_eval_report import run_files  # noqa: F401 - the fixture

CHROMIUM = next((path for path in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if path), None)
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (Debian: apt-get install chromium)")

#: A laptop's screen, CSS pixels.
SCREEN = (1440, 900)

#: Put first in <head>: every error event (scripts, failed loads) and console.error call, kept.
CATCH = """<script>
window.__errors = [];
window.addEventListener("error", e => window.__errors.push(e.message || ("failed to load " + (e.target && e.target.src))), true);
const consoleError = console.error;
console.error = (...args) => { window.__errors.push(args.join(" ")); consoleError(...args); };
</script>"""

#: Run in the page after it loaded: the images, the errors, where the four parts of the glance are.
PROBE = """<script>
window.addEventListener("load", () => {
  const images = [...document.images].map(i => ({src: i.getAttribute("src"), ok: i.complete && i.naturalWidth > 0,
                                                  width: i.naturalWidth}));
  const box = el => { if (!el) return null; const r = el.getBoundingClientRect();
                      return {top: r.top, bottom: r.bottom, left: r.left, right: r.right}; };
  const figures = [...document.querySelectorAll("#glance figure")].map(f => ({
      caption: f.querySelector("figcaption").textContent, box: box(f.querySelector("img"))}));
  const font = parseFloat(getComputedStyle(document.querySelector("#glance-loops td") || document.body).fontSize);
  const result = {images, figures, errors: window.__errors, loops: box(document.querySelector("#glance-loops table")),
                  table1: box(document.querySelector("#glance-table1 table")), table_font_px: font,
                  width: document.documentElement.clientWidth};
  const out = document.createElement("pre"); out.id = "probe"; out.textContent = JSON.stringify(result);
  document.body.appendChild(out);
});
</script>"""


def chromium(user_data: Path, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Headless Chromium with nothing that talks to the network, a fresh profile, console to stderr."""
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--hide-scrollbars", f"--user-data-dir={user_data}", "--enable-logging=stderr", "--v=0",
               f"--window-size={SCREEN[0]},{SCREEN[1]}", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)


def probed(page: Path, html: str, user_data: Path) -> tuple[dict, str]:
    """Load ``html`` (written to ``page``, beside the report so that its images resolve) with the
    catcher and the probe; returns the probe's result and Chromium's stderr."""
    page.write_text(html.replace("<head>", "<head>" + CATCH, 1).replace("</body>", PROBE + "</body>"))
    try:
        dumped = chromium(user_data, "--virtual-time-budget=10000", "--dump-dom", page.as_uri())
    finally:
        page.unlink()
    assert dumped.returncode == 0, dumped.stderr[-2000:]
    match = re.search(r'<pre id="probe">(.*?)</pre>', dumped.stdout, re.S)
    assert match, "the probe did not run: " + dumped.stdout[-500:]
    text = match.group(1).replace("&quot;", '"').replace("&lt;", "<").replace("&gt;", ">").replace("&amp;", "&")
    return json.loads(text), dumped.stderr


def page_errors(stderr: str) -> list[str]:
    """What the page logged as an error: console messages, failed loads (not Chromium's own chatter)."""
    return [line for line in stderr.splitlines()
            if "CONSOLE" in line or "Failed to load resource" in line or "net::ERR_" in line]


@pytest.fixture(scope="module")
def report(run_files, tmp_path_factory) -> Path:  # noqa: F811 - the imported fixture
    given = os.environ.get("DSLAM_REPORT")
    if given:
        path = Path(given)
        if not path.is_file():
            pytest.fail(f"DSLAM_REPORT={given}: no such file")
        return path
    from dslam.eval.report import (evaluate_run, run_metrics, save_merged_map_figure, save_single_robot_figure,
                                   save_traffic_figure, write_report_html)
    from dslam.data.trajectory import read_kitti_poses

    out = tmp_path_factory.mktemp("report")
    evaluation = evaluate_run(run_files)
    odometry = {r.robot: read_kitti_poses(r.agent_dir / "odometry.txt").poses for r in run_files.robots}
    figures = {  # the demo's captions (dslam.demo._write_figures)
        "Fig. 9: merged map of all robots with ground truth and inter-robot loops":
            save_merged_map_figure(out / "fig9_merged_map.png", evaluation).name,
        "Fig. 10: traffic over time by message type": save_traffic_figure(out / "fig10_traffic.png", evaluation.traffic).name,
        "Each robot's raw VO, aligned on its own": save_single_robot_figure(out / "single_robot_vo.png", evaluation,
                                                                            odometry).name,
    }
    return write_report_html(out / "report.html", run_metrics(evaluation), figures)


def test_the_report_loads_in_chromium_with_every_image_and_the_glance_on_one_screen(report, tmp_path):
    text = report.read_text()
    assert "<head>" in text and "</body>" in text
    result, stderr = probed(report.with_name(f".probe_{os.getpid()}.html"), text, tmp_path / "profile-dom")
    assert result["errors"] == [] and page_errors(stderr) == []
    images = result["images"]
    assert len(images) >= 3 and all(image["ok"] for image in images), [i for i in images if not i["ok"]]
    # the glance: fig. 9 and fig. 10 side by side, the loops table and Table I under them, all on the first screen
    captions = [figure["caption"][:7] for figure in result["figures"]]
    assert captions == ["Fig. 9:", "Fig. 10"]
    fig9, fig10 = (figure["box"] for figure in result["figures"])
    assert fig9["right"] <= fig10["left"] and abs(fig9["top"] - fig10["top"]) < 5
    for name in ("loops", "table1"):
        part = result[name]
        assert part is not None, name
        assert part["top"] < SCREEN[1] and part["top"] >= max(fig9["bottom"], fig10["bottom"]) - 1, (name, part)
    assert max(fig9["bottom"], fig10["bottom"]) < SCREEN[1] and result["table_font_px"] >= 12
    assert result["width"] <= SCREEN[0]

    shot = tmp_path / "report.png"
    taken = chromium(tmp_path / "profile-shot", f"--screenshot={shot}", report.as_uri())
    assert taken.returncode == 0 and shot.is_file(), taken.stderr[-2000:]
    assert page_errors(taken.stderr) == []
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
    keep = os.environ.get("DSLAM_SCREENSHOT")
    if keep:
        shutil.copyfile(shot, keep)


def test_a_missing_image_is_caught(report, tmp_path):
    """The check can fail: the same page with one image that is not there."""
    html = report.read_text().replace("</body>", '<img src="no_such_figure.png"><script>console.error("boom")</script></body>')
    result, stderr = probed(report.with_name(f".broken_{os.getpid()}.html"), html, tmp_path / "profile")
    assert [image["src"] for image in result["images"] if not image["ok"]] == ["no_such_figure.png"]
    assert any("no_such_figure.png" in error for error in result["errors"]) and "boom" in result["errors"]
    assert any("boom" in line for line in page_errors(stderr))
