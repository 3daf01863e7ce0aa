"""Figures, metrics and HTML reports from MCAP run logs.

``make_report(runs, out, formats, force)`` writes a report directory
(``index.html``, the figures, ``metrics.json``); ``compute_metrics(runlog)``
gives one run's metrics (definitions: ``docs/metrics.md``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from nmpc import NmpcError, __version__
from nmpc.data.artefact import atomic_dir
from nmpc.data.runlog import RunLog, read_run
from nmpc.report.metrics import compute_metrics

__all__ = ["FORMATS", "compute_metrics", "make_report", "parse_formats"]

FORMATS = ("html", "png", "svg", "pdf")


def parse_formats(formats: str | Iterable[str]) -> tuple[str, ...]:
    """``"html,png"`` or an iterable of names -> validated, de-duplicated tuple (order kept)."""
    items = formats.split(",") if isinstance(formats, str) else list(formats)
    out: list[str] = []
    for f in (str(x).strip().lower() for x in items):
        if not f:
            continue
        if f not in FORMATS:
            raise NmpcError(f"unknown report format {f!r} (choose from {', '.join(FORMATS)})")
        if f not in out:
            out.append(f)
    if not out:
        raise NmpcError(f"no report format given (choose from {', '.join(FORMATS)})")
    return tuple(out)


def _metrics_doc() -> Path | None:
    """``docs/metrics.md`` of the source tree, when the package runs from one."""
    f = Path(__file__).resolve().parent.parent / "docs" / "metrics.md"
    return f if f.is_file() else None


def make_report(
    runs: Sequence[str | Path | RunLog],
    out: str | Path,
    formats: str | Iterable[str] = ("html", "png"),
    force: bool = False,
    dpi: int | None = None,
    quiet: bool = False,
    seed: int | None = None,
) -> Path:
    """Write the report of ``runs`` (MCAP paths or read logs, compared in one report) to
    the directory ``out``, atomically; refuses an existing ``out`` unless ``force``.

    ``formats``: ``html`` (``index.html`` and its one-file PDF export ``report.pdf``;
    needs an image format, png is added if none), and the figure formats ``png``,
    ``svg``, ``pdf``. ``dpi`` defaults to the first run's ``[report] dpi``. ``quiet``:
    no progress bar (there is none anyway when stderr is not a terminal). ``seed`` is
    only recorded in ``metrics.json`` (nothing here is random). Returns ``out``.
    """
    import shutil

    from nmpc.progress import StageBar
    from nmpc.report.figures import figure_plan, render_figures, run_labels
    from nmpc.report.html import pdf_summary_page, write_html
    from nmpc.report.metrics import run_workflow

    fmts = parse_formats(formats)
    if not runs:
        raise NmpcError("no run logs given")
    logs = [r if isinstance(r, RunLog) else read_run(r) for r in runs]
    dpi = dpi or run_workflow(logs[0]).report.dpi
    img_fmts = tuple(f for f in fmts if f != "html")
    if "html" in fmts and not {"png", "svg"} & set(img_fmts):
        img_fmts = ("png", *img_fmts)
    labels = run_labels(logs)
    metrics = [compute_metrics(r) for r in logs]
    title = f"nmpc-arm results: workflow {run_workflow(logs[0]).name}"
    n_figs = len(figure_plan(logs))

    with (
        atomic_dir(out, force=force, inputs=[r.path for r in logs]) as tmp,
        StageBar(
            "report",
            n_figs,
            label=Path(out).name,
            count="{task.completed:.0f}/{task.total:.0f} figures",
            quiet=quiet,
        ) as bar,
    ):
        pages = None
        if "html" in fmts:
            from matplotlib.backends.backend_pdf import PdfPages

            pages = PdfPages(tmp / "report.pdf", metadata={"Title": title, "CreationDate": None})
        try:
            if pages is not None:
                pages.savefig(pdf_summary_page(logs, metrics, title)())
            written = render_figures(
                logs, tmp, img_fmts, dpi=dpi, pdf_pages=pages, progress=lambda k, _n: bar.update(k)
            )
        finally:
            if pages is not None:
                pages.close()
        doc = {
            "package_version": __version__,
            "config": {"formats": list(fmts), "dpi": dpi, "seed": seed},
            "inputs": [
                {"path": str(r.path), "sha256": r.sha256, "metadata": r.metadata} for r in logs
            ],
            "runs": [{"label": lab, "metrics": m} for lab, m in zip(labels, metrics, strict=True)],
            "figures": [{"name": f.name, "caption": f.caption} for f in written],
        }
        (tmp / "metrics.json").write_text(
            json.dumps(doc, indent=2, sort_keys=True), encoding="utf-8"
        )
        if "html" in fmts:
            links = {"pdf": "report.pdf"}
            src = _metrics_doc()
            if src is not None:
                shutil.copyfile(src, tmp / "metrics.md")
                links["metrics"] = "metrics.md"
            web = "png" if "png" in img_fmts else "svg"
            write_html(
                tmp / "index.html",
                logs,
                labels,
                metrics,
                written,
                web_format=web,
                final_dir=Path(out),
                links=links,
                title=title,
            )
    return Path(out)
