"""The report of a sweep directory (``nmpc report SWEEP_DIR``): grouped tables per
axis, box plots of the tracking error per axis, worst cases linked to their runs."""

from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Any

from nmpc.data.artefact import atomic_dir, sha256_file

__all__ = ["is_sweep_dir", "make_sweep_report"]

_COLS = [
    ("rms_tracking_error_m", "RMS error [mm]", 1e3),
    ("max_tracking_error_m", "max error [mm]", 1e3),
    ("min_clearance_m", "min clearance [mm]", 1e3),
    ("collision_count", "collisions", 1),
    ("violation_count", "violations", 1),
    ("recovery_time_s", "recovery [s]", 1),
    ("settling_time_s", "settling [s]", 1),
    ("runtime_p99_s", "step p99 [ms]", 1e3),
]


def is_sweep_dir(path: str | Path) -> bool:
    return Path(path).is_dir() and (Path(path) / "results.parquet").is_file()


def _cell(v: Any, scale: float) -> str:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return html.escape(str(v))
    return "–" if f != f else (f"{f * scale:.1f}" if scale != 1 else f"{f:g}")


def _table(df: Any, by: str) -> str:
    ok = df[df["status"] == "ok"]
    head = "".join(f"<th>{html.escape(lab)} (median / max)</th>" for _k, lab, _s in _COLS)
    rows = []
    for val, g in df.groupby(by, dropna=False):
        gok = ok[ok[by] == val]
        cells = "".join(
            f"<td>{_cell(gok[k].median(), s)} / {_cell(gok[k].max(), s)}</td>" for k, _l, s in _COLS
        )
        failed = int((g["status"] != "ok").sum())
        rows.append(
            f"<tr><td>{html.escape(str(val))}</td><td>{len(g)}</td><td>{failed}</td>{cells}</tr>"
        )
    return (
        f"<h3>by {html.escape(by.removeprefix('axis.'))}</h3><table><tr><th>value</th><th>jobs</th>"
        f"<th>failed</th>{head}</tr>{''.join(rows)}</table>"
    )


def make_sweep_report(
    sweep_dir: str | Path, out: str | Path | None = None, force: bool = False
) -> Path:
    """Write ``index.html``, ``box_<axis>.png`` and ``summary.json`` for the sweep in
    ``sweep_dir`` (default ``out``: ``sweep_dir/report``), atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nmpc.workflows.sweep import read_results, summarize

    root = Path(sweep_dir)
    out = Path(out) if out is not None else root / "report"
    df = read_results(root)
    meta = df.attrs.get("sweep", {})
    axes = [c for c in df.columns if c.startswith("axis.") and df[c].nunique(dropna=False) > 1]
    with atomic_dir(out, force=force) as tmp:
        parts = [
            f"<h1>Sweep {html.escape(str(meta.get('name', root.name)))}</h1>",
            f"<p>{len(df)} jobs, {int((df['status'] == 'ok').sum())} ok, "
            f"{int((df['status'] != 'ok').sum())} failed. Table: results.parquet "
            f"(sha256 {sha256_file(root / 'results.parquet')[:16]}).</p>",
        ]
        ok = df[df["status"] == "ok"]
        for a in axes:
            parts.append(_table(df, a))
            groups = [(str(v), g["rms_tracking_error_m"].dropna() * 1e3) for v, g in ok.groupby(a)]
            if groups:
                fig, ax = plt.subplots(figsize=(max(4, 1.2 * len(groups)), 3.2))
                ax.boxplot([g for _v, g in groups])
                ax.set_xticks(range(1, len(groups) + 1), [v for v, _g in groups])
                ax.set_xlabel(a.removeprefix("axis."))
                ax.set_ylabel("RMS tracking error [mm]")
                fig.tight_layout()
                name = f"box_{a.removeprefix('axis.').replace('.', '_')}.png"
                fig.savefig(tmp / name, dpi=110)
                plt.close(fig)
                parts.append(f'<img src="{name}" alt="box plot by {html.escape(a)}">')
        worst = ok.sort_values("rms_tracking_error_m", ascending=False).head(10)
        rel = os.path.relpath(root, out)
        rows = []
        for _, r in worst.iterrows():
            link = f"{rel}/{r['mcap_path']}"
            ax_txt = ", ".join(f"{a.removeprefix('axis.')}={r[a]}" for a in axes)
            rows.append(
                f'<tr><td><a href="{html.escape(link)}">{r["job_id"]}</a></td><td>{html.escape(ax_txt)}</td>'
                f"<td>{_cell(r['rms_tracking_error_m'], 1e3)}</td><td>{_cell(r['collision_count'], 1)}</td></tr>"
            )
        parts.append(
            "<h2>Worst cases (RMS error)</h2><table><tr><th>run</th><th>axes</th>"
            f"<th>RMS [mm]</th><th>collisions</th></tr>{''.join(rows)}</table>"
        )
        bad = df[df["status"] != "ok"]
        if len(bad):
            items = "".join(
                f"<li>{r['job_id']}: {html.escape(str(r['error']))}</li>" for _, r in bad.iterrows()
            )
            parts.append(f"<h2>Failed jobs</h2><ul>{items}</ul>")
        style = "<style>table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}</style>"
        (tmp / "index.html").write_text(
            f"<!doctype html><meta charset=utf-8><title>sweep</title>{style}{''.join(parts)}",
            encoding="utf-8",
        )
        doc = {
            "inputs": {
                "results": str(root / "results.parquet"),
                "sha256": sha256_file(root / "results.parquet"),
            },
            "sweep": meta,
            "summary": summarize(df),
        }
        (tmp / "summary.json").write_text(json.dumps(doc, indent=2, default=str), encoding="utf-8")
    return out
