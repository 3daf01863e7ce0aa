"""``index.html``: one self-contained, offline page (inline CSS, no scripts, figures as
files next to it), laid out like the results section of a paper: what was run and
what a good result looks like, a summary table (one row per run, the best value
per scenario marked), the scenario events in words, the figures, and the details
(every metric, the run files and their hashes) folded away."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from html import escape
from pathlib import Path
from typing import Any

from nmpc import __version__
from nmpc.data.runlog import RunLog
from nmpc.report.figures import RenderedFigure, scenario_groups
from nmpc.report.metrics import METRIC_UNITS, run_workflow

__all__ = ["CONTROLLER_TEXT", "SUMMARY_COLUMNS", "event_text", "summary_rows", "write_html"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;max-width:1100px;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
h3{font-size:1.05em}.sub{color:#555;margin-top:0}
.scroll{overflow-x:auto;max-width:100%}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .55em;text-align:right}th{background:#f3f3f3}
td.k,th.k{text-align:left}td.best{font-weight:bold;background:#e6f4e6}
tr.first td{border-top:2px solid #888}
.warn{background:#fff3cd;border:1px solid #e0b100;padding:.6em 1em;margin:1em 0;border-radius:4px}
figure{margin:1.5em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#444}pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.8em}
code{font-size:.9em;overflow-wrap:anywhere}dt{font-weight:bold}dd{margin:0 0 .4em 1.5em}
details{margin:.6em 0}.intro{font-size:.92em}.intro p{margin:.3em 0}.intro ul{margin:.1em 0 .4em}summary{cursor:pointer;font-weight:600}
"""

#: what each controller is, in one sentence
CONTROLLER_TEXT = {
    "neuro": "the paper's method: NMPC on the pretrained per-joint MLPs, trained online during the run",
    "frozen": "the same NMPC on the pretrained MLPs without online learning",
    "oracle": "the same NMPC predicting with the true plant (FMU rollouts): what the formulation itself reaches",
    "oracle_late": "the oracle, told of a plant change one control period after it happens: the best a controller that learns the change from measurements can do",
    "jacobian": "classical pseudo-inverse tracking with null-space obstacle avoidance (knows the motor constants; not an NMPC)",
    "qpik": "QP differential inverse kinematics with hard velocity-damper collision constraints (knows the motor constants; not an NMPC)",
    "dompc": "the frozen NMPC's problem (same nets, cost, constraints and horizons) formulated in do-mpc and solved by its IPOPT; no online learning",
}

#: summary table: (header, metric key, scale, better: "min" | "max" | None)
SUMMARY_COLUMNS: tuple[tuple[str, str, float, str | None], ...] = (
    ("RMS error [mm]", "rms_tracking_error_m", 1e3, "min"),
    ("max error [mm]", "max_tracking_error_m", 1e3, "min"),
    ("min clearance [mm]", "min_clearance_m", 1e3, "max"),
    ("collisions", "collision_count", 1.0, "min"),
    ("violations", "violation_count", 1.0, "min"),
    ("recovery [s]", "recovery_time_s", 1.0, "min"),
    ("settling [s]", "settling_time_s", 1.0, "min"),
    ("step time median [ms]", "runtime_median_s", 1e3, "min"),
    ("step time p99 [ms]", "runtime_p99_s", 1e3, "min"),
)


def _fmt(value: Any, scale: float) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    v = float(value) * scale
    if not math.isfinite(v):
        return "—"
    if abs(v) >= 100:
        return f"{v:.0f}"
    return f"{v:.3g}" if abs(v) < 10 else f"{v:.1f}"


def event_text(kind: str, detail: dict[str, Any]) -> str:
    """An event in words: ``payload set to 20 kg``."""
    if kind == "parameter_change" and detail:
        parts = []
        for k, v in detail.items():
            if k == "payload_mass":
                parts.append(f"payload set to {float(v):g} kg")
            else:
                parts.append(f"{k} set to {v:g}" if isinstance(v, (int, float)) else f"{k} changed")
        return ", ".join(parts)
    if not detail:
        return kind.replace("_", " ")
    return f"{kind.replace('_', ' ')}: " + ", ".join(f"{k} = {v}" for k, v in detail.items())


def _controller(run: RunLog) -> str:
    return str(run.metadata.get("controller") or "?")


def _scenario(run: RunLog) -> str:
    return str(run.metadata.get("scenario") or "run")


_ORDER = tuple(CONTROLLER_TEXT)


def _by_controller(runs: list[RunLog], idx: list[int]) -> list[int]:
    """``idx`` in the canonical controller order (neuro, frozen, oracle, jacobian, qpik, dompc,
    others)."""

    def key(i: int) -> tuple[int, int]:
        c = _controller(runs[i])
        return (_ORDER.index(c) if c in _ORDER else len(_ORDER), i)

    return sorted(idx, key=key)


def summary_rows(runs: list[RunLog], metrics: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per run, grouped by scenario: ``scenario, controller, index, cells`` with
    ``cells`` a list of ``(text, best)``; ``best`` marks the best value of the column
    among the runs of the same scenario (not marked when all are equal)."""
    rows: list[dict[str, Any]] = []
    for scen, idx in scenario_groups(runs).items():
        best: dict[str, float | None] = {}
        for _, key, _, better in SUMMARY_COLUMNS:
            vals = [metrics[i].get(key) for i in idx]
            num = [float(v) for v in vals if isinstance(v, (int, float)) and math.isfinite(v)]
            if better is None or len(num) < 2 or (len(set(num)) == 1 and len(num) == len(idx)):
                best[key] = None
            else:
                best[key] = min(num) if better == "min" else max(num)
        for i in _by_controller(runs, idx):
            m = metrics[i]
            has_event = bool(m.get("events"))
            cells = []
            for _, key, scale, _ in SUMMARY_COLUMNS:
                v = m.get(key)
                if key in ("recovery_time_s", "settling_time_s") and v is None:
                    cells.append(("never" if has_event else "—", False))
                    continue
                b = best[key]
                is_best = b is not None and isinstance(v, (int, float)) and float(v) == b
                cells.append((_fmt(v, scale), is_best))
            rows.append(
                {"scenario": scen, "controller": _controller(runs[i]), "index": i, "cells": cells}
            )
    return rows


def _summary_table(runs: list[RunLog], metrics: list[dict[str, Any]]) -> str:
    head = "".join(f"<th>{escape(h)}</th>" for h, *_ in SUMMARY_COLUMNS)
    body = []
    last = None
    for row in summary_rows(runs, metrics):
        first = row["scenario"] != last
        last = row["scenario"]
        cells = "".join(
            f'<td class="best">{escape(t)}</td>' if b else f"<td>{escape(t)}</td>"
            for t, b in row["cells"]
        )
        trunc = " (truncated)" if runs[row["index"]].truncated else ""
        body.append(
            f'<tr{" class=first" if first else ""}><td class="k">{escape(row["scenario"])}</td>'
            f'<td class="k">{escape(row["controller"] + trunc)}</td>{cells}</tr>'
        )
    return (
        '<div class="scroll"><table id="summary"><thead><tr><th class="k">scenario</th>'
        f'<th class="k">controller</th>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>'
    )


def _metrics_table(labels: list[str], metrics: list[dict[str, Any]]) -> str:
    head = "".join(f"<th>{escape(lab)}</th>" for lab in labels)
    rows = []
    for key, (name, unit, scale) in METRIC_UNITS.items():
        unit_s = f" [{unit}]" if unit else ""
        cells = "".join(f"<td>{_fmt(m.get(key), scale)}</td>" for m in metrics)
        rows.append(f'<tr><td class="k" title="{key}">{escape(name + unit_s)}</td>{cells}</tr>')
    return (
        '<div class="scroll"><table id="metrics">'
        f'<tr><th class="k">metric</th>{head}</tr>{"".join(rows)}</table></div>'
    )


def _events_section(runs: list[RunLog], labels: list[str], metrics: list[dict[str, Any]]) -> str:
    rows = []
    for lab, m in zip(labels, metrics, strict=True):
        for ev in m.get("events", []):
            rec = ev["recovery_time_s"]
            sett = ev.get("settling_time_s")
            rows.append(
                "<tr>"
                f'<td class="k">{escape(lab)}</td>'
                f'<td class="k">t = {ev["t"]:g} s: {escape(event_text(ev["kind"], ev["detail"]))}</td>'
                f"<td>{_fmt(ev['tracking_rms_before_m'], 1e3)}</td><td>{_fmt(ev['tracking_rms_after_m'], 1e3)}</td>"
                f"<td>{'never' if rec is None else _fmt(rec, 1.0)}</td>"
                f"<td>{'never' if sett is None else _fmt(sett, 1.0)}</td>"
                f"<td>{_fmt(ev['nn_rms_before_rad'], 1e3)}</td><td>{_fmt(ev['nn_rms_after_first_rad'], 1e3)}</td>"
                f"<td>{_fmt(ev['nn_rms_after_last_rad'], 1e3)}</td></tr>"
            )
    if not rows:
        return "<p>No scenario events (no plant change during the runs).</p>"
    w = metrics[0].get("event_window_s", 5.0)
    head = (
        '<tr><th class="k" rowspan="2">run</th><th class="k" rowspan="2">event</th>'
        '<th colspan="4">tracking</th><th colspan="3">one-step prediction error of the model [mrad]</th></tr>'
        "<tr><th>RMS before [mm]</th><th>RMS after [mm]</th><th>recovery [s]</th><th>settling [s]</th>"
        f"<th>before</th><th>first {w:g} s after</th><th>last {w:g} s</th></tr>"
    )
    return (
        "<p>Recovery: the time after the event until the tracking error's RMS over the "
        "trailing 2 s is back under its value before the event; settling: the time after "
        "which the tracking error stays within the largest error before the event (at least 5 mm); "
        "<em>never</em>: not within the run. The model error shows how fast online learning adapts the nets "
        "(the frozen nets do not).</p>"
        f'<div class="scroll"><table id="events">{head}{"".join(rows)}</table></div>'
    )


def _relhref(target: Path, page_dir: Path) -> str:
    try:
        return Path(os.path.relpath(Path(target).resolve(), page_dir.resolve())).as_posix()
    except ValueError:  # another drive
        return Path(target).resolve().as_uri()


def _intro(
    runs: list[RunLog], metrics: list[dict[str, Any]], final_dir: Path, links: dict[str, str]
) -> tuple[str, str]:
    """The lead (task, scenarios, controllers) and what a good result looks like (+ files)."""
    wf = run_workflow(runs[0])
    groups = scenario_groups(runs)
    scen_items = []
    for scen, idx in groups.items():
        sc = wf.scenarios.get(scen)
        dur = f"{sc.duration_s:g} s" if sc is not None else f"{runs[idx[0]].t_end:g} s"
        evs = ""
        if sc is not None and sc.events:
            evs = "; " + "; ".join(
                f"at t = {e.t:g} s {event_text('parameter_change', dict(e.set))}" for e in sc.events
            )
        desc = f" — {escape(sc.description)}" if sc is not None and sc.description else ""
        scen_items.append(f"<li><strong>{escape(scen)}</strong>{desc} ({dur}{escape(evs)})</li>")
    ctrls = list(
        dict.fromkeys(_controller(runs[i]) for i in _by_controller(runs, list(range(len(runs)))))
    )
    ctrl_items = "".join(
        f"<li><strong>{escape(c)}</strong>: {escape(CONTROLLER_TEXT.get(c, 'controller ' + c))}</li>"
        for c in ctrls
    )
    c = wf.controller
    files = "".join(
        f'<li><a href="{escape(_relhref(r.path, final_dir))}">{escape(r.path.name)}</a> '
        f"({escape(_scenario(r))}, {escape(_controller(r))})</li>"
        for r in runs
    )
    metrics_link = (
        f'<a href="{escape(links["metrics"])}">metrics.md</a>'
        if "metrics" in links
        else "<code>docs/metrics.md</code>"
    )
    pdf = (
        f' A PDF of this report: <a href="{escape(links["pdf"])}">report.pdf</a>.'
        if "pdf" in links
        else ""
    )
    lead = f"""
<p>The arm's end effector follows a rectangle at x = {wf.path.waypoints[0][0]:g} m while its
links keep clear of {len(wf.obstacles)} spherical obstacles (Ts = {wf.Ts:g} s, prediction
horizon Np = {c.Np}, control horizon Nc = {c.Nc}). {len(runs)} run(s):
{len(groups)} scenario(s) × {len(ctrls)} controller(s).{pdf}</p>
<div class="intro"><p>Scenarios:</p><ul>{"".join(scen_items)}</ul>
<p>Controllers:</p><ul>{ctrl_items}</ul></div>"""
    good = f"""
<p><strong>What a good result looks like:</strong> a small tracking error (distance between
the end effector and the moving reference point, after a {wf.simulate.warmup_s:g} s warm-up);
a minimum clearance above 0 (no contact), ideally above the controller's margin
min_clearance = {1e3 * c.min_clearance:g} mm; no collisions; no constraint violations
(|V| ≤ {c.V_max:g} V, |dq| ≤ {c.dq_max_deg_s:g} deg/s); after a plant change, a short
recovery; a step time well under Ts = {1e3 * wf.Ts:g} ms (real time). Definitions of every
metric: {metrics_link}.</p>
<details><summary>Run logs (MCAP) and how to open them in Foxglove</summary>
<ul>{files}</ul>
<p>Open a log in Foxglove (the desktop app, or app.foxglove.dev in a browser): File → Open
local file, pick the .mcap; add a 3D panel for the scene (obstacles, path, arm, end-effector
trace) and Plot panels for <code>/plant/state</code>, <code>/control</code>,
<code>/reference</code>, <code>/clearance</code>, <code>/model/error</code>.</p>
</details>"""
    return lead, good


def _definitions(wf: Any) -> str:
    mc = 1e3 * wf.controller.min_clearance
    return f"""<details><summary>How to read the table</summary><dl>
<dt>RMS / max error</dt><dd>distance of the end effector from the moving reference point at the
control instants after the warm-up.</dd>
<dt>min clearance</dt><dd>the smallest distance between any link and any obstacle surface over the
run; negative: the link entered the obstacle.</dd>
<dt>collisions</dt><dd>how many times a link entered an obstacle.</dd>
<dt>violations</dt><dd>samples with a voltage over ±V_max or a joint speed over the velocity bound:
the hard constraints. Coming closer than the margin min_clearance = {mc:g} mm is not a
violation: the margin is the controller's target; the full table counts those samples
separately ("samples below min_clearance").</dd>
<dt>recovery</dt><dd>after a plant change: seconds until the trailing 2 s RMS error is back
under its pre-event value; <em>never</em>: not within the run; —: the scenario has no
plant change.</dd>
<dt>step time</dt><dd>wall time of one control step (NMPC solve + online update; for the Jacobian
baseline its velocity computation; for QP-IK its QPs), median and 99th percentile.</dd>
</dl></details>"""


def _run_meta(run: RunLog, label: str, final_dir: Path) -> str:
    md = run.metadata
    rows = [
        ("file", f'<a href="{escape(_relhref(run.path, final_dir))}">{escape(str(run.path))}</a>'),
        ("sha256 of the log", f"<code>{escape(run.sha256)}</code>"),
        ("status", escape(run.status + (f" ({run.error})" if run.error else ""))),
        ("simulated until", escape(f"{run.t_end:g} s")),
    ]
    shown = {"workflow"}
    for key in (
        "workflow_name",
        "scenario",
        "controller",
        "seed",
        "fmu_sha256",
        "model_sha256",
        "model_dir",
        "package_version",
    ):
        if md.get(key):
            rows.append((key, f"<code>{escape(md[key])}</code>"))
            shown.add(key)
    for key in sorted(set(md) - shown):
        rows.append((key, f"<code>{escape(md[key])}</code>"))
    body = "".join(
        f'<tr><td class="k">{escape(k)}</td><td class="k">{v}</td></tr>' for k, v in rows
    )
    wf = (
        escape(json.dumps(run.workflow, indent=2, sort_keys=True))
        if run.workflow
        else "(not recorded)"
    )
    return (
        f"<details><summary>{escape(label)}: {escape(run.path.name)}</summary>"
        f'<div class="scroll"><table>{body}</table></div>'
        f"<details><summary>resolved workflow</summary><pre>{wf}</pre></details></details>"
    )


def write_html(
    path: Path,
    runs: list[RunLog],
    labels: list[str],
    metrics: list[dict[str, Any]],
    figures: list[RenderedFigure],
    web_format: str = "png",
    final_dir: Path | None = None,
    links: dict[str, str] | None = None,
    title: str | None = None,
) -> None:
    """Write ``index.html`` to ``path``; ``figures`` as rendered, shown in ``web_format``.

    ``final_dir``: where the page will live (links to the run logs are relative to it;
    default: ``path``'s directory); ``links``: ``metrics`` (definitions) and ``pdf``
    (the PDF export) -> file names next to the page."""
    final_dir = Path(final_dir) if final_dir is not None else path.parent
    links = links or {}
    wf = run_workflow(runs[0])
    title = title or f"nmpc-arm results: workflow {wf.name}"
    warns = "".join(
        f'<div class="warn"><strong>Warning:</strong> run {escape(lab)} is incomplete ({escape(r.status)}'
        f"{': ' + escape(r.error) if r.error else ''}); it is reported up to t = {r.t_end:g} s, where its log ends.</div>"
        for r, lab in zip(runs, labels, strict=True)
        if r.truncated
    )
    figs = []
    for f in figures:
        img = next((p.name for p in f.files if p.suffix == f".{web_format}"), None)
        if img is None:
            continue
        figs.append(
            f'<figure id="{escape(f.name)}"><img src="{escape(img)}" alt="{escape(f.caption)}">'
            f"<figcaption>{escape(f.caption)}</figcaption></figure>"
        )
    meta = "".join(_run_meta(r, lab, final_dir) for r, lab in zip(runs, labels, strict=True))
    desc = f'<p class="sub">{escape(wf.description)}</p>' if wf.description else ""
    lead, good = _intro(runs, metrics, final_dir, links)
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width,initial-scale=1">
<title>{escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{escape(title)}</h1>
{desc}
{warns}
{lead}
<h2 id="results">Results</h2>
<p>One row per run; in bold, the best value of each column within a scenario.</p>
{_summary_table(runs, metrics)}
{good}
{_definitions(wf)}
<h2 id="events-section">Scenario events</h2>
{_events_section(runs, labels, metrics)}
<h2 id="figures">Figures</h2>
{"".join(figs)}
<h2 id="details">Details</h2>
<details><summary>All metrics, every run</summary>{_metrics_table(labels, metrics)}</details>
<details><summary>Run files, hashes and configuration</summary>{meta}</details>
<p class="sub">Report made by nmpc-arm {escape(__version__)}.</p>
</body></html>
"""
    path.write_text(doc, encoding="utf-8")


def pdf_summary_page(
    runs: list[RunLog], metrics: list[dict[str, Any]], title: str
) -> Callable[[], Any]:
    """A matplotlib figure (A4 landscape) with the title and the summary table, for the PDF."""

    def build() -> Any:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11.69, 8.27))
        fig.text(0.05, 0.93, title, fontsize=16, weight="bold")
        fig.text(
            0.05,
            0.89,
            f"{len(runs)} run(s); bold: the best value of each column within a scenario. "
            "Definitions: docs/metrics.md.",
            fontsize=9,
        )
        rows = summary_rows(runs, metrics)
        cols = ["scenario", "controller", *(h for h, *_ in SUMMARY_COLUMNS)]
        cells = [[r["scenario"], r["controller"], *(t for t, _ in r["cells"])] for r in rows]
        ax = fig.add_axes((0.05, 0.1, 0.9, 0.75))
        ax.axis("off")
        if cells:
            tab = ax.table(cellText=cells, colLabels=cols, loc="upper center", cellLoc="right")
            tab.auto_set_font_size(False)
            tab.set_fontsize(8)
            tab.scale(1.0, 1.4)
            for r, row in enumerate(rows, start=1):
                for c, (_, best) in enumerate(row["cells"], start=2):
                    if best:
                        tab[r, c].set_text_props(weight="bold")
                        tab[r, c].set_facecolor("#e6f4e6")
        return fig

    return build
