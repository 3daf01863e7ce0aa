"""``index.html``: one self-contained, offline page (inline CSS, no scripts, figures as
files next to it) with warnings, the comparative metrics table, the event metrics,
the figures and each run's metadata."""

from __future__ import annotations

import json
from html import escape
from pathlib import Path
from typing import Any

from nmpc import __version__
from nmpc.data.runlog import RunLog
from nmpc.report.figures import FIGURES
from nmpc.report.metrics import METRIC_UNITS

__all__ = ["write_html"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;max-width:1100px;
padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.5em}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
td.k,th.k{text-align:left}
.warn{background:#fff3cd;border:1px solid #e0b100;padding:.6em 1em;margin:1em 0;border-radius:4px}
figure{margin:1.5em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#444}pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.8em}
code{font-size:.9em}
"""


def _fmt(value: Any, scale: float) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    v = float(value) * scale
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"


def _metrics_table(labels: list[str], metrics: list[dict[str, Any]]) -> str:
    head = "".join(f"<th>{escape(lab)}</th>" for lab in labels)
    rows = []
    for key, (name, unit, scale) in METRIC_UNITS.items():
        unit_s = f" [{unit}]" if unit else ""
        cells = "".join(f"<td>{_fmt(m.get(key), scale)}</td>" for m in metrics)
        rows.append(f'<tr><td class="k" title="{key}">{escape(name + unit_s)}</td>{cells}</tr>')
    return f'<table id="metrics"><tr><th class="k">metric</th>{head}</tr>{"".join(rows)}</table>'


def _events_table(labels: list[str], metrics: list[dict[str, Any]]) -> str:
    rows = []
    for lab, m in zip(labels, metrics, strict=True):
        for ev in m.get("events", []):
            rows.append(
                "<tr>"
                f'<td class="k">{escape(lab)}</td><td>{ev["t"]:g}</td>'
                f'<td class="k">{escape(ev["kind"])} {escape(json.dumps(ev["detail"]))}</td>'
                f"<td>{_fmt(ev['nn_rms_before_rad'], 1e3)}</td><td>{_fmt(ev['nn_rms_after_first_rad'], 1e3)}</td>"
                f"<td>{_fmt(ev['nn_rms_after_last_rad'], 1e3)}</td>"
                f"<td>{_fmt(ev['tracking_rms_before_m'], 1e3)}</td><td>{_fmt(ev['tracking_rms_after_m'], 1e3)}</td>"
                f"<td>{_fmt(ev['recovery_time_s'], 1.0)}</td></tr>"
            )
    if not rows:
        return "<p>No scenario events.</p>"
    w = metrics[0].get("event_window_s", 5.0)
    head = (
        '<tr><th class="k">run</th><th>t [s]</th><th class="k">event</th>'
        f"<th>NN RMS before [mrad]</th><th>NN RMS first {w:g} s after [mrad]</th>"
        f"<th>NN RMS last {w:g} s of segment [mrad]</th><th>tracking RMS before [mm]</th>"
        "<th>tracking RMS after [mm]</th><th>recovery time [s]</th></tr>"
    )
    return f'<table id="events">{head}{"".join(rows)}</table>'


def _run_meta(run: RunLog, label: str) -> str:
    md = run.metadata
    rows = [
        ("file", str(run.path)),
        ("sha256 of the log", run.sha256),
        ("status", run.status + (f" ({run.error})" if run.error else "")),
        ("simulated until", f"{run.t_end:g} s"),
    ]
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
            rows.append((key, md[key]))
    for key in sorted(set(md) - {r[0] for r in rows} - {"workflow"}):
        rows.append((key, md[key]))
    body = "".join(
        f'<tr><td class="k">{escape(k)}</td><td class="k"><code>{escape(v)}</code></td></tr>'
        for k, v in rows
    )
    wf = (
        escape(json.dumps(run.workflow, indent=2, sort_keys=True))
        if run.workflow
        else "(not recorded)"
    )
    return (
        f"<h3>{escape(label)}</h3><table>{body}</table>"
        f"<details><summary>resolved workflow</summary><pre>{wf}</pre></details>"
    )


def write_html(
    path: Path,
    runs: list[RunLog],
    labels: list[str],
    metrics: list[dict[str, Any]],
    images: dict[str, str],
    title: str = "nmpc-arm run report",
) -> None:
    """Write ``index.html`` to ``path``; ``images`` maps figure name -> file name next to it."""
    warns = "".join(
        f'<div class="warn"><strong>Warning:</strong> run {escape(lab)} is incomplete ({escape(r.status)}'
        f"{': ' + escape(r.error) if r.error else ''}); it is reported up to t = {r.t_end:g} s, where its log ends.</div>"
        for r, lab in zip(runs, labels, strict=True)
        if r.truncated
    )
    figs = "".join(
        f'<figure id="{spec.name}"><img src="{escape(images[spec.name])}" alt="{escape(spec.caption)}">'
        f"<figcaption>{escape(spec.caption)}</figcaption></figure>"
        for spec in FIGURES
        if spec.name in images
    )
    meta = "".join(_run_meta(r, lab) for r, lab in zip(runs, labels, strict=True))
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width,initial-scale=1">
<title>{escape(title)}</title><style>{_CSS}</style></head>
<body>
<h1>{escape(title)}</h1>
<p>Runs: {escape(", ".join(labels))}. Report made by nmpc-arm {escape(__version__)}.
Metric definitions: <code>docs/metrics.md</code>.</p>
{warns}
<h2>Metrics</h2>
{_metrics_table(labels, metrics)}
<h2>Scenario events</h2>
{_events_table(labels, metrics)}
<h2>Figures</h2>
{figs}
<h2>Runs</h2>
{meta}
</body></html>
"""
    path.write_text(doc, encoding="utf-8")
