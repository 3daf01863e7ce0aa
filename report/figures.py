"""The report's figures (matplotlib, object API, no pyplot state): one function per figure,
each taking the runs to overlay and returning a :class:`matplotlib.figure.Figure`.

Units on the axes: mm for errors and clearances, deg and deg/s for joints, V, ms.
Scenario events (the payload change) are dashed grey verticals; a truncated run
ends with a red dotted vertical and "(truncated)" in its legend label.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc.data.runlog import RunLog
from nmpc.report.metrics import run_workflow, scenario_events, step_times

__all__ = ["FIGURES", "FigureSpec", "render_figures", "run_labels"]

_STYLE: Any = {  # matplotlib rc keys
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.2,
    "figure.dpi": 100,
    "savefig.bbox": "standard",
    "svg.hashsalt": "nmpc-arm",
    "path.simplify": True,
}
_COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


@dataclass(frozen=True)
class FigureSpec:
    """One report figure: file stem, caption, builder."""

    name: str
    caption: str
    build: Callable[[list[RunLog], list[str]], Any]


def run_labels(runs: list[RunLog]) -> list[str]:
    """Legend labels: ``controller/scenario``, made unique with the file name, ``(truncated)`` marked."""
    base = [r.label for r in runs]
    out = []
    for r, b in zip(runs, base, strict=True):
        lab = f"{b} [{r.path.name}]" if base.count(b) > 1 else b
        out.append(f"{lab} (truncated)" if r.truncated else lab)
    return out


def _color(i: int) -> str:
    return _COLORS[i % len(_COLORS)]


def _new(figsize: tuple[float, float]) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _event_text(detail: dict[str, Any]) -> str:
    if "payload_mass" in detail:
        return f"payload {float(detail['payload_mass']):g} kg"
    return (
        ", ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else k for k, v in detail.items())
        or "event"
    )


def _mark(ax: Any, runs: list[RunLog], text: bool = False) -> None:
    """Scenario events (dashed grey) and the end of truncated runs (red dotted)."""
    seen: set[float] = set()
    for r in runs:
        for ev in scenario_events(r):
            if round(ev.t, 6) in seen:
                continue
            seen.add(round(ev.t, 6))
            ax.axvline(ev.t, color="0.4", ls="--", lw=1.0, zorder=1)
            if text:
                ax.annotate(
                    _event_text(ev.detail),
                    (ev.t, 1.0),
                    xycoords=("data", "axes fraction"),
                    xytext=(3, -10),
                    textcoords="offset points",
                    fontsize=7,
                    color="0.3",
                )
        if r.truncated:
            ax.axvline(r.t_end, color="red", ls=":", lw=1.2, zorder=1)


def _legend(fig_or_ax: Any, runs: list[RunLog], labels: list[str], **kw: Any) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=_color(i), label=lab) for i, lab in enumerate(labels)]
    fig_or_ax.legend(handles=handles, **kw)


# -- 1: 3-D path ------------------------------------------------------------------------


def _sphere(ax: Any, c: Any, r: float) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 20), np.linspace(0, np.pi, 12))
    ax.plot_surface(
        c[0] + r * np.cos(u) * np.sin(v),
        c[1] + r * np.sin(u) * np.sin(v),
        c[2] + r * np.cos(v),
        color="#d62728",
        alpha=0.25,
        linewidth=0,
        shade=True,
    )


def _path3d(runs: list[RunLog], labels: list[str], elev: float, azim: float) -> Any:
    fig = _new((6.4, 5.6))
    ax = fig.add_subplot(projection="3d")
    wf = run_workflow(runs[0])
    pts = [np.zeros((1, 3))]
    for o in wf.obstacles:
        _sphere(ax, o.center, o.radius)
        c = np.asarray(o.center)
        pts.append(np.vstack([c - o.radius, c + o.radius]))
    wp = np.asarray(wf.path.waypoints, dtype=float)
    if wf.path.closed:
        wp = np.vstack([wp, wp[:1]])
    ax.plot(wp[:, 0], wp[:, 1], wp[:, 2], color="k", ls="--", lw=1.0, label="reference path")
    pts.append(wp)
    for i, r in enumerate(runs):
        col = _color(i)
        ee = r.state.ee
        ax.plot(ee[:, 0], ee[:, 1], ee[:, 2], color=col, lw=1.3, label=f"end effector: {labels[i]}")
        pts.append(ee)
        links = r.state.links
        ok = np.flatnonzero(np.all(np.isfinite(links), axis=(1, 2)))
        for k in ok[np.linspace(0, ok.size - 1, min(5, ok.size)).astype(int)] if ok.size else []:
            p = links[k]
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color=col, alpha=0.55, lw=2.2, marker="o", ms=3)
            pts.append(p)
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = np.maximum(hi - lo, 0.05)
    ax.set_xlim(lo[0], lo[0] + span[0])
    ax.set_ylim(lo[1], lo[1] + span[1])
    ax.set_zlim(lo[2], lo[2] + span[2])
    ax.set_box_aspect(span)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.zaxis.set_rotate_label(False)
    ax.set_zlabel("z [m]", rotation=90)
    ax.view_init(elev=elev, azim=azim)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("End-effector path, reference, obstacles and arm postures")
    return fig


def _fig_path_a(runs: list[RunLog], labels: list[str]) -> Any:
    return _path3d(runs, labels, elev=25.0, azim=-135.0)


def _fig_path_b(runs: list[RunLog], labels: list[str]) -> Any:
    return _path3d(runs, labels, elev=8.0, azim=-5.0)


# -- 2..8 -------------------------------------------------------------------------------


def _fig_tracking(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((7.5, 4.8))
    a1, a2 = fig.subplots(2, 1, sharex=True)
    for i, r in enumerate(runs):
        a1.plot(r.reference.t, 1e3 * r.reference.tracking_error_m, color=_color(i))
        a2.plot(r.reference.t, 1e3 * r.reference.path_deviation_m, color=_color(i))
    warm = run_workflow(runs[0]).simulate.warmup_s
    for a in (a1, a2):
        _mark(a, runs, text=a is a1)
        a.axvspan(0, warm, color="0.9", zorder=0)
    a1.set_ylabel("tracking error [mm]")
    a2.set_ylabel("path deviation [mm]")
    a2.set_xlabel("time [s]")
    a1.set_title(
        "Tracking error (to the moving reference) and deviation from the path (shaded: warm-up)"
    )
    _legend(a1, runs, labels, loc="upper right")
    return fig


def _fig_joints(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((8.5, 7.0))
    axs = fig.subplots(4, 2, sharex=True)
    dq_max = run_workflow(runs[0]).controller.dq_max_deg_s
    for j in range(4):
        for i, r in enumerate(runs):
            axs[j, 0].plot(r.state.t, np.degrees(r.state.q[:, j]), color=_color(i))
            axs[j, 1].plot(r.state.t, np.degrees(r.state.dq[:, j]), color=_color(i))
        for b in (dq_max, -dq_max):
            axs[j, 1].axhline(b, color="k", ls="-.", lw=0.9)
        axs[j, 0].set_ylabel(f"q{j + 1} [deg]")
        axs[j, 1].set_ylabel(f"dq{j + 1} [deg/s]")
        for a in axs[j]:
            _mark(a, runs)
    axs[3, 0].set_xlabel("time [s]")
    axs[3, 1].set_xlabel("time [s]")
    axs[0, 0].set_title("Joint positions")
    axs[0, 1].set_title(f"Joint velocities (bounds ±{dq_max:g} deg/s)")
    _legend(fig, runs, labels, loc="outside lower center", ncols=min(4, len(runs)))
    return fig


def _fig_voltages(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((7.5, 6.5))
    axs = fig.subplots(4, 1, sharex=True)
    V_max = run_workflow(runs[0]).controller.V_max
    for j, a in enumerate(axs):
        for i, r in enumerate(runs):
            a.step(r.control.t, r.control.V[:, j], where="post", color=_color(i))
        for b in (V_max, -V_max):
            a.axhline(b, color="k", ls="-.", lw=0.9)
        a.set_ylabel(f"V{j + 1} [V]")
        _mark(a, runs, text=j == 0)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(f"Motor voltages (bounds ±{V_max:g} V)")
    _legend(axs[0], runs, labels, loc="lower right")
    return fig


def _fig_clearance(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((7.5, 3.6))
    ax = fig.add_subplot()
    for i, r in enumerate(runs):
        ax.plot(r.clearance.t, 1e3 * r.clearance.min_clearance_m, color=_color(i))
    ax.axhline(0.0, color="red", lw=1.0, label="contact (0)")
    mc = run_workflow(runs[0]).controller.min_clearance
    ax.axhline(1e3 * mc, color="k", ls="-.", lw=0.9)
    ax.annotate(
        f"min_clearance = {1e3 * mc:g} mm",
        (0, 1e3 * mc),
        xycoords=("axes fraction", "data"),
        xytext=(4, 3),
        textcoords="offset points",
        fontsize=7,
    )
    _mark(ax, runs, text=True)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("min clearance [mm]")
    ax.set_title("Smallest link-obstacle distance")
    _legend(ax, runs, labels, loc="upper right")
    return fig


def _fig_model_error(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((7.5, 6.5))
    axs = fig.subplots(4, 1, sharex=True)
    for j, a in enumerate(axs):
        for i, r in enumerate(runs):
            m = r.model_error
            a.plot(m.t, np.degrees(m.predicted_q[:, j] - m.measured_q[:, j]), color=_color(i))
        a.axhline(0.0, color="k", lw=0.6)
        a.set_ylabel(f"q{j + 1} error [deg]")
        _mark(a, runs, text=j == 0)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title("One-step prediction error of the model (predicted - measured)")
    _legend(axs[0], runs, labels, loc="upper right")
    return fig


def _fig_runtime(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((9.0, 3.8))
    a1, a2 = fig.subplots(1, 2, width_ratios=(2, 1))
    Ts = run_workflow(runs[0]).Ts
    lo = math.inf
    for i, r in enumerate(runs):
        s = 1e3 * step_times(r)
        if s.size:
            a1.plot(r.control.t, s, color=_color(i), marker=".", ms=2, lw=0.8)
            x = np.sort(s)
            a2.step(x, np.arange(1, x.size + 1) / x.size, where="post", color=_color(i))
            pos = x[x > 0]
            lo = min(lo, float(pos[0]) if pos.size else lo)
    for a, horiz in ((a1, True), (a2, False)):
        (a.axhline if horiz else a.axvline)(1e3 * Ts, color="red", ls="--", lw=1.0)
    a1.annotate(
        f"Ts = {1e3 * Ts:g} ms",
        (0, 1e3 * Ts),
        xycoords=("axes fraction", "data"),
        xytext=(4, -10),
        textcoords="offset points",
        fontsize=7,
        color="red",
    )
    a1.set_yscale("log")
    a2.set_xscale("log")
    if math.isfinite(lo):
        a1.set_ylim(bottom=lo / 2)
    _mark(a1, runs)
    a1.set_xlabel("time [s]")
    a1.set_ylabel("step time (solve + update) [ms]")
    a1.set_title("NMPC runtime per step vs the sampling time")
    a2.set_xlabel("step time [ms]")
    a2.set_ylabel("fraction of steps [-]")
    a2.set_title("Distribution (empirical CDF)")
    _legend(a1, runs, labels, loc="upper right")
    return fig


def _fig_cost(runs: list[RunLog], labels: list[str]) -> Any:
    fig = _new((7.5, 3.4))
    ax = fig.add_subplot()
    for i, r in enumerate(runs):
        ax.plot(r.control.t, r.control.cost, color=_color(i))
    _mark(ax, runs, text=True)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("cost J [-]")
    ax.set_title("NMPC cost at the solution (eq. 10)")
    _legend(ax, runs, labels, loc="upper right")
    return fig


#: the figures in report order
FIGURES: tuple[FigureSpec, ...] = (
    FigureSpec(
        "fig1a_path3d",
        "Fig. 1a — end-effector path vs reference with obstacles and arm postures (cf. paper Fig. 8).",
        _fig_path_a,
    ),
    FigureSpec(
        "fig1b_path3d_side",
        "Fig. 1b — the same seen along the x axis, onto the path plane (cf. paper Fig. 9).",
        _fig_path_b,
    ),
    FigureSpec(
        "fig2_tracking_error", "Fig. 2 — tracking error and path deviation vs time.", _fig_tracking
    ),
    FigureSpec(
        "fig3_joints",
        "Fig. 3 — joint positions (cf. paper Fig. 11) and joint velocities with their bounds.",
        _fig_joints,
    ),
    FigureSpec("fig4_voltages", "Fig. 4 — input voltages with their bounds.", _fig_voltages),
    FigureSpec("fig5_clearance", "Fig. 5 — minimum clearance to the obstacles.", _fig_clearance),
    FigureSpec(
        "fig6_model_error",
        "Fig. 6 — one-step prediction error per joint (online adaptation).",
        _fig_model_error,
    ),
    FigureSpec(
        "fig7_runtime",
        "Fig. 7 — NMPC runtime per step against the sampling time (cf. paper Fig. 12) and its distribution.",
        _fig_runtime,
    ),
    FigureSpec("fig8_cost", "Fig. 8 — NMPC cost vs time.", _fig_cost),
)


def render_figures(
    runs: list[RunLog], out_dir: Path, formats: tuple[str, ...], dpi: int = 120
) -> dict[str, list[Path]]:
    """Draw every figure of :data:`FIGURES` for ``runs`` into ``out_dir`` in each image
    format of ``formats`` (png, svg, pdf); returns figure name -> written files."""
    import matplotlib

    labels = run_labels(runs)
    written: dict[str, list[Path]] = {}
    meta = {
        "png": {"Software": None},
        "svg": {"Date": None},
        "pdf": {"CreationDate": None, "ModDate": None},
    }
    with matplotlib.rc_context(_STYLE):
        for spec in FIGURES:
            fig = spec.build(runs, labels)
            files = []
            for fmt in formats:
                f = out_dir / f"{spec.name}.{fmt}"
                fig.savefig(f, format=fmt, dpi=dpi, metadata=meta.get(fmt))
                files.append(f)
            written[spec.name] = files
    return written
