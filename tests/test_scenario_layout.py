"""The paper scenario's obstacle layout (ours) is feasible and needs redundancy;
the pre-run checks refuse colliding starts and unreachable paths."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller import geometry as G
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow


@pytest.fixture(scope="module")
def wf():
    return builtin_workflow("paper")


def test_start_posture_on_first_corner_and_collision_free(wf) -> None:
    q0 = np.radians(wf.simulate.q0_deg)
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    assert np.allclose(geom.end_effector(q0), wf.path.waypoints[0], atol=1e-6)
    assert geom.min_clearance(q0) >= wf.controller.min_clearance
    # the stored posture is the one the inverse kinematics computes
    assert np.allclose(G.start_posture(wf), q0, atol=1e-5)
    G.check_task(wf, q0)


def test_path_feasible_with_clearance_and_needs_redundancy(wf) -> None:
    """IK sweep along one lap, each posture the closest to the previous one with
    clearance >= min_clearance + 1 cm: it exists everywhere and moves continuously,
    while the natural (obstacle-blind) posture collides on part of the lap."""
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    path = PolylinePath.from_config(wf.path)
    pts = path.point_at(np.linspace(0.0, path.length, 121))
    need = wf.controller.min_clearance + 0.01
    q = np.radians(wf.simulate.q0_deg)
    qs, clear = [q], []
    for p in pts[1:]:
        q = G.inverse_kinematics(p, q, geom.arm, geom.obstacles, need, q_init=q)
        qs.append(q)
        clear.append(float(geom.min_clearance(q)))
    qs = np.array(qs)
    assert min(clear) >= need - 1e-6
    assert np.allclose(geom.end_effector(qs), pts, atol=1e-6)
    # continuous: at the path speed the largest joint step needs far less than 400 deg/s
    dt = path.lap_time_s / 120
    assert np.degrees(np.abs(np.diff(qs, axis=0))).max() / dt < 100.0
    natural, qn = [], None
    for p in pts:
        pref = np.radians(G.NATURAL_POSTURE_DEG)
        pref[0] = np.arctan2(p[1], p[0])
        qn = G.inverse_kinematics(p, pref, geom.arm, q_init=qn)
        natural.append(float(geom.min_clearance(qn)))
    assert min(natural) < 0.0  # the natural posture hits an obstacle
    assert np.mean(np.array(natural) < 0.0) > 0.2


def test_path_itself_clears_obstacles(wf) -> None:
    path = PolylinePath.from_config(wf.path)
    geom = G.ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    pts = path.point_at(np.linspace(0, path.length, 4001))
    obs = geom.obstacles
    gap = np.linalg.norm(pts[:, None] - obs.centers[None], axis=2) - obs.radii
    assert gap.min() > wf.controller.link_radius + wf.controller.min_clearance


def _with(wf, **changes):
    data = wf.model_dump()
    for k, v in changes.items():
        data[k] = v
    return type(wf).model_validate(data)


def test_check_task_refuses_a_colliding_start(wf) -> None:
    q0 = np.radians(wf.simulate.q0_deg)
    elbow = G.link_points(q0)[1] + 0.5 * (G.link_points(q0)[2] - G.link_points(q0)[1])
    bad = _with(
        wf, obstacles=[*wf.model_dump()["obstacles"], {"center": elbow.tolist(), "radius": 0.05}]
    )
    with pytest.raises(NmpcError, match="start posture .* collides with obstacle 4"):
        G.check_task(bad, q0)


def test_check_task_refuses_unreachable_paths(wf) -> None:
    q0 = np.radians(wf.simulate.q0_deg)
    far = _with(
        wf, path={**wf.model_dump()["path"], "waypoints": [[0.5, -0.3, 0.5], [1.3, 0.0, 0.2]]}
    )
    with pytest.raises(NmpcError, match="beyond the reach"):
        G.check_task(far, q0)
    on_path = [{"center": [0.5, 0.0, 0.5], "radius": 0.03}]
    blocked = _with(wf, obstacles=on_path)
    with pytest.raises(NmpcError, match="path passes"):
        G.check_task(blocked, q0)
    with pytest.raises(NmpcError, match="start posture"):
        G.start_posture(_with(wf, obstacles=[{"center": [0.5, -0.3, 0.5], "radius": 0.1}]))
