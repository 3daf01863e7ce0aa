"""The excitation policy and the supervisor's rules (pure numpy, no plant)."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc.data.collect import ExcitationPolicy, Supervisor
from nmpc.workflows.schema import CollectConfig

CFG = CollectConfig()


def _run(seed: int, steps: int = 200, cfg: CollectConfig = CFG) -> tuple[np.ndarray, np.ndarray]:
    pol = ExcitationPolicy(cfg, 24.0, np.random.default_rng(seed))
    q = pol.start_posture()
    pol.reset(q)
    Vs, targets = [], []
    for _ in range(steps):
        Vs.append(pol.propose(q, np.zeros(4)))
        targets.append(pol.target.copy())
    return np.array(Vs), np.array(targets)


def test_deterministic_by_seed():
    a, ta = _run(3)
    b, tb = _run(3)
    c, _ = _run(4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ta, tb)
    assert not np.allclose(a, c)


def test_start_postures_and_targets_stay_in_inner_box():
    cfg = CollectConfig(target_walk_deg=90.0)  # large steps exercise the reflection
    pol = ExcitationPolicy(cfg, 24.0, np.random.default_rng(0))
    lo = np.radians(cfg.q_low_deg) + np.radians(cfg.edge_margin_deg)
    hi = np.radians(cfg.q_high_deg) - np.radians(cfg.edge_margin_deg)
    starts = np.array([pol.start_posture() for _ in range(500)])
    assert np.all(starts >= lo) and np.all(starts <= hi)
    _, targets = _run(1, 2000, cfg)
    assert np.all(targets >= lo - 1e-12) and np.all(targets <= hi + 1e-12)
    # the walk actually explores the inner box (reflection does not pin it to an edge)
    assert np.all(targets.max(0) - targets.min(0) > 0.8 * (hi - lo))


def test_voltage_bounds_and_pull():
    V, _ = _run(2, 2000)
    assert np.all(np.abs(V) <= 24.0)
    cfg = CollectConfig(step_amplitude_V=0.0)  # no random steps: pure proportional pull
    pol = ExcitationPolicy(cfg, 24.0, np.random.default_rng(0))
    q = np.radians([10.0, 40.0, -60.0, -20.0])
    pol.reset(q)
    v = pol.propose(q, np.zeros(4))
    np.testing.assert_allclose(v, cfg.target_gain_V_per_rad * (pol.target - q))


def test_small_amplitudes_are_common():
    """Amplitude = A * u^2: P(amp < 0.1 A) = sqrt(0.1) ~ 0.32 (the near-hold share)."""
    cfg = CollectConfig(target_gain_V_per_rad=0.0, hold_probability=0.0, amplitude_hold_steps=1.0)
    V, _ = _run(5, 20000, cfg)
    # with no pull and fresh u each step, |V| = amp * |u|, u ~ U(-1, 1)
    frac_small = np.mean(np.abs(V) < 0.1 * cfg.step_amplitude_V)
    # oracle: P(amp*|u| < 0.1 A) for amp = A s^2, s, |u| ~ U(0,1), by numerical integration
    s = np.linspace(0, 1, 4001)[1:]
    p = np.mean(np.minimum(1.0, 0.1 / s**2))
    assert frac_small == pytest.approx(p, abs=0.02)


def test_outward_steps_dropped_near_edge():
    cfg = CollectConfig(target_walk_deg=0.0)
    pol = ExcitationPolicy(cfg, 24.0, np.random.default_rng(0))
    low = np.radians(cfg.q_low_deg)
    q = low + np.radians(2.0)  # inside the edge margin of every joint
    pol.reset(np.radians([0.0, 45.0, -60.0, -45.0]))
    for _ in range(200):
        v = pol.propose(q, np.zeros(4))
        assert np.all(v >= pol.pull(q) - 1e-12)  # nothing pushes further out


def test_supervisor_violations_and_fallback():
    sup = Supervisor(CFG, 24.0)
    lo, hi = sup.q_low, sup.q_high
    mid = 0.5 * (lo + hi)
    q = mid.copy()
    q[0] = lo[0] - 0.01
    q[2] = hi[2] + 0.01
    dq = np.zeros(4)
    dq[3] = -1.01 * sup.dq_max
    viol = sup.violations(q, dq)
    np.testing.assert_array_equal(viol, [-1, 0, 1, -1])
    assert not sup.violations(mid, np.zeros(4)).any()
    current = np.array([-5.0, 2.0, 5.0, -7.0])
    pull = np.array([1.0, 1.0, -1.0, 0.5])
    f1 = sup.fallback(1, current, pull, current, viol)
    np.testing.assert_array_equal(f1, [1.0, 2.0, -1.0, 0.5])
    f3 = sup.fallback(3, current, pull, f1, viol)  # pull plus 2 V back into the box
    np.testing.assert_array_equal(f3, [3.0, 2.0, -3.0, 2.5])


def _pi_cfg(Ti: float) -> CollectConfig:
    return CollectConfig(step_amplitude_V=0.0, target_walk_deg=0.0, target_integral_time_s=Ti)


def test_pi_pull_integrates_the_error_within_the_voltage_range():
    """Held error e: V_n = kp e (1 + n Ts / Ti) (closed form), the integral part capped at
    V_max (no wind-up)."""
    Ts, Ti, V_max = 0.1, 2.0, 24.0
    cfg = _pi_cfg(Ti)
    kp = cfg.target_gain_V_per_rad
    pol = ExcitationPolicy(cfg, V_max, np.random.default_rng(0), Ts)
    target = np.radians([10.0, 40.0, -60.0, -20.0])
    pol.reset(target)
    q = target - np.radians([10.0, -20.0, 5.0, 30.0])  # held: the arm does not move
    e = target - q
    for n in range(1, 31):
        V = pol.propose(q, np.zeros(4))
        np.testing.assert_allclose(V, kp * e * (1.0 + n * Ts / Ti), rtol=1e-12)
    for _ in range(5000):
        V = pol.propose(q, np.zeros(4))
    integral = pol.pull(q) - kp * e
    np.testing.assert_allclose(np.abs(integral), V_max)  # capped, each joint's sign of e
    np.testing.assert_array_equal(np.sign(integral), np.sign(e))
    pol.reset(target)  # a new episode starts without the old integral
    np.testing.assert_allclose(pol.pull(target), 0.0, atol=1e-15)


def test_pi_pull_removes_the_offset_a_load_leaves_to_the_p_pull():
    """A joint that moves like a velocity source against a load, q+ = q + c Ts (V - d):
    the proportional pull settles at the error d / kp (closed form), the PI pull at none."""
    Ts, c, V_max = 0.1, 0.3, 24.0
    d = np.array([0.0, 10.0, -6.0, 3.0])  # the holding voltage of each joint [V]
    target = np.radians([0.0, 90.0, -100.0, -30.0])
    out = {}
    for Ti in (0.0, 1.0):
        cfg = _pi_cfg(Ti)
        pol = ExcitationPolicy(cfg, V_max, np.random.default_rng(0), Ts)
        pol.reset(target)
        q = target.copy()
        for _ in range(600):
            q = q + c * Ts * (pol.propose(q, np.zeros(4)) - d)
        out[Ti] = target - q
    np.testing.assert_allclose(out[0.0], d / CollectConfig().target_gain_V_per_rad, rtol=1e-6)
    np.testing.assert_allclose(out[1.0], 0.0, atol=1e-6)


def test_pi_pull_needs_the_sample_time():
    with pytest.raises(ValueError, match="Ts"):
        ExcitationPolicy(_pi_cfg(1.0), 24.0, np.random.default_rng(0))
