"""Run metrics from a :class:`~nmpc.data.runlog.RunLog` (definitions: ``docs/metrics.md``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from nmpc import NmpcError
from nmpc.data.runlog import (
    EVENT_PARAM_CHANGE,
    EVENT_PAYLOAD_CHANGE,
    EVENT_SOLVER_FALLBACK,
    RunEvent,
    RunLog,
)
from nmpc.workflows.schema import Workflow, WorkflowError, parse_workflow

__all__ = [
    "DQ_TOL",
    "Q_TOL",
    "METRIC_UNITS",
    "V_TOL",
    "compute_metrics",
    "nn_error",
    "run_workflow",
    "scenario_events",
    "step_times",
]

#: tolerance on |V| > V_max [V] and on |dq| > dq_max [rad/s] before a sample counts as a violation
V_TOL = 1e-6
DQ_TOL = 1e-9
#: tolerance on a joint position beyond the joint limits before a sample counts [rad] (0.1 deg)
Q_TOL = math.radians(0.1)

#: metric name -> (label, unit, scale for display)
METRIC_UNITS: dict[str, tuple[str, str, float]] = {
    "duration_s": ("simulated time", "s", 1.0),
    "rms_tracking_error_m": ("RMS tracking error", "mm", 1e3),
    "max_tracking_error_m": ("max tracking error", "mm", 1e3),
    "final_tracking_error_m": ("final tracking error", "mm", 1e3),
    "rms_path_deviation_m": ("RMS path deviation", "mm", 1e3),
    "max_path_deviation_m": ("max path deviation", "mm", 1e3),
    "min_clearance_m": ("min clearance", "mm", 1e3),
    "collision_count": ("collisions", "", 1.0),
    "time_in_collision_s": ("time in collision", "s", 1.0),
    "clearance_below_min_count": ("samples below min_clearance", "", 1.0),
    "voltage_violation_count": ("voltage violations", "samples", 1.0),
    "velocity_violation_count": ("velocity violations", "samples", 1.0),
    "joint_limit_violation_count": ("joint-limit violations", "samples", 1.0),
    "violation_count": ("constraint violations", "samples", 1.0),
    "fallback_count": ("solver fallbacks", "", 1.0),
    "runtime_median_s": ("step time median", "ms", 1e3),
    "runtime_p99_s": ("step time p99", "ms", 1e3),
    "runtime_max_s": ("step time max", "ms", 1e3),
    "runtime_fraction_under_Ts": ("steps under Ts", "%", 100.0),
    "solve_time_median_s": ("latency (solve) median", "ms", 1e3),
    "solve_time_p99_s": ("latency (solve) p99", "ms", 1e3),
    "nn_rms_error_rad": ("NN one-step RMS error", "mrad", 1e3),
    "recovery_time_s": ("recovery time after payload change", "s", 1.0),
    "settling_time_s": ("settling time after payload change", "s", 1.0),
}


def run_workflow(run: RunLog) -> Workflow:
    """The run's workflow from its metadata; the schema defaults if it has none."""
    if not run.workflow:
        return Workflow()
    try:
        return parse_workflow(run.workflow, source=f"{run.path.name} metadata")
    except WorkflowError as err:
        raise NmpcError(f"cannot use the workflow recorded in {run.path}: {err}") from None


def scenario_events(run: RunLog) -> list[RunEvent]:
    """Plant-changing events (``parameter_change``, and the older ``payload_change``), by
    time; the controller's own events (solver and learner fallbacks, the safety tube, the
    posture plan) are not scenario events."""
    kinds = (EVENT_PARAM_CHANGE, EVENT_PAYLOAD_CHANGE)
    return sorted((e for e in run.events if e.kind in kinds), key=lambda e: e.t)


def step_times(run: RunLog) -> np.ndarray:
    """Wall time of each control step: solve + preparation of the next (split RTI) + online
    update [s], (N,)."""
    return run.control.solve_time_s + run.control.prepare_time_s + run.control.learn_time_s


def nn_error(run: RunLog) -> np.ndarray:
    """Euclidean norm of the one-step prediction error per ``/model/error`` row [rad], (N,)."""
    return np.linalg.norm(run.model_error.predicted_q - run.model_error.measured_q, axis=1)


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _rms(x: np.ndarray) -> float | None:
    return _f(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _recovery(
    t: np.ndarray, e: np.ndarray, t_e: float, t_next: float, n_w: int, threshold: float | None
) -> float | None:
    """Trailing-window recovery time (``docs/metrics.md``); None if not recovered."""
    if threshold is None:
        return None
    idx = np.flatnonzero((t >= t_e) & (t < t_next))
    if idx.size < n_w:
        return None
    seg_t, seg_e = t[idx], e[idx]
    r = np.sqrt(
        np.convolve(np.square(seg_e), np.ones(n_w) / n_w, mode="valid")
    )  # r[j] ends at j+n_w-1
    above = np.flatnonzero(r > threshold)
    if above.size == 0:
        return 0.0
    after = np.flatnonzero(r[above[0] :] <= threshold)
    if after.size == 0:
        return None
    return _f(seg_t[above[0] + after[0] + n_w - 1] - t_e)


def _settling(
    t: np.ndarray, e: np.ndarray, t_e: float, t_next: float, bound: float | None
) -> float | None:
    """Time after ``t_e`` from which ``e`` stays at or under ``bound`` until the segment
    ends (``docs/metrics.md``); 0 if it never exceeds it, None if it ends above it."""
    if bound is None:
        return None
    idx = np.flatnonzero((t >= t_e) & (t < t_next))
    if idx.size == 0:
        return None
    above = np.flatnonzero(e[idx] > bound)
    if above.size == 0:
        return 0.0
    if above[-1] + 1 >= idx.size:
        return None
    return _f(t[idx[above[-1] + 1]] - t_e)


def compute_metrics(
    run: RunLog,
    recovery_window_s: float = 2.0,
    event_window_s: float = 5.0,
    settling_floor_m: float = 0.005,
) -> dict[str, Any]:
    """All run metrics as a JSON-able dict (SI units; ``None`` where undefined).

    ``recovery_window_s`` is the trailing window of the recovery time [s];
    ``event_window_s`` the windows of the NN error just after / at the end of the
    segment after each event [s]; ``settling_floor_m`` the smallest band of the
    settling time [m]. Definitions: ``docs/metrics.md``.
    """
    if recovery_window_s <= 0 or event_window_s <= 0:
        raise NmpcError("recovery_window_s and event_window_s must be > 0")
    wf = run_workflow(run)
    Ts, warmup = wf.Ts, wf.simulate.warmup_s
    V_max = wf.controller.V_max
    dq_max = math.radians(wf.controller.dq_max_deg_s)
    ref, cl, st, ctl, me = run.reference, run.clearance, run.state, run.control, run.model_error
    out: dict[str, Any] = {
        "label": run.label,
        "status": run.status,
        "truncated": bool(run.truncated),
        "duration_s": _f(run.t_end),
        "Ts_s": Ts,
        "warmup_s": warmup,
        "control_steps": int(ctl.t.size),
    }

    win = ref.t >= warmup
    e, d = ref.tracking_error_m[win], ref.path_deviation_m[win]
    out["rms_tracking_error_m"] = _rms(e)
    out["max_tracking_error_m"] = _f(e.max()) if e.size else None
    out["final_tracking_error_m"] = _f(e[-1]) if e.size else None
    out["rms_path_deviation_m"] = _rms(d)
    out["max_path_deviation_m"] = _f(d.max()) if d.size else None
    out["final_path_deviation_m"] = _f(d[-1]) if d.size else None

    c = cl.min_clearance_m
    fin = c[np.isfinite(c)]  # NaN/null: no obstacle to measure
    out["min_clearance_m"] = _f(fin.min()) if fin.size else None
    inside = c < 0.0
    entries = inside & ~np.concatenate([[False], inside[:-1]])
    out["collision_count"] = int(entries.sum())
    if c.size:
        dt = np.diff(cl.t)
        last = float(np.median(dt)) if dt.size else 0.0
        out["time_in_collision_s"] = _f(np.sum(np.append(dt, last)[inside]))
    else:
        out["time_in_collision_s"] = 0.0
    out["clearance_below_min_count"] = int(np.sum(c < wf.controller.min_clearance))

    out["voltage_violation_count"] = int(np.sum(np.any(np.abs(ctl.V) > V_max + V_TOL, axis=1)))
    out["velocity_violation_count"] = int(np.sum(np.any(np.abs(st.dq) > dq_max + DQ_TOL, axis=1)))
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    outside = np.any((st.q < lo - Q_TOL) | (st.q > hi + Q_TOL), axis=1) if st.q.size else st.q
    out["joint_limit_violation_count"] = int(np.sum(outside))
    out["violation_count"] = (
        out["voltage_violation_count"]
        + out["velocity_violation_count"]
        + out["joint_limit_violation_count"]
    )
    out["fallback_count"] = sum(1 for ev in run.events if ev.kind == EVENT_SOLVER_FALLBACK)

    s = step_times(run)
    out["runtime_median_s"] = _f(np.median(s)) if s.size else None
    out["runtime_p99_s"] = _f(np.percentile(s, 99)) if s.size else None
    out["runtime_max_s"] = _f(s.max()) if s.size else None
    out["runtime_fraction_under_Ts"] = _f(np.mean(s < Ts)) if s.size else None
    out["solve_time_median_s"] = _f(np.median(ctl.solve_time_s)) if s.size else None
    out["learn_time_median_s"] = _f(np.median(ctl.learn_time_s)) if s.size else None
    out["solve_time_p99_s"] = _f(np.percentile(ctl.solve_time_s, 99)) if s.size else None
    out["prepare_time_median_s"] = _f(np.median(ctl.prepare_time_s)) if s.size else None

    nn = nn_error(run)
    out["nn_rms_error_rad"] = _rms(nn)
    out["nn_rms_error_per_joint_rad"] = (
        [_f(v) for v in np.sqrt(np.mean(np.square(me.predicted_q - me.measured_q), axis=0))]
        if nn.size
        else None
    )

    n_w = max(1, int(round(recovery_window_s / Ts)))
    events = scenario_events(run)
    ev_out: list[dict[str, Any]] = []
    for i, ev in enumerate(events):
        t_prev = events[i - 1].t if i > 0 else 0.0
        t_next = events[i + 1].t if i + 1 < len(events) else math.inf
        lo = max(warmup, t_prev)
        before = nn[(me.t >= lo) & (me.t < ev.t)]
        seg = (me.t >= ev.t) & (me.t < t_next)
        seg_end = float(me.t[seg].max()) if seg.any() else ev.t
        e_before = ref.tracking_error_m[(ref.t >= lo) & (ref.t < ev.t)]
        rms_before = _rms(e_before)
        max_before = float(e_before.max()) if e_before.size else None
        ev_out.append(
            {
                "t": ev.t,
                "kind": ev.kind,
                "detail": ev.detail,
                "nn_rms_before_rad": _rms(before),
                "nn_rms_after_first_rad": _rms(nn[seg & (me.t < ev.t + event_window_s)]),
                "nn_rms_after_last_rad": _rms(nn[seg & (me.t > seg_end - event_window_s)]),
                "tracking_rms_before_m": rms_before,
                "tracking_rms_after_m": _rms(
                    ref.tracking_error_m[(ref.t >= ev.t) & (ref.t < t_next)]
                ),
                "recovery_time_s": _recovery(
                    ref.t, ref.tracking_error_m, ev.t, t_next, n_w, rms_before
                ),
                "tracking_max_before_m": _f(max_before),
                "settling_time_s": _settling(
                    ref.t,
                    ref.tracking_error_m,
                    ev.t,
                    t_next,
                    None if max_before is None else max(max_before, settling_floor_m),
                ),
            }
        )
    out["events"] = ev_out
    out["recovery_window_s"] = recovery_window_s
    out["settling_floor_m"] = settling_floor_m
    out["event_window_s"] = event_window_s
    payload = [x for x in ev_out if "payload_mass" in x["detail"]] or ev_out
    out["recovery_time_s"] = payload[0]["recovery_time_s"] if payload else None
    out["settling_time_s"] = payload[0]["settling_time_s"] if payload else None
    return out
