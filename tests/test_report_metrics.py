"""Metrics read from a synthetic MCAP equal metrics computed directly from the known arrays
(plain-Python loops written from docs/metrics.md, independent of nmpc.report.metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc.data.runlog import RunWriter, read_run
from nmpc.report import compute_metrics
from nmpc.workflows.schema import builtin_workflow

RATE, TS, T_END, T_EV = 50.0, 0.5, 40.0, 20.0
WARMUP, V_MAX, DQ_MAX = 2.0, 24.0, math.radians(400.0)


def _synthetic(rng: np.random.Generator) -> dict:
    n = int(T_END * RATE) + 1
    t = np.arange(n) / RATE
    kc = np.arange(0, n, int(TS * RATE))
    tc = t[kc]
    m = kc.size
    err = np.where(tc < T_EV, rng.uniform(0.005, 0.015, m), rng.uniform(0.002, 0.008, m))
    err[(tc >= T_EV) & (tc < T_EV + 3.0)] = 0.05
    err[tc < WARMUP] = 1.0  # excluded by the warm-up
    dev = 0.5 * err + rng.uniform(0, 1e-3, m)
    clr = 0.1 + 0.02 * np.sin(t)
    clr[100:110] = -0.01
    clr[300:305] = -0.002
    clr[306] = 0.01  # below min_clearance (0.02), not a collision
    clr[-1] = -0.003  # a collision that is still going on at the end
    dq = rng.uniform(-1, 1, (n, 4))
    dq[[50, 51, 400, 700, 1500], [0, 1, 2, 3, 0]] = [7.1, -7.2, 7.5, -8.0, 7.0]  # > 6.98 rad/s
    q = np.zeros((n, 4))
    q[[60, 61, 800], [1, 1, 3]] = [math.radians(131.0), math.radians(135.0), math.radians(-141.0)]
    q[900, 2] = math.radians(10.05)  # beyond q_max = 10 deg, but inside the 0.1 deg tolerance
    V = rng.uniform(-20, 20, (m, 4))
    V[[3, 10, 40], [0, 2, 3]] = [24.5, -30.0, 25.0]
    V[5, 1] = V_MAX + 1e-9  # inside the tolerance
    solve = rng.uniform(1e-3, 5e-3, m)
    solve[[7, 60]] = [0.6, 0.8]  # over Ts
    learn = rng.uniform(0, 1e-3, m)
    mq = rng.standard_normal((m, 4))
    scale = np.where(tc < T_EV, 0.01, np.where(tc < T_EV + 5.0, 0.05, 0.005))
    pq = mq + scale[:, None] * rng.standard_normal((m, 4))
    return {
        "t": t,
        "kc": kc,
        "tc": tc,
        "err": err,
        "dev": dev,
        "clr": clr,
        "dq": dq,
        "q": q,
        "V": V,
        "solve": solve,
        "learn": learn,
        "mq": mq,
        "pq": pq,
    }


def _write(path, a: dict) -> None:
    wf = builtin_workflow("paper")
    meta = {"workflow": wf.to_json(), "scenario": "payload", "controller": "neuro", "seed": "0"}
    z3 = np.zeros(3)
    with RunWriter(path, meta) as log:
        c = 0
        for i, t in enumerate(a["t"]):
            if c < a["kc"].size and a["kc"][c] == i:
                if t == T_EV:
                    log.event(t, "parameter_change", {"payload_mass": 20.0})
                if c == 30:
                    log.event(t, "solver_fallback", {"status": "nonfinite"})
                # the controller's own events are not scenario events: they neither show
                # up in `events` nor cut the segments of the payload event
                if c == 0:
                    log.event(t, "posture_plan", {"planned": True})
                if c == 1:
                    log.event(t, "safety_margin", {"engaged": True, "margin_m": 0.01})
                if c == 41:
                    log.event(t, "learner_fallback", {"error": "LinAlgError"})
                log.control(t, a["V"][c], 1.0, "ok", 2, a["solve"][c], a["learn"][c])
                log.reference(t, z3, a["err"][c], a["dev"][c])
                log.model_error(t, a["pq"][c], a["mq"][c])
                c += 1
            log.plant_state(t, a["q"][i], a["dq"][i], z3, 0.0, np.zeros((5, 3)))
            log.clearance(t, a["clr"][i], [a["clr"][i], 1.0])


def _rms(xs) -> float:
    xs = list(xs)
    return math.sqrt(sum(x * x for x in xs) / len(xs))


def _oracle(a: dict, window_s: float = 2.0, ev_window_s: float = 5.0) -> dict:
    tc, err, dev = list(a["tc"]), list(a["err"]), list(a["dev"])
    kept = [i for i, t in enumerate(tc) if t >= WARMUP]
    o = {
        "rms_tracking_error_m": _rms(err[i] for i in kept),
        "max_tracking_error_m": max(err[i] for i in kept),
        "final_tracking_error_m": err[kept[-1]],
        "rms_path_deviation_m": _rms(dev[i] for i in kept),
        "max_path_deviation_m": max(dev[i] for i in kept),
        "final_path_deviation_m": dev[kept[-1]],
    }
    t, clr = list(a["t"]), list(a["clr"])
    o["min_clearance_m"] = min(clr)
    entries, inside_time = 0, 0.0
    for i, c in enumerate(clr):
        if c < 0:
            if i == 0 or clr[i - 1] >= 0:
                entries += 1
            inside_time += (t[i + 1] - t[i]) if i + 1 < len(t) else 1.0 / RATE
    o["collision_count"] = entries
    o["time_in_collision_s"] = inside_time
    o["clearance_below_min_count"] = sum(1 for c in clr if c < 0.02)
    o["voltage_violation_count"] = sum(
        1 for row in a["V"] if any(abs(v) > V_MAX + 1e-6 for v in row)
    )
    o["velocity_violation_count"] = sum(1 for row in a["dq"] if any(abs(v) > DQ_MAX for v in row))
    lo_deg, hi_deg = (-60.0, -20.0, -160.0, -140.0), (60.0, 130.0, 10.0, 70.0)  # paper [collect]
    o["joint_limit_violation_count"] = sum(
        1
        for row in a["q"]
        if any(
            math.degrees(v) < lo - 0.1 or math.degrees(v) > hi + 0.1
            for v, lo, hi in zip(row, lo_deg, hi_deg, strict=True)
        )
    )
    o["violation_count"] = (
        o["voltage_violation_count"]
        + o["velocity_violation_count"]
        + o["joint_limit_violation_count"]
    )
    o["fallback_count"] = 1
    steps = sorted(s + u for s, u in zip(a["solve"], a["learn"], strict=True))
    n = len(steps)
    o["runtime_median_s"] = (steps[n // 2] + steps[(n - 1) // 2]) / 2
    pos = 0.99 * (n - 1)  # linear interpolation between order statistics
    lo = int(math.floor(pos))
    o["runtime_p99_s"] = steps[lo] + (pos - lo) * (steps[min(lo + 1, n - 1)] - steps[lo])
    o["runtime_max_s"] = steps[-1]
    o["runtime_fraction_under_Ts"] = sum(1 for s in steps if s < TS) / n
    nn = [
        math.sqrt(sum((p - q) ** 2 for p, q in zip(pr, me, strict=True)))
        for pr, me in zip(a["pq"], a["mq"], strict=True)
    ]
    o["nn_rms_error_rad"] = _rms(nn)
    o["nn_rms_error_per_joint_rad"] = [
        _rms(a["pq"][i][j] - a["mq"][i][j] for i in range(len(nn))) for j in range(4)
    ]
    ev = {
        "nn_rms_before_rad": _rms(nn[i] for i, x in enumerate(tc) if WARMUP <= x < T_EV),
        "nn_rms_after_first_rad": _rms(
            nn[i] for i, x in enumerate(tc) if T_EV <= x < T_EV + ev_window_s
        ),
        "nn_rms_after_last_rad": _rms(nn[i] for i, x in enumerate(tc) if x > tc[-1] - ev_window_s),
        "tracking_rms_before_m": _rms(err[i] for i, x in enumerate(tc) if WARMUP <= x < T_EV),
        "tracking_rms_after_m": _rms(err[i] for i, x in enumerate(tc) if x >= T_EV),
    }
    # recovery: trailing windows of n_w samples lying entirely after the event
    n_w = round(window_s / TS)
    after = [i for i, x in enumerate(tc) if x >= T_EV]
    thr = ev["tracking_rms_before_m"]
    went_above, rec = False, None
    for j in range(n_w - 1, len(after)):
        r = _rms(err[after[k]] for k in range(j - n_w + 1, j + 1))
        if r > thr:
            went_above = True
        elif went_above:
            rec = tc[after[j]] - T_EV
            break
    ev["recovery_time_s"] = rec if went_above else 0.0
    # settling: from the sample after the last one above the largest pre-event error
    mx = max(err[i] for i, x in enumerate(tc) if WARMUP <= x < T_EV)
    ev["tracking_max_before_m"] = mx
    mx = max(mx, 0.005)  # the settling band's floor
    last = max((j for j, i in enumerate(after) if err[i] > mx), default=None)
    if last is None:
        ev["settling_time_s"] = 0.0
    else:
        ev["settling_time_s"] = tc[after[last + 1]] - T_EV if last + 1 < len(after) else None
    o["events"] = [ev]
    o["recovery_time_s"] = ev["recovery_time_s"]
    o["settling_time_s"] = ev["settling_time_s"]
    return o


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    rng = np.random.default_rng(1234)
    a = _synthetic(rng)
    p = tmp_path_factory.mktemp("m") / "syn.mcap"
    _write(p, a)
    return a, compute_metrics(read_run(p))


def test_every_metric_matches_the_direct_computation(synthetic):
    a, got = synthetic
    want = _oracle(a)
    want_events = want.pop("events")
    for key, val in want.items():
        assert got[key] == pytest.approx(val, rel=1e-9, abs=1e-12), key
    assert len(got["events"]) == 1  # fallbacks, the tube, the posture plan are not scenario events
    ev = got["events"][0]
    assert ev["t"] == T_EV and ev["detail"] == {"payload_mass": 20.0}
    for key, val in want_events[0].items():
        assert ev[key] == pytest.approx(val, rel=1e-9, abs=1e-12), key


def test_hand_checked_values(synthetic):
    """Values derived by hand from the construction of the synthetic arrays."""
    _, got = synthetic
    assert got["collision_count"] == 3
    assert got["time_in_collision_s"] == pytest.approx(16 / RATE)
    assert got["voltage_violation_count"] == 3
    assert got["velocity_violation_count"] == 5
    assert got["joint_limit_violation_count"] == 3
    assert got["max_tracking_error_m"] == pytest.approx(0.05)  # warm-up samples (1.0) excluded
    # error 0.05 at 20.0..22.5 s, then <= 0.008 (pre-event RMS ~ 0.0104): one 0.05 sample keeps
    # a 4-sample window above it, so the first window under it is 23.0..24.5 s -> 4.5 s
    assert got["recovery_time_s"] == pytest.approx(4.5)
    # ... while the error itself is back within the pre-event envelope (<= 0.015) at 23.0 s
    assert got["settling_time_s"] == pytest.approx(3.0)
    assert got["runtime_fraction_under_Ts"] == pytest.approx(1 - 2 / 81)
    assert got["min_clearance_m"] == pytest.approx(-0.01)
    assert got["truncated"] is False and got["control_steps"] == 81


def test_truncated_run_metrics_cover_what_was_logged(tmp_path):
    rng = np.random.default_rng(5)
    a = _synthetic(rng)
    p = tmp_path / "syn.mcap"
    _write(p, a)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    run = read_run(cut)
    m = compute_metrics(run)
    assert m["truncated"] and m["duration_s"] < T_END
    k = run.reference.t.size
    kept = [e for e, t in zip(a["err"][:k], a["tc"][:k], strict=True) if t >= WARMUP]
    assert m["rms_tracking_error_m"] == pytest.approx(_rms(kept))


def test_sweep_table_has_a_column_for_every_metric(synthetic):
    """`nmpc sweep` keeps every metric of compute_metrics (``status`` as ``run_status``)."""
    from nmpc.workflows.sweep import METRIC_COLUMNS

    _, got = synthetic
    keys = {"run_status" if k == "status" else k for k in got}
    assert keys == set(METRIC_COLUMNS)


@pytest.mark.parametrize(
    "e,want",
    [
        ([0.1, 0.2, 0.1, 0.3], 0.0),  # never above the bound 0.5
        ([0.9, 0.6, 0.2, 0.7, 0.1, 0.2], 2.0),  # last above at 1.5 s: within from 2.0 s
        ([0.1, 0.2, 0.1, 0.9], None),  # above at the end: not settled
    ],
)
def test_settling_time_cases(e: list[float], want: float | None) -> None:
    from nmpc.report.metrics import _settling

    t = 10.0 + 0.5 * np.arange(len(e))
    got = _settling(np.r_[9.5, t], np.r_[5.0, e], 10.0, math.inf, 0.5)  # 9.5 s: before
    assert got == (None if want is None else pytest.approx(want))


def test_settling_band_has_a_floor(tmp_path) -> None:
    """The settling band is max(pre-event max, settling_floor_m): the synthetic run
    (pre-event max <= 0.015, error 0.05 until 22.5 s) settles at 3.0 s with floors of
    5 mm and 2 cm, and with a 6 cm floor the error never leaves the band (0)."""
    rng = np.random.default_rng(1234)
    p = tmp_path / "syn.mcap"
    _write(p, _synthetic(rng))
    run = read_run(p)
    assert compute_metrics(run)["settling_time_s"] == pytest.approx(3.0)
    assert compute_metrics(run, settling_floor_m=0.06)["settling_time_s"] == 0.0
    assert compute_metrics(run, settling_floor_m=0.02)["settling_time_s"] == pytest.approx(3.0)
