"""`nmpc report`: figures, metrics.json, the offline HTML page (checked in headless
Chromium), comparison of runs, truncated runs, bad input and overwrite protection."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from html import unescape as html_unescape
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from nmpc.cli.main import app
from nmpc.data.runlog import RunWriter
from nmpc.report import make_report
from nmpc.report.figures import figure_plan
from nmpc.workflows.schema import builtin_workflow

CHROMIUM = "/usr/bin/chromium"


def _synth_run(path: Path, controller: str, seed: int, T: float = 8.0, rate: float = 20.0) -> Path:
    """A short run of plausible signals (paper workflow, payload event at T/2)."""
    wf = builtin_workflow("paper")
    rng = np.random.default_rng(seed)
    meta = {
        "workflow": wf.to_json(),
        "scenario": "payload",
        "controller": controller,
        "seed": str(seed),
        "fmu_sha256": "0" * 64,
        "model_sha256": "1" * 64,
    }
    per_ts = int(round(wf.Ts * rate))
    with RunWriter(path, meta) as log:
        for k in range(int(T * rate) + 1):
            t = k / rate
            q = np.array([0.3 * np.sin(0.4 * t), 0.5, -0.8 + 0.1 * np.cos(t), 0.2])
            ee = np.array([0.5, 0.3 * np.sin(0.25 * t), 0.3 + 0.2 * np.cos(0.25 * t)])
            links = np.array([[0, 0, 0], [0, 0, 0.3], [0.3, 0, 0.6], [0.45, 0, 0.5], ee])
            log.plant_state(
                t, q, 0.5 * np.cos(t) * np.ones(4), ee, 20.0 if t >= T / 2 else 0.0, links
            )
            log.clearance(t, 0.05 + 0.02 * np.sin(t), [0.05 + 0.02 * np.sin(t), 0.3, 0.4, 0.5])
            if k % per_ts == 0:
                if abs(t - T / 2) < 1e-9:
                    log.event(t, "parameter_change", {"payload_mass": 20.0})
                log.control(
                    t,
                    5 * np.sin(t + np.arange(4)),
                    1 + rng.random(),
                    "ok",
                    3,
                    1e-3 * (1 + rng.random()),
                    2e-4,
                )
                log.reference(t, ee, 0.01 * (1 + rng.random()), 0.004 * (1 + rng.random()))
                log.model_error(t, q + 1e-3 * rng.standard_normal(4), q)
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("runs")
    return [_synth_run(d / "neuro.mcap", "neuro", 1), _synth_run(d / "frozen.mcap", "frozen", 2)]


def _figure_names(report: Path) -> list[str]:
    return [f["name"] for f in json.loads((report / "metrics.json").read_text())["figures"]]


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rep") / "cmp"
    return make_report(runs, out, formats="html,png,svg,pdf")


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href") and v:
                self.refs.append(v)


def test_every_figure_in_every_format(report):
    names = _figure_names(report)
    # both runs are of one scenario: one figure of each kind, per-scenario ones named after it
    assert names == [
        "fig1_path_payload",
        "fig2_tracking_error",
        "fig3_joints_payload",
        "fig4_voltages_payload",
        "fig5_clearance",
        "fig6_model_error_payload",
        "fig7_runtime",
        "fig8_cost",
    ]
    for name in names:
        for fmt, magic in (("png", b"\x89PNG"), ("svg", b"<?xml"), ("pdf", b"%PDF")):
            f = report / f"{name}.{fmt}"
            assert f.is_file() and f.stat().st_size > 2000, f
            assert f.read_bytes()[:5].startswith(magic), f


def test_metrics_json_records_inputs_and_compares_runs(report, runs):
    from nmpc import __version__
    from nmpc.data.artefact import sha256_file

    doc = json.loads((report / "metrics.json").read_text())
    assert doc["package_version"] == __version__
    assert [i["sha256"] for i in doc["inputs"]] == [sha256_file(r) for r in runs]
    assert [r["label"] for r in doc["runs"]] == ["neuro/payload", "frozen/payload"]
    assert doc["config"]["formats"] == ["html", "png", "svg", "pdf"]
    for r in doc["runs"]:
        assert 0.01 <= r["metrics"]["rms_tracking_error_m"] <= 0.02
        assert r["metrics"]["events"][0]["t"] == 4.0


def test_html_references_only_existing_files(report):
    html = (report / "index.html").read_text()
    p = _Refs()
    p.feed(html)
    imgs = [r for r in p.refs if r.endswith(".png")]
    assert imgs == [f"{n}.png" for n in _figure_names(report)]
    for ref in p.refs:
        assert not re.match(r"^[a-z]+://", ref), f"external reference {ref}"
        assert (report / ref).is_file(), ref
    # one comparative table, run metadata with hashes and versions
    assert html.count('<table id="metrics">') == 1 and html.count('<table id="summary">') == 1
    # the summary comes before the figures and the details; the details are folded
    assert html.index('id="summary"') < html.index('id="figures"') < html.index('id="metrics"')
    assert html.index("<details>", html.index('id="details"')) < html.index('id="metrics"')
    # links: the run logs, the metric definitions, the PDF export
    assert any(r.endswith("neuro.mcap") for r in p.refs) and "report.pdf" in p.refs
    assert "Foxglove" in html and "What a good result looks like" in html
    assert "neuro/payload" in html and "frozen/payload" in html
    assert "0" * 64 in html and "package_version" in html and "resolved workflow" in html
    assert "Warning" not in html


_CHECK = """<script>
window.__errors = [];
window.addEventListener('error', function (e) {
  window.__errors.push(String(e.message || (e.target && (e.target.src || e.target.href)) || 'error'));
}, true);
var _ce = console.error;
console.error = function () { window.__errors.push(Array.from(arguments).join(' ')); _ce.apply(console, arguments); };
window.addEventListener('load', function () {
  var imgs = Array.from(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).map(function (i) { return i.src; });
  document.querySelectorAll('details').forEach(function (d) { d.open = true; });
  var sw = document.documentElement.scrollWidth, vw = window.innerWidth;
  var pre = document.createElement('pre');
  pre.id = '__check';
  pre.textContent = 'CHECK' + JSON.stringify({n: imgs.length, bad: bad, errors: window.__errors, sw: sw, vw: vw}) + 'END';
  document.body.appendChild(pre);
});
</script>"""


@pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian chromium not installed (apt-get install chromium)"
)
def test_page_loads_in_headless_chromium(report, tmp_path):
    page = report / "index.html"
    probe = tmp_path / "site"
    shutil.copytree(report, probe)
    html = page.read_text()
    (probe / "index.html").write_text(html.replace("<head>", "<head>" + _CHECK, 1))
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=1280,900",
        "--enable-logging=stderr",
        "--v=0",
        "--virtual-time-budget=5000",
        "--dump-dom",
        (probe / "index.html").as_uri(),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="__check">CHECK(.*?)END</pre>', res.stdout)
    assert m, f"no check result from chromium (rc {res.returncode}): {res.stderr[-2000:]}"
    check = json.loads(html_unescape(m.group(1)))
    assert check["n"] == len(_figure_names(report))
    assert check["bad"] == [] and check["errors"] == []
    # no horizontal scroll at 1280 px, with every folded section opened
    assert check["vw"] == 1280 and check["sw"] <= check["vw"], check
    console = [
        ln for ln in res.stderr.splitlines() if ":CONSOLE" in ln
    ]  # the page itself logs nothing
    assert console == []


def test_truncated_run_is_reported_with_a_warning(runs, tmp_path):
    data = runs[0].read_bytes()
    cut = tmp_path / "crashed.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = make_report([cut], tmp_path / "rep", formats=["html", "png"])
    html = (out / "index.html").read_text()
    assert "Warning:" in html and "incomplete" in html
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["runs"][0]["metrics"]["truncated"] is True
    assert all((out / f"{n}.png").stat().st_size > 2000 for n in _figure_names(out))


def test_cli_report_and_overwrite_protection(runs, tmp_path):
    cli = CliRunner()
    out = tmp_path / "r"
    res = cli.invoke(app, ["report", str(runs[0]), "--out", str(out), "--format", "html,svg"])
    assert res.exit_code == 0, res.output
    assert (out / "index.html").is_file() and (out / "fig8_cost.svg").is_file()
    assert (out / "report.pdf").read_bytes()[:4] == b"%PDF"
    assert not list(out.glob("*.png"))
    before = {f.name: f.stat().st_mtime_ns for f in out.iterdir()}
    res = cli.invoke(app, ["report", str(runs[0]), "--out", str(out)])
    assert res.exit_code == 2
    assert "exists" in res.stderr and "--force" in res.stderr and "Traceback" not in res.output
    assert {f.name: f.stat().st_mtime_ns for f in out.iterdir()} == before
    res = cli.invoke(app, ["report", str(runs[0]), "--out", str(out), "--format", "png", "--force"])
    assert res.exit_code == 0, res.output
    assert (out / "fig1_path_payload.png").is_file() and not (out / "index.html").exists()


def _one_line_error(args: list[str]) -> str:
    res = CliRunner().invoke(app, ["report", *args])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


def test_cli_bad_input(tmp_path, runs):
    from mcap.writer import Writer

    txt = tmp_path / "x.mcap"
    txt.write_text("not mcap")
    assert "not an MCAP file" in _one_line_error([str(txt), "--out", str(tmp_path / "a")])

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_message(w.register_channel("/chatter", "json", 0), 0, b"{}", 0)
        w.finish()
    assert "missing topics" in _one_line_error([str(other), "--out", str(tmp_path / "b")])

    empty = tmp_path / "empty.mcap"
    RunWriter(empty, {"workflow": builtin_workflow("paper").to_json()}).close()
    assert "empty run" in _one_line_error([str(empty), "--out", str(tmp_path / "c")])

    assert "unknown report format" in _one_line_error(
        [str(runs[0]), "--format", "gif", "--out", str(tmp_path / "d")]
    )
    assert "not found" in _one_line_error(
        [str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "e")]
    )
    assert not any((tmp_path / n).exists() for n in "abcde")


def test_summary_marks_the_best_run_and_events_read_as_words(report):
    html = (report / "index.html").read_text()
    doc = json.loads((report / "metrics.json").read_text())
    rms = {r["label"]: r["metrics"]["rms_tracking_error_m"] for r in doc["runs"]}
    best = min(rms, key=rms.get).split("/")[0]
    summary = html[html.index('id="summary"') : html.index("</table>", html.index('id="summary"'))]
    rows = summary.split("<tr")[2:]
    row = next(r for r in rows if f">{best}<" in r)
    other = next(r for r in rows if f">{best}<" not in r)
    assert re.findall(r"<td[^>]*>", row)[2] == '<td class="best">'  # RMS column
    assert re.findall(r"<td[^>]*>", other)[2] == "<td>"
    assert "t = 4 s: payload set to 20 kg" in html
    assert "{&quot;payload_mass&quot;" not in html  # no raw JSON for events


def test_pdf_export_is_one_file_with_every_figure(report):
    data = (report / "report.pdf").read_bytes()
    assert data[:4] == b"%PDF"
    pages = len(re.findall(rb"/Type\s*/Page\b", data))
    assert pages == 1 + len(_figure_names(report))  # the summary page, then the figures


def test_nmpc_figures_leave_out_the_jacobian_baseline(runs, tmp_path):
    from nmpc.data.runlog import read_run

    jac = _synth_run(tmp_path / "jacobian.mcap", "jacobian", 3)
    logs = [read_run(p) for p in (*runs, jac)]
    plan = {name: idx for name, _, _, idx in figure_plan(logs)}
    assert plan["fig7_runtime"] == [0, 1] and plan["fig8_cost"] == [0, 1]
    assert plan["fig2_tracking_error"] == [0, 1, 2] and plan["fig1_path_payload"] == [0, 1, 2]
