"""The layout feasibility check (a continuous collision-free IK branch along the
path) and the random layout generator."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller import geometry as G
from nmpc.controller.closed_loop import preflight
from nmpc.controller.layout import (
    LayoutRules,
    check_layout,
    layout_workflow,
    random_layout,
)
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow, parse_workflow


@pytest.fixture(scope="module")
def paper():
    return builtin_workflow("paper")


def _family(p: np.ndarray, arm: G.Arm, n: int = 3600) -> np.ndarray:
    """Every posture with the end-effector on ``p``, by closed form: the absolute angle
    phi of link 4 sets the wrist, two-link IK (both elbows) the rest."""
    q1 = np.arctan2(p[1], p[0])
    rho, z = np.hypot(p[0], p[1]), p[2]
    out = []
    for phi in np.linspace(-np.pi, np.pi, n, endpoint=False):
        wr, wz = rho - arm.l4 * np.cos(phi), z - arm.l4 * np.sin(phi)
        D = (wr**2 + wz**2 - arm.l2**2 - arm.l3**2) / (2 * arm.l2 * arm.l3)
        if abs(D) > 1:
            continue
        for sgn in (1.0, -1.0):
            q3 = sgn * np.arccos(D)
            q2 = np.arctan2(wz, wr) - np.arctan2(arm.l3 * np.sin(q3), arm.l2 + arm.l3 * np.cos(q3))
            out.append([q1, q2, q3, phi - q2 - q3])
    return np.array(out)


def _ring(wf, p):
    """Twelve spheres on a 12 cm ring around ``p`` in the arm's vertical plane: link 4
    cannot reach ``p`` in any orientation, while the path itself passes clear."""
    d = wf.to_dict()
    d["obstacles"] = [
        {
            "center": (p + 0.12 * np.array([np.cos(a), 0.0, np.sin(a)])).round(4).tolist(),
            "radius": 0.04,
        }
        for a in np.radians(np.arange(0, 360, 30))
    ]
    return parse_workflow(d)


def test_paper_layout_is_feasible(paper) -> None:
    res = check_layout(paper, margin_m=0.01)
    assert res.ok, res.reason
    geom = G.ArmGeometry.from_config(paper.plant, paper.controller.link_radius, paper.obstacles)
    # the branch found is a real one: end-effector on the path, clearance with margin
    assert np.allclose(geom.end_effector(res.postures), res.points, atol=1e-6)
    assert geom.min_clearance(res.postures).min() >= paper.controller.min_clearance + 0.01 - 1e-6


def test_layout_without_collision_free_posture_is_refused(paper, tmp_path) -> None:
    p = np.array([0.5, 0.0, 0.5])  # on the top edge of the paper's rectangle
    wf = _ring(paper, p)
    q0 = np.radians(wf.simulate.q0_deg)
    G.check_task(wf, q0)  # the older checks (reach, path, start posture) all pass
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    fam = _family(p, geom.arm)
    assert np.allclose(geom.end_effector(fam), p, atol=1e-9)
    assert geom.min_clearance(fam).max() < wf.controller.min_clearance  # independent: none exists
    res = check_layout(wf, q0, samples=25, margin_m=0.0)
    assert not res.ok and "no posture within the joint limits with clearance" in res.reason
    with pytest.raises(NmpcError, match="infeasible layout: no posture"):
        preflight(wf, None, "nominal", "jacobian", tmp_path / "run.mcap")
    assert not (tmp_path / "run.mcap").exists()


def test_check_layout_refuses_an_unreachable_path(paper) -> None:
    d = paper.to_dict()
    d["path"]["waypoints"] = [[0.5, -0.3, 0.5], [1.3, 0.0, 0.5]]
    res = check_layout(parse_workflow(d), np.radians(paper.simulate.q0_deg), samples=11)
    assert not res.ok and "beyond the reach" in res.reason


def test_random_layout_reproducible_feasible_and_forces_redundancy(paper) -> None:
    rules = LayoutRules(n_spheres=2, check_samples=41)
    a = random_layout(2, rules)
    b = random_layout(2, rules)
    assert a == b
    assert random_layout(3, rules) != a
    assert len(a.obstacles) == 2 and len(a.waypoints) == 4
    assert all(-180.0 <= v < 180.0 for v in a.q0_deg)  # a posture, not a winding number
    wf = layout_workflow(paper, a.waypoints, a.closed, a.obstacles, a.q0_deg)
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    assert np.linalg.norm(a.waypoints, axis=1).max() <= geom.arm.reach
    res = check_layout(wf, samples=41, margin_m=rules.margin_m)
    assert res.ok, res.reason
    G.check_task(wf, np.radians(a.q0_deg))
    # the start posture kept while spheres were added is the workflow's own start posture
    # (the multi-start search from the natural posture finds the same one)
    dq = (np.degrees(G.start_posture(wf)) - np.asarray(a.q0_deg) + 180.0) % 360.0 - 180.0
    assert np.abs(dq).max() < 1e-3
    # the obstacle-blind natural posture hits an obstacle somewhere along the path
    path = PolylinePath.from_config(wf.path)
    worst, qn = np.inf, None
    for p in path.point_at(np.linspace(0.0, path.length, 41)):
        pref = np.radians(G.NATURAL_POSTURE_DEG)
        pref[0] = np.arctan2(p[1], p[0])
        qn = G.inverse_kinematics(p, pref, geom.arm, q_init=qn)
        worst = min(worst, float(geom.min_clearance(qn)))
    assert worst < wf.controller.min_clearance


def test_layout_rules_validate() -> None:
    with pytest.raises(ValueError):
        LayoutRules(radius=(0.06, 0.04))
    with pytest.raises(ValueError):
        LayoutRules(bogus=1)


def test_a_path_that_needs_postures_beyond_the_joint_limits_is_refused():
    """Every controller honours the joint limits, so a layout is feasible only if its
    collision-free branch stays inside them: the paper rectangle spans azimuths of
    -31 .. +31 deg, which joint 1 limited to -35 .. 10 deg cannot follow."""
    paper = builtin_workflow("paper")
    d = paper.to_dict()
    lo, hi = list(paper.collect.q_low_deg), list(paper.collect.q_high_deg)
    d["controller"]["q_min_deg"] = [-35.0] + lo[1:]
    d["controller"]["q_max_deg"] = [10.0] + hi[1:]
    res = check_layout(parse_workflow(d), np.radians(paper.simulate.q0_deg), samples=41)
    assert not res.ok and "within the joint limits" in res.reason
    d["controller"]["q_min_deg"] = [-20.0] + lo[1:]  # the start posture (-31 deg) is outside
    res = check_layout(parse_workflow(d), np.radians(paper.simulate.q0_deg), samples=41)
    assert not res.ok and "outside the joint limits" in res.reason
    assert check_layout(paper, np.radians(paper.simulate.q0_deg), samples=41).ok


# a layout of `nmpc layout random` (paper workflow, four spheres, 3 cm margin) on which the
# greedy branch-following of the coarse check at the run's own clearance gets stuck
_HARD = {
    "waypoints": [
        [0.468753, -0.344212, 0.49423],
        [0.467665, 0.22662, 0.49423],
        [0.467665, 0.22662, 0.102614],
        [0.468753, -0.344212, 0.102614],
    ],
    "obstacles": [
        ([0.191444, 0.088917, 0.642642], 0.048533),
        ([0.251987, 0.122107, 0.57536], 0.044585),
        ([0.46178, 0.065336, 0.323791], 0.056381),
        ([0.265756, -0.195148, 0.471733], 0.059268),
    ],
    "q0_deg": [-36.29031809646574, 93.20742690917643, -68.56570626807073, -59.569640114242986],
}


def test_the_pre_run_check_does_not_refuse_a_layout_a_finer_check_finds_feasible(paper) -> None:
    from nmpc.controller import layout as L

    wf = layout_workflow(paper, _HARD["waypoints"], True, _HARD["obstacles"], _HARD["q0_deg"])
    q0 = np.radians(_HARD["q0_deg"])
    coarse = check_layout(wf, q0, samples=L.PREFLIGHT_SAMPLES, margin_m=0.0)
    fine = check_layout(wf, q0, samples=L.FINE_SAMPLES, margin_m=0.0)
    assert not coarse.ok and "no posture" in coarse.reason
    assert fine.ok and fine.clearances.min() >= wf.controller.min_clearance - 1e-6
    L._RUN_VERDICTS.clear()
    L.require_feasible_for_run(wf, q0)  # does not raise
    # a layout no branch clears is still refused, with the coarse check's reason
    tight = layout_workflow(
        paper, _HARD["waypoints"], True, [([0.35, 0.0, 0.45], 0.12)], _HARD["q0_deg"]
    )
    with pytest.raises(NmpcError, match="infeasible layout"):
        L.require_feasible_for_run(tight, q0)
