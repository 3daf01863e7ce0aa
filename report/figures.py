"""The report's figures (matplotlib, object API, no pyplot state).

Each :class:`FigureSpec` builds one figure from a group of runs: the figures marked
``per_scenario`` are drawn once per scenario (the controllers of that scenario
compared in one plot), the others once for all runs, as small multiples with one
row of panels per scenario. A controller has the same colour in every figure;
legends sit below the axes, never on the data. Figures about the NMPC itself
(runtime, cost) leave out the controllers that are not an NMPC (the Jacobian and QP-IK baselines).

Units on the axes: mm for errors and clearances, deg and deg/s for joints, V, ms.
Scenario events (the payload change) are dashed grey verticals; a truncated run
ends with a red dotted vertical and "(truncated)" in its legend label.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc.controller.kinds import KINDS
from nmpc.data.runlog import RunLog
from nmpc.report.metrics import run_workflow, scenario_events, step_times

__all__ = [
    "FIGURES",
    "NON_NMPC_CONTROLLERS",
    "FigureSpec",
    "RenderedFigure",
    "figure_plan",
    "render_figures",
    "run_labels",
    "scenario_groups",
]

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
#: a fixed colour per controller kind, the same in every figure
_CONTROLLER_COLORS = {
    "neuro": "#1f77b4",
    "frozen": "#ff7f0e",
    "oracle": "#2ca02c",
    "oracle_late": "#17becf",
    "jacobian": "#9467bd",
    "qpik": "#8c564b",
    "dompc": "#e377c2",
}
#: controllers that are not an NMPC: no NMPC cost, no NMPC solve time
NON_NMPC_CONTROLLERS = frozenset(k.name for k in KINDS.values() if not k.nmpc)
#: at most this many controllers in the 3-D path figures (so the reference stays visible)
_PATH_CONTROLLERS = 3
_PATH_PREFERENCE = ("neuro", "oracle", "jacobian", "qpik", "frozen")


@dataclass(frozen=True)
class FigureSpec:
    """One report figure: file stem, caption, builder ``build(runs, labels)``."""

    name: str
    caption: str
    build: Callable[[list[RunLog], list[str]], Any]
    per_scenario: bool = False
    nmpc_only: bool = False


@dataclass(frozen=True)
class RenderedFigure:
    """A figure as written: file stem, caption, files (one per format)."""

    name: str
    caption: str
    files: tuple[Path, ...]


def _controller(run: RunLog) -> str:
    return str(run.metadata.get("controller") or run.path.name.removesuffix(".mcap"))


def _scenario(run: RunLog) -> str:
    return str(run.metadata.get("scenario") or "run")


def run_labels(runs: list[RunLog]) -> list[str]:
    """Legend labels: ``controller/scenario``, made unique with the file name, ``(truncated)`` marked."""
    base = [r.label for r in runs]
    out = []
    for r, b in zip(runs, base, strict=True):
        lab = f"{b} [{r.path.name}]" if base.count(b) > 1 else b
        out.append(f"{lab} (truncated)" if r.truncated else lab)
    return out


def scenario_groups(runs: list[RunLog]) -> dict[str, list[int]]:
    """Scenario name -> indices of its runs, in the order of first appearance."""
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(_scenario(r), []).append(i)
    return groups


def _short_labels(runs: list[RunLog], labels: list[str]) -> list[str]:
    """Within one scenario: the controller, or the full label where that is ambiguous."""
    ctrls = [_controller(r) for r in runs]
    out = []
    for r, c, lab in zip(runs, ctrls, labels, strict=True):
        if ctrls.count(c) > 1:
            out.append(lab)
        else:
            out.append(f"{c} (truncated)" if r.truncated else c)
    return out


def _palette(runs: list[RunLog]) -> list[str]:
    """Colour per run: by controller kind when each kind occurs once per scenario."""
    keys = [(_scenario(r), _controller(r)) for r in runs]
    if len(set(keys)) == len(keys) and all(c in _CONTROLLER_COLORS for _, c in keys):
        return [_CONTROLLER_COLORS[c] for _, c in keys]
    return [_COLORS[i % len(_COLORS)] for i in range(len(runs))]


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


def _legend(fig: Any, colors: list[str], labels: list[str], extra: Sequence[Any] = ()) -> None:
    """One legend below the axes of ``fig`` (never on the data)."""
    from matplotlib.lines import Line2D

    seen: dict[str, Any] = {}
    for col, lab in zip(colors, labels, strict=True):
        seen.setdefault(lab, Line2D([], [], color=col, label=lab))
    handles = [*extra, *seen.values()]
    fig.legend(handles=handles, loc="outside lower center", ncols=min(5, len(handles)))


# -- 1: path in 3-D and in the path plane -----------------------------------------------


def _sphere(ax: Any, c: Any, r: float) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 14))
    ax.plot_surface(
        c[0] + r * np.cos(u) * np.sin(v),
        c[1] + r * np.sin(u) * np.sin(v),
        c[2] + r * np.cos(v),
        color="#d62728",
        alpha=0.18,
        linewidth=0,
        shade=True,
    )


def _path_box(wf: Any) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits from the reference path, the obstacles and the arm's base, with a margin."""
    wp = np.asarray(wf.path.waypoints, dtype=float)
    pts = [wp, np.zeros((1, 3))]
    for o in wf.obstacles:
        c = np.asarray(o.center, dtype=float)
        pts.append(np.vstack([c - o.radius, c + o.radius]))
    allp = np.vstack(pts)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = 0.08 * np.maximum(hi - lo, 0.1)
    return lo - pad, hi + pad


def _inside(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``p`` with the points outside the box set to NaN (not drawn)."""
    p = np.array(p, dtype=float, copy=True)
    out = np.any((p < lo) | (p > hi), axis=-1)
    p[out] = np.nan
    return p


def _pick_path_runs(runs: list[RunLog]) -> list[int]:
    order = sorted(
        range(len(runs)),
        key=lambda i: (
            _PATH_PREFERENCE.index(_controller(runs[i]))
            if _controller(runs[i]) in _PATH_PREFERENCE
            else len(_PATH_PREFERENCE),
            i,
        ),
    )
    return sorted(order[:_PATH_CONTROLLERS])


def _fig_path(runs: list[RunLog], labels: list[str]) -> Any:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    wf = run_workflow(runs[0])
    colors = _palette(runs)
    pick = _pick_path_runs(runs)
    names = _short_labels(runs, labels)
    lo, hi = _path_box(wf)
    fig = _new((9.6, 4.8))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    a2 = fig.add_subplot(1, 2, 2)
    wp = np.asarray(wf.path.waypoints, dtype=float)
    if wf.path.closed:
        wp = np.vstack([wp, wp[:1]])
    for o in wf.obstacles:
        _sphere(ax, o.center, o.radius)
        a2.add_patch(Circle((o.center[1], o.center[2]), o.radius, color="#d62728", alpha=0.18))
    for a, xyz in ((ax, (0, 1, 2)), (a2, (1, 2))):
        a.plot(*(wp[:, k] for k in xyz), color="k", lw=2.4, ls="-", alpha=0.85, zorder=5)
    for i in pick:
        r = runs[i]
        ee = _inside(r.state.ee, lo, hi)
        ax.plot(ee[:, 0], ee[:, 1], ee[:, 2], color=colors[i], lw=1.3)
        a2.plot(ee[:, 1], ee[:, 2], color=colors[i], lw=1.3)
    # one arm posture (the end of the first shown run) for scale
    links = runs[pick[0]].state.links
    ok = np.flatnonzero(np.all(np.isfinite(links), axis=(1, 2)))
    if ok.size:
        p = _inside(links[ok[-1]], lo, hi)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="0.35", lw=2.2, marker="o", ms=3, alpha=0.7)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.zaxis.set_rotate_label(False)
    ax.set_zlabel("z [m]", rotation=90)
    ax.view_init(elev=22.0, azim=-130.0)
    ax.set_title("3-D view")
    a2.set_xlim(lo[1], hi[1])
    a2.set_ylim(lo[2], hi[2])
    a2.set_aspect("equal")
    a2.set_xlabel("y [m]")
    a2.set_ylabel("z [m]")
    a2.set_title("seen along x, onto the path plane")
    fig.suptitle(f"End-effector path vs reference — scenario {_scenario(runs[0])}")
    ref = Line2D([], [], color="k", lw=2.4, label="reference path")
    arm = Line2D([], [], color="0.35", lw=2.2, marker="o", ms=3, label="arm at the end")
    obst = Line2D([], [], color="#d62728", alpha=0.4, lw=6, label="obstacles")
    _legend(fig, [colors[i] for i in pick], [names[i] for i in pick], extra=[ref, obst, arm])
    return fig


# -- small multiples over scenarios ----------------------------------------------------


def _rows(runs: list[RunLog]) -> list[tuple[str, list[int]]]:
    return list(scenario_groups(runs).items())


def _fig_tracking(runs: list[RunLog], labels: list[str]) -> Any:
    rows = _rows(runs)
    colors = _palette(runs)
    fig = _new((8.5, 2.3 * len(rows) + 0.9))
    axs = np.atleast_2d(fig.subplots(len(rows), 2, sharex=True, squeeze=False))
    warm = run_workflow(runs[0]).simulate.warmup_s
    for (scen, idx), (a1, a2) in zip(rows, axs, strict=True):
        for i in idx:
            r = runs[i]
            a1.plot(r.reference.t, 1e3 * r.reference.tracking_error_m, color=colors[i])
            a2.plot(r.reference.t, 1e3 * r.reference.path_deviation_m, color=colors[i])
        sub = [runs[i] for i in idx]
        for a in (a1, a2):
            _mark(a, sub, text=a is a1)
            a.axvspan(0, warm, color="0.9", zorder=0)
        a1.set_ylabel(f"{scen}\ntracking error [mm]")
        a2.set_ylabel("path deviation [mm]")
    axs[0, 0].set_title("Tracking error (to the moving reference)")
    axs[0, 1].set_title("Deviation from the path geometry")
    for a in axs[-1]:
        a.set_xlabel("time [s]")
    _legend(fig, colors, [_controller(r) for r in runs])
    return fig


def _fig_clearance(runs: list[RunLog], labels: list[str]) -> Any:
    rows = _rows(runs)
    colors = _palette(runs)
    fig = _new((8.5, 2.2 * len(rows) + 0.9))
    axs = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    mc = run_workflow(runs[0]).controller.min_clearance
    for (scen, idx), ax in zip(rows, axs, strict=True):
        for i in idx:
            r = runs[i]
            ax.plot(r.clearance.t, 1e3 * r.clearance.min_clearance_m, color=colors[i])
        ax.axhline(0.0, color="red", lw=1.0)
        ax.axhline(1e3 * mc, color="k", ls="-.", lw=0.9)
        ax.annotate(
            f"min_clearance = {1e3 * mc:g} mm",
            (0, 1e3 * mc),
            xycoords=("axes fraction", "data"),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=7,
        )
        _mark(ax, [runs[i] for i in idx], text=True)
        ax.set_ylabel(f"{scen}\nmin clearance [mm]")
    axs[0].set_title("Smallest link-obstacle distance (red: contact)")
    axs[-1].set_xlabel("time [s]")
    _legend(fig, colors, [_controller(r) for r in runs])
    return fig


# -- per scenario: joints, voltages, model error -----------------------------------------


def _fig_joints(runs: list[RunLog], labels: list[str]) -> Any:
    colors = _palette(runs)
    fig = _new((8.5, 7.0))
    axs = fig.subplots(4, 2, sharex=True)
    dq_max = run_workflow(runs[0]).controller.dq_max_deg_s
    for j in range(4):
        for i, r in enumerate(runs):
            axs[j, 0].plot(r.state.t, np.degrees(r.state.q[:, j]), color=colors[i])
            axs[j, 1].plot(r.state.t, np.degrees(r.state.dq[:, j]), color=colors[i])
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
    fig.suptitle(f"Scenario {_scenario(runs[0])}")
    _legend(fig, colors, _short_labels(runs, labels))
    return fig


def _fig_voltages(runs: list[RunLog], labels: list[str]) -> Any:
    colors = _palette(runs)
    fig = _new((8.5, 6.5))
    axs = fig.subplots(4, 1, sharex=True)
    V_max = run_workflow(runs[0]).controller.V_max
    for j, a in enumerate(axs):
        for i, r in enumerate(runs):
            a.step(r.control.t, r.control.V[:, j], where="post", color=colors[i])
        for b in (V_max, -V_max):
            a.axhline(b, color="k", ls="-.", lw=0.9)
        a.set_ylabel(f"V{j + 1} [V]")
        _mark(a, runs, text=j == 0)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(f"Motor voltages (bounds ±{V_max:g} V) — scenario {_scenario(runs[0])}")
    _legend(fig, colors, _short_labels(runs, labels))
    return fig


def _fig_model_error(runs: list[RunLog], labels: list[str]) -> Any:
    colors = _palette(runs)
    fig = _new((8.5, 6.5))
    axs = fig.subplots(4, 1, sharex=True)
    for j, a in enumerate(axs):
        for i, r in enumerate(runs):
            m = r.model_error
            a.plot(m.t, np.degrees(m.predicted_q[:, j] - m.measured_q[:, j]), color=colors[i])
        a.axhline(0.0, color="k", lw=0.6)
        a.set_ylabel(f"q{j + 1} error [deg]")
        _mark(a, runs, text=j == 0)
    axs[-1].set_xlabel("time [s]")
    axs[0].set_title(
        f"One-step prediction error (predicted - measured) — scenario {_scenario(runs[0])}"
    )
    _legend(fig, colors, _short_labels(runs, labels))
    return fig


# -- NMPC only ---------------------------------------------------------------------------


def _fig_runtime(runs: list[RunLog], labels: list[str]) -> Any:
    colors = _palette(runs)
    fig = _new((9.0, 4.0))
    a1, a2 = fig.subplots(1, 2, width_ratios=(2, 1))
    Ts = run_workflow(runs[0]).Ts
    lo = math.inf
    for i, r in enumerate(runs):
        s = 1e3 * step_times(r)
        if s.size:
            a1.plot(r.control.t, s, color=colors[i], marker=".", ms=2, lw=0.8)
            x = np.sort(s)
            a2.step(x, np.arange(1, x.size + 1) / x.size, where="post", color=colors[i])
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
    _legend(fig, colors, labels)
    return fig


def _fig_cost(runs: list[RunLog], labels: list[str]) -> Any:
    rows = _rows(runs)
    colors = _palette(runs)
    fig = _new((8.5, 2.0 * len(rows) + 0.9))
    axs = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for (scen, idx), ax in zip(rows, axs, strict=True):
        for i in idx:
            ax.plot(runs[i].control.t, runs[i].control.cost, color=colors[i])
        _mark(ax, [runs[i] for i in idx], text=True)
        ax.set_ylabel(f"{scen}\ncost J [-]")
        ax.set_yscale("symlog", linthresh=1.0)
    axs[0].set_title("NMPC cost at the solution (eq. 10)")
    axs[-1].set_xlabel("time [s]")
    _legend(fig, colors, [_controller(r) for r in runs])
    return fig


#: the figures in report order
FIGURES: tuple[FigureSpec, ...] = (
    FigureSpec(
        "fig1_path",
        "Fig. 1 — end-effector path (coloured) vs the reference path (black) with the "
        "obstacles, in 3-D and seen along x onto the path plane (cf. paper Fig. 8, 9). "
        "Axis limits come from the path and the obstacles; parts of a path outside them are not drawn.",
        _fig_path,
        per_scenario=True,
    ),
    FigureSpec(
        "fig2_tracking_error",
        "Fig. 2 — tracking error and path deviation vs time, one row per scenario (shaded: warm-up, not in the metrics).",
        _fig_tracking,
    ),
    FigureSpec(
        "fig3_joints",
        "Fig. 3 — joint positions (cf. paper Fig. 11) and joint velocities with their bounds.",
        _fig_joints,
        per_scenario=True,
    ),
    FigureSpec(
        "fig4_voltages",
        "Fig. 4 — input voltages with their bounds.",
        _fig_voltages,
        per_scenario=True,
    ),
    FigureSpec(
        "fig5_clearance",
        "Fig. 5 — minimum clearance to the obstacles, one row per scenario.",
        _fig_clearance,
    ),
    FigureSpec(
        "fig6_model_error",
        "Fig. 6 — one-step prediction error per joint (online adaptation).",
        _fig_model_error,
        per_scenario=True,
    ),
    FigureSpec(
        "fig7_runtime",
        "Fig. 7 — NMPC runtime per step against the sampling time (cf. paper Fig. 12) and its distribution; NMPC controllers only.",
        _fig_runtime,
        nmpc_only=True,
    ),
    FigureSpec(
        "fig8_cost",
        "Fig. 8 — NMPC cost vs time, one row per scenario; NMPC controllers only.",
        _fig_cost,
        nmpc_only=True,
    ),
)


def _slug(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-") or "run"


def figure_plan(runs: list[RunLog]) -> list[tuple[str, str, FigureSpec, list[int]]]:
    """The figures the report of ``runs`` has: ``(file stem, caption, spec, run indices)``.
    A per-scenario figure is named ``<spec>_<scenario>``; an NMPC-only figure with no
    NMPC run is left out."""
    plan = []
    groups = scenario_groups(runs)
    for spec in FIGURES:
        idx = list(range(len(runs)))
        if spec.nmpc_only:
            idx = [i for i in idx if _controller(runs[i]) not in NON_NMPC_CONTROLLERS]
            if not idx:
                continue
        if spec.per_scenario:
            for scen, members in groups.items():
                sel = [i for i in members if i in idx]
                if sel:
                    plan.append(
                        (
                            f"{spec.name}_{_slug(scen)}",
                            f"{spec.caption} Scenario {scen}.",
                            spec,
                            sel,
                        )
                    )
        else:
            plan.append((spec.name, spec.caption, spec, idx))
    return plan


def render_figures(
    runs: list[RunLog],
    out_dir: Path,
    formats: tuple[str, ...],
    dpi: int = 120,
    pdf_pages: Any | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[RenderedFigure]:
    """Draw every figure of :func:`figure_plan` for ``runs`` into ``out_dir`` in each
    image format of ``formats`` (png, svg, pdf); returns the figures in report order.
    ``pdf_pages`` (a matplotlib ``PdfPages``) also gets each figure as a page;
    ``progress(done, total)`` is called after each figure."""
    import matplotlib

    labels = run_labels(runs)
    plan = figure_plan(runs)
    written: list[RenderedFigure] = []
    meta = {
        "png": {"Software": None},
        "svg": {"Date": None},
        "pdf": {"CreationDate": None, "ModDate": None},
    }
    with matplotlib.rc_context(_STYLE):
        for k, (name, caption, spec, idx) in enumerate(plan):
            fig = spec.build([runs[i] for i in idx], [labels[i] for i in idx])
            files = []
            for fmt in formats:
                f = out_dir / f"{name}.{fmt}"
                fig.savefig(f, format=fmt, dpi=dpi, metadata=meta.get(fmt))
                files.append(f)
            if pdf_pages is not None:
                pdf_pages.savefig(fig)
            written.append(RenderedFigure(name, caption, tuple(files)))
            if progress is not None:
                progress(k + 1, len(plan))
    return written
