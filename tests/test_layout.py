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
    ik_family,
    layout_workflow,
    plan_branch,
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
    laps = plan_branch(wf, np.radians(a.q0_deg), laps=rules.laps, samples=41)
    assert rules.laps == 2 and laps.ok, laps.reason  # a branch that goes on into lap 2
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


# A random layout (seed 299143929 of the fast study) on which the greedy one-lap branch
# exists but ends 51 / 118 deg off the start posture in joints 3 / 4, where no branch
# goes on into the second lap: feasible for one lap, not for two.
_ONE_LAP = {
    "waypoints": [
        [0.528872, -0.267683, 0.441888],
        [0.50213, 0.297016, 0.441888],
        [0.50213, 0.297016, 0.098463],
        [0.528872, -0.267683, 0.098463],
    ],
    "obstacles": [
        ([0.373478, 0.220917, 0.556443], 0.041368),
        ([0.499772, -0.078043, 0.294414], 0.05824),
        ([0.364602, -0.109217, 0.42488], 0.044997),
        ([0.275615, -0.043039, 0.447827], 0.049958),
    ],
    "q0_deg": [-26.84571970331686, 91.15137657511991, -71.00071452240678, -60.89547933034285],
}


def test_ik_family_holds_every_posture_on_the_target(paper, rng: np.random.Generator) -> None:
    arm = G.Arm.from_config(paper.plant, paper.controller.link_radius)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in paper.joint_limits_deg())
    for _ in range(6):
        q = rng.uniform(lo + 0.2, hi - 0.2)
        q[2] = -abs(q[2]) if abs(q[2]) > 0.3 else -0.5  # off the straight elbow
        p = G.end_effector(q, arm)
        fam = ik_family(p, arm, (lo, hi))
        assert np.abs(G.end_effector(fam, arm) - p).max() < 1e-9  # forward kinematics
        assert np.all(fam >= lo - 1e-12) and np.all(fam <= hi + 1e-12)
        # the posture the target came from, and the test's own closed form, are on the grid
        # (1 deg of the last link's angle apart)
        assert np.abs(fam - q).max(1).min() < np.radians(2.0)
        ref = _family(p, arm, n=720)
        ref = ref[np.all((ref >= lo) & (ref <= hi), axis=1)]
        # near a straight or folded elbow the joints move fast with that angle: left out
        ref = ref[np.abs(np.sin(ref[:, 2])) > 0.3]
        gap = np.abs(ref[:, None, :] - fam[None]).max(-1).min(1)
        assert gap.max() < np.radians(2.0)


def _branch_cost(wf, qs: np.ndarray, want_margin_m: float) -> float:
    """The cost plan_branch documents, recomputed: squared steps, the soft clearance and
    the soft joint-limit distance."""
    from nmpc.controller import layout as L

    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    soft = np.radians(L.JOINT_SOFT_DEG)
    want = wf.controller.min_clearance + want_margin_m
    d = G.clearances(qs, geom.obstacles, geom.arm).reshape(len(qs), -1)
    node = L.SOFT_CLEARANCE_WEIGHT * (np.maximum(want - d, 0.0) ** 2).sum(1)
    node += L.JOINT_SOFT_WEIGHT * (
        np.maximum(lo + soft - qs, 0.0) ** 2 + np.maximum(qs - hi + soft, 0.0) ** 2
    ).sum(1)
    return float((np.diff(qs, axis=0) ** 2).sum() + node.sum())


def test_plan_branch_is_the_cheapest_branch_on_its_grid(paper) -> None:
    """Brute force over every combination of the grid's postures on a small problem
    (5 samples of the paper's first side, 36 values of the redundancy) finds the same
    cost."""
    import itertools

    from nmpc.controller import layout as L

    d = paper.to_dict()
    d["path"]["closed"] = False
    d["path"]["waypoints"] = d["path"]["waypoints"][:2]
    wf = parse_workflow(d)
    q0 = np.radians(wf.simulate.q0_deg)
    res = plan_branch(wf, q0, samples=5, grid=36, want_margin_m=0.03)
    assert res.ok, res.reason
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    need = wf.controller.min_clearance
    layers = []
    for p in res.points[1:]:
        fam = L.ik_family(p, geom.arm, (lo, hi), 36)
        layers.append(fam[geom.min_clearance(fam) >= need])
    combos = np.array(list(itertools.product(*(range(len(f)) for f in layers))))
    assert len(combos) > 1000  # a real search
    qs = np.stack(
        [np.broadcast_to(q0, (len(combos), 4))] + [f[combos[:, k]] for k, f in enumerate(layers)],
        axis=1,
    )
    steps = np.diff(qs, axis=1)
    mids = qs[None, :, :-1] + np.array([0.25, 0.5, 0.75])[:, None, None, None] * steps[None]
    clear = geom.min_clearance(mids).min(axis=(0, 2)) >= need  # no step through an obstacle
    costs = [_branch_cost(wf, q, 0.03) for q in qs[clear]]
    best = min(costs)
    assert np.isfinite(best) and len(res.postures) == 5
    assert _branch_cost(wf, res.postures, 0.03) == pytest.approx(best, rel=1e-9)


def test_plan_branch_on_the_paper_layout_is_a_real_branch_over_two_laps(paper) -> None:
    q0 = np.radians(paper.simulate.q0_deg)
    res = plan_branch(paper, q0, laps=2, want_margin_m=0.03)
    assert res.ok, res.reason
    geom = G.ArmGeometry.from_config(paper.plant, paper.controller.link_radius, paper.obstacles)
    assert len(res.postures) == 2 * (121 - 1) + 1
    np.testing.assert_allclose(res.postures[0], q0)
    assert np.abs(geom.end_effector(res.postures) - res.points).max() < 1e-6
    assert geom.min_clearance(res.postures).min() >= paper.controller.min_clearance - 1e-9
    dt = paper.path.lap_time_s / 120
    assert np.degrees(np.abs(np.diff(res.postures, axis=0)).max()) / dt <= (
        paper.controller.dq_max_deg_s
    )
    # densely between the samples too (the planner checks 3 points per step)
    f = np.linspace(0.0, 1.0, 21)[:, None, None]
    dense = res.postures[:-1][None] + f * np.diff(res.postures, axis=0)[None]
    assert geom.min_clearance(dense).min() >= paper.controller.min_clearance - 0.002
    # closed: the lap ends where it began, so it repeats
    per = plan_branch(paper, q0, close=True)
    assert per.ok, per.reason
    np.testing.assert_allclose(per.postures[-1], q0)


def test_a_layout_one_lap_feasible_but_not_two_is_refused_for_a_two_lap_run(paper) -> None:
    from nmpc.controller import layout as L

    lay = _ONE_LAP
    wf = layout_workflow(paper, lay["waypoints"], True, lay["obstacles"], lay["q0_deg"])
    q0 = np.radians(lay["q0_deg"])
    one = check_layout(wf, q0, samples=L.FINE_SAMPLES, margin_m=0.0)
    assert one.ok, one.reason
    assert np.degrees(np.abs(one.postures[-1] - q0)).max() > 30.0  # lap 1 ends elsewhere
    # independent of the planner: the greedy branch from there finds no second lap
    assert not check_layout(wf, one.postures[-1], samples=L.FINE_SAMPLES, margin_m=0.0).ok
    two = plan_branch(wf, q0, laps=2)
    assert not two.ok and "lap 2" in two.reason
    assert not plan_branch(wf, q0, close=True).ok
    L._RUN_VERDICTS.clear()
    L.require_feasible_for_run(wf, q0, wf.path.lap_time_s)  # one lap: feasible
    with pytest.raises(NmpcError, match="none goes on over the run's 2 laps"):
        L.require_feasible_for_run(wf, q0, 2 * wf.path.lap_time_s)


def test_layout_check_cli_says_when_a_branch_does_not_go_on_into_the_next_lap(
    paper, tmp_path
) -> None:
    from typer.testing import CliRunner

    from nmpc.cli.main import app

    lay = _ONE_LAP
    wf = layout_workflow(paper, lay["waypoints"], True, lay["obstacles"], lay["q0_deg"])
    f = tmp_path / "one_lap.toml"
    f.write_text(
        'extends = "paper"\nname = "one_lap"\n[path]\nwaypoints = '
        + str(lay["waypoints"])
        + "\n[simulate]\nq0_deg = "
        + str(lay["q0_deg"])
        + "\n"
        + "".join(f"[[obstacles]]\ncenter = {list(c)}\nradius = {r}\n" for c, r in wf_obs(wf)),
        encoding="utf-8",
    )
    runner = CliRunner()
    two = runner.invoke(app, ["layout", "check", str(f), "--margin", "0"])
    assert two.exit_code == 1, two.output
    assert "none goes on over 2" in two.output and "lap 2" in two.output
    one = runner.invoke(app, ["layout", "check", str(f), "--margin", "0", "--laps", "1"])
    assert one.exit_code == 0 and "ok: feasible over 1 lap " in one.output, one.output
    paper_ok = runner.invoke(app, ["layout", "check", "paper"])
    assert paper_ok.exit_code == 0 and "over 2 laps" in paper_ok.output, paper_ok.output


def wf_obs(wf) -> list[tuple[list[float], float]]:
    return [(list(o.center), float(o.radius)) for o in wf.obstacles]
