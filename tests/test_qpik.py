"""QP differential-IK controller (``--controller qpik``), on both backends (pink on the
Pinocchio/coal model, qpsolvers on the project's kinematics): the QP against its closed
form, the velocity dampers, the velocity and joint limits, and short runs on a kinematic
integrator and on the FMU with an obstacle on the way of link 3 (a run without the
collision rows hits it)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("qpsolvers")
pytest.importorskip("pink")

from nmpc import NmpcError
from nmpc.controller import geometry as G
from nmpc.controller.baseline import JacobianController, damped_pinv
from nmpc.controller.path import PolylinePath
from nmpc.controller.qpik import QpIkController
from nmpc.workflows.schema import Obstacle, QpikConfig, builtin_workflow

# An obstacle where link 3 passes at t ~ 3 s when the fast workflow's first edge is tracked
# without obstacles (measured: a run that ignores it reaches -49 mm of clearance).
ON_THE_WAY = Obstacle(center=(0.12, 0.02, 0.6), radius=0.05)


BACKENDS = ("pink", "qpsolvers")


@pytest.fixture(params=BACKENDS)
def backend(request) -> str:
    return request.param


def _cfg(backend: str, **kw) -> QpikConfig:
    return QpikConfig(backend=backend, **kw)


@pytest.fixture(scope="module")
def fast():
    return builtin_workflow("fast")


@pytest.fixture(scope="module")
def free(fast):
    return fast.model_copy(update={"obstacles": ()})


@pytest.fixture(scope="module")
def blocked(fast):
    return fast.model_copy(update={"obstacles": (ON_THE_WAY,)})


def _kinematic_run(wf, ctrl: QpIkController, q0: np.ndarray, steps: int, judge: G.Spheres):
    """The controller on a perfect velocity-source arm: ``q <- q + Ts dq_cmd``."""
    path = PolylinePath.from_config(wf.path)
    q = q0.copy()
    qs, dqs, errs, clear = [q], [], [], []
    for k in range(steps):
        dq, _ = ctrl.plan(k * wf.Ts, q)
        q = q + wf.Ts * dq
        qs.append(q)
        dqs.append(dq)
        errs.append(np.linalg.norm(G.end_effector(q, ctrl.arm) - path.reference((k + 1) * wf.Ts)))
        clear.append(float(G.min_clearance(q, judge, ctrl.arm)))
    return np.array(qs), np.array(dqs), np.array(errs), np.array(clear)


def test_unconstrained_qp_is_the_pseudo_inverse_plus_null_space_posture(free, backend, rng) -> None:
    path = PolylinePath.from_config(free.path)
    q0 = G.start_posture(free)
    ctrl = QpIkController(free, path, q0, cfg=_cfg(backend, damping=1e-12))
    for _ in range(5):
        q = q0 + rng.normal(0.0, 0.05, 4)
        s = ctrl.solve(1.0, q)
        v = ctrl.task_velocity(1.0, q, ctrl.gain_per_substep)
        _, J = G.end_effector_jac(q, ctrl.arm)
        Jp = damped_pinv(J)
        expect = Jp @ v + (np.eye(4) - Jp @ J) @ (ctrl.cfg.posture_gain * (ctrl.q_posture - q))
        assert not s.relaxed and s.n_collision_rows == 0
        assert np.allclose(s.dq, expect, atol=1e-6)
        assert np.allclose(J @ s.dq, v, atol=1e-8)  # the posture task does not bias the task


def test_velocity_dampers_hold_at_the_solution(blocked) -> None:
    path = PolylinePath.from_config(blocked.path)
    ctrl = QpIkController(blocked, path, cfg=_cfg("qpsolvers"))
    # a posture with link 3 inside the influence distance of the obstacle
    qs, _, _, _ = _kinematic_run(blocked, ctrl, G.start_posture(blocked), 40, ctrl.obstacles)
    d = G.clearances(qs, ctrl.obstacles, ctrl.arm).min(axis=(1, 2))
    q = qs[int(np.argmin(d))]
    G_rows, h, dmin = ctrl.collision_rows(q)
    assert len(h) >= 1 and dmin < ctrl.d_i
    s = ctrl.solve(4.0, q)
    assert np.all(G_rows @ s.dq <= h + 1e-9)
    # the rows are -d'(q): first-order clearance change along dq against finite differences
    eps = 1e-6
    dd = (
        G.clearances(q + eps * s.dq, ctrl.obstacles, ctrl.arm)
        - G.clearances(q - eps * s.dq, ctrl.obstacles, ctrl.arm)
    ).ravel() / (2 * eps)
    near = G.clearances(q, ctrl.obstacles, ctrl.arm).ravel() < ctrl.d_i
    assert np.allclose(-G_rows @ s.dq, dd[near], atol=1e-7)
    # pink's SelfCollisionBarrier rows (in Delta q = dt dq) are the same dampers
    pink = QpIkController(blocked, path, cfg=_cfg("pink"))._pink
    pink.update(q)
    prob, nb = pink.problem(G.end_effector(q, ctrl.arm), ctrl.dt)
    Gp, hp = prob.G[-nb:] * ctrl.dt, prob.h[-nb:]
    keep = pink.distances() < ctrl.d_i
    order_p, order_o = np.argsort(hp[keep]), np.argsort(h)
    assert np.allclose(hp[keep][order_p], h[order_o], atol=1e-12)
    assert np.allclose(Gp[keep][order_p], G_rows[order_o], atol=1e-12)


def test_collision_constraints_hold_with_an_obstacle_on_the_way(free, blocked, backend) -> None:
    """Kinematic integrator, 10 s of the fast workflow: the obstacle is on the way of the
    obstacle-blind QP (it collides), and the constrained one keeps d >= d_s at every step."""
    q0 = G.start_posture(blocked)
    spheres = G.Spheres.from_config(blocked.obstacles)
    path = PolylinePath.from_config(free.path)
    blind = QpIkController(free, path, q0, cfg=_cfg(backend))
    _, _, _, clear_blind = _kinematic_run(free, blind, q0, 100, spheres)
    assert clear_blind.min() < -0.02  # without the rows the links go through the sphere
    ctrl = QpIkController(blocked, path, q0, cfg=_cfg(backend))
    _, _, errs, clear = _kinematic_run(blocked, ctrl, q0, 100, spheres)
    assert ctrl.d_s == pytest.approx(blocked.controller.min_clearance + 0.01)
    assert clear.min() >= ctrl.d_s - 1e-3  # first-order dampers: d_s to within a millimetre
    assert clear.min() >= blocked.controller.min_clearance
    assert errs[3:].max() < 1e-3  # the redundant DOF goes around, the end-effector tracks


def test_joint_velocity_and_position_limits_are_respected(free, backend) -> None:
    lo, hi = (np.radians(b) for b in free.joint_limits_deg())
    slow = free.model_copy(
        update={"controller": free.controller.model_copy(update={"dq_max_deg_s": 20.0})}
    )
    path = PolylinePath.from_config(free.path)
    q_post = G.start_posture(free)
    ctrl = QpIkController(slow, path, q_post, cfg=_cfg(backend))
    q0 = q_post + np.radians([25.0, -20.0, 15.0, 0.0])  # far off: the QP wants to be fast
    qs, dqs, _, _ = _kinematic_run(slow, ctrl, q0, 40, G.Spheres(np.zeros((0, 3)), np.zeros(0)))
    assert np.abs(dqs).max() <= np.radians(20.0) + 1e-9
    assert np.isclose(np.abs(dqs).max(), np.radians(20.0), rtol=1e-6)  # the bound is active
    # a posture task pulling joint 4 beyond its upper limit: the limit stops it
    q_far = q_post.copy()
    q_far[3] = hi[3] + 0.5
    pulled = QpIkController(free, path, q_far, cfg=_cfg(backend, posture_weight=1.0))
    qs, _, _, _ = _kinematic_run(free, pulled, q_post, 60, G.Spheres(np.zeros((0, 3)), np.zeros(0)))
    m = np.radians(free.qpik.joint_margin_deg)
    assert m > 0.0
    assert np.all(qs >= lo + m - 1e-9) and np.all(qs <= hi - m + 1e-9)
    assert qs[:, 3].max() > hi[3] - m - 1e-3  # it went there and stayed on it


def test_tracking_converges_from_an_offset_start(free, backend) -> None:
    path = PolylinePath.from_config(free.path)
    q_post = G.start_posture(free)
    ctrl = QpIkController(free, path, q_post, cfg=_cfg(backend))
    q0 = q_post + np.radians([3.0, -3.0, 3.0, 0.0])
    _, _, errs, _ = _kinematic_run(free, ctrl, q0, 30, G.Spheres(np.zeros((0, 3)), np.zeros(0)))
    e0 = np.linalg.norm(G.end_effector(q0, ctrl.arm) - path.reference(0.0))
    assert e0 > 0.02
    assert errs[2] < 0.01 * e0  # gain 1 per period: gone after a period or two
    assert errs[5:].max() < 1e-4


def test_inner_loop_substeps(blocked) -> None:
    path = PolylinePath.from_config(blocked.path)
    ctrl = QpIkController(blocked, path, cfg=QpikConfig(inner_rate_hz=35.0))
    assert ctrl.substeps == 4 and ctrl.dt == pytest.approx(blocked.Ts / 4)  # ceil(0.1 * 35)
    q = G.start_posture(blocked)
    dq, steps = ctrl.plan(0.0, q)
    assert len(steps) == 4
    assert np.allclose(dq, np.mean([s.dq for s in steps], axis=0))


def test_infeasible_dampers_are_relaxed_and_logged(blocked, backend) -> None:
    """Inside d_s with a tiny velocity bound the dampers cannot be met: softened, flagged."""
    tight = blocked.model_copy(
        update={"controller": blocked.controller.model_copy(update={"dq_max_deg_s": 0.01})}
    )
    path = PolylinePath.from_config(tight.path)
    ctrl = QpIkController(tight, path, G.start_posture(blocked), cfg=_cfg(backend))
    c = np.asarray(ON_THE_WAY.center)
    q = G.inverse_kinematics(c, G.start_posture(blocked), ctrl.arm)  # the hand in the sphere
    assert ctrl.min_clearance(q) < ctrl.d_s
    res = ctrl.step(0.0, q, np.zeros(4))
    assert res.fallback and res.status == "infeasible" and "relaxed" in res.solver_status
    assert np.all(np.isfinite(res.V)) and np.abs(res.dq_cmd).max() <= np.radians(0.01) + 1e-12


def test_bad_input_and_configuration_are_user_errors(blocked) -> None:
    path = PolylinePath.from_config(blocked.path)
    ctrl = QpIkController(blocked, path)
    with pytest.raises(NmpcError, match="non-finite"):
        ctrl.step(0.0, np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(4))
    with pytest.raises(NmpcError, match="reference"):
        QpIkController(blocked, object())
    with pytest.raises(ValueError, match="influence_band_m"):
        type(blocked).model_validate({**blocked.to_dict(), "qpik": {"influence_band_m": 0.0}})
    assert ctrl.d_i == pytest.approx(ctrl.d_s + 0.12)


def test_voltages_are_the_jacobian_baselines_servo(free) -> None:
    """Same motor feed-forward: for the same commanded velocity the same voltages."""
    path = PolylinePath.from_config(free.path)
    qp = QpIkController(free, path)
    jb = JacobianController(free, path)
    q = G.start_posture(free)
    dq_cmd = np.array([0.2, -0.1, 0.05, 0.3])
    assert qp.Kv == jb.Kv
    assert np.array_equal(
        qp.servo.voltages(q, np.zeros(4), dq_cmd), jb.servo.voltages(q, np.zeros(4), dq_cmd)
    )


# -- against the FMU ---------------------------------------------------------------

Plant = pytest.importorskip("nmpc.plant_fmu.plant").Plant


def test_fmu_closed_loop_keeps_clearance_with_an_obstacle_on_the_way(blocked) -> None:
    """8 s of the fast workflow on the plant (default backend), clearance every 20 ms."""
    path = PolylinePath.from_config(blocked.path)
    q0 = G.start_posture(blocked)
    ctrl = QpIkController(blocked, path, q0)
    errs, clear, rows = [], [], 0
    with Plant(params=blocked.plant.fmu_parameters()) as plant:
        m = plant.reset(q0)
        for k in range(80):
            t = k * blocked.Ts
            res = ctrl.step(t, m.q, m.dq)
            assert res.status == "ok" and np.abs(res.V).max() <= blocked.plant.V_max
            rows = max(rows, res.collision_rows)
            errs.append(np.linalg.norm(m.ee - path.reference(t)))
            for _ in range(5):
                m = plant.step(res.V, blocked.Ts / 5)
                clear.append(ctrl.min_clearance(m.q))
    assert rows >= 1  # the dampers were active
    assert min(clear) >= blocked.controller.min_clearance
    assert max(errs[5:]) < 0.005


def test_pinocchio_model_agrees_with_the_project_kinematics(blocked, rng) -> None:
    """The pink backend's model (DH chain in Pinocchio, coal capsules and spheres) against
    the closed forms of :mod:`nmpc.controller.geometry`."""
    pin = pytest.importorskip("pinocchio")
    from nmpc.controller.qpik_pink import pinocchio_arm

    model, geom = pinocchio_arm(blocked)
    data, gdata = model.createData(), pin.GeometryData(geom)
    arm = G.Arm.from_config(blocked.plant, blocked.controller.link_radius)
    spheres = G.Spheres.from_config(blocked.obstacles)
    lo, hi = (np.radians(b) for b in blocked.joint_limits_deg())
    assert np.allclose(model.lowerPositionLimit, lo) and np.allclose(model.upperPositionLimit, hi)
    ee_id = model.getFrameId("ee")
    for q in rng.uniform(lo, hi, (20, 4)):
        pin.framesForwardKinematics(model, data, q)
        pin.computeJointJacobians(model, data, q)
        ee, J = G.end_effector_jac(q, arm)
        assert np.allclose(data.oMf[ee_id].translation, ee, atol=1e-12)
        Jp = pin.getFrameJacobian(model, data, ee_id, pin.LOCAL_WORLD_ALIGNED)[:3]
        assert np.allclose(Jp, J, atol=1e-12)
        pin.updateGeometryPlacements(model, data, geom, gdata, q)
        pin.computeDistances(geom, gdata)
        d = np.array([r.min_distance for r in gdata.distanceResults])
        assert np.allclose(d, G.clearances(q, spheres, arm).T.ravel(), atol=1e-9)


def test_pipeline_key_of_qpik_follows_its_section_only() -> None:
    from nmpc.workflows.pipeline import artefact_keys
    from nmpc.workflows.schema import parse_workflow

    data = builtin_workflow("paper").to_dict()
    data["simulate"]["controllers"] = ["jacobian", "qpik"]
    k0 = artefact_keys(parse_workflow(data), "f" * 64, 0)
    data["qpik"]["inner_rate_hz"] = 40.0
    k1 = artefact_keys(parse_workflow(data), "f" * 64, 0)
    assert k0["simulate:nominal:qpik"] != k1["simulate:nominal:qpik"]
    assert k0["simulate:nominal:jacobian"] == k1["simulate:nominal:jacobian"]


def test_simulate_runs_qpik_end_to_end(tmp_path) -> None:
    """``nmpc simulate smoke -c qpik`` (the closed loop builds it from the kind table)."""
    from nmpc.controller.closed_loop import simulate
    from nmpc.data.runlog import read_run
    from nmpc.report.metrics import compute_metrics

    wf = builtin_workflow("smoke")
    wf = wf.model_copy(
        update={
            "scenarios": {
                **wf.scenarios,
                "nominal": wf.scenarios["nominal"].model_copy(update={"duration_s": 4.0}),
            }
        }
    )
    out = simulate(wf, None, "nominal", "qpik", tmp_path / "r.mcap", quiet=True)
    run = read_run(out)
    m = compute_metrics(run)
    assert run.metadata["controller"] == "qpik"
    assert m["collision_count"] == 0 and m["violation_count"] == 0
    assert m["fallback_count"] == 0
    assert m["min_clearance_m"] >= wf.controller.min_clearance


def test_inner_loop_lands_the_long_period_on_the_reference() -> None:
    """At Ts = 0.5 s one linearised QP misses the curved joint-space chord by millimetres;
    ten sub-steps at 20 Hz (integrating the kinematic model) land within a fraction of it."""
    paper = builtin_workflow("paper").model_copy(update={"obstacles": ()})
    path = PolylinePath.from_config(paper.path)
    q0 = G.start_posture(paper)
    none = G.Spheres(np.zeros((0, 3)), np.zeros(0))
    err = {}
    for rate in (0.0, 20.0):
        ctrl = QpIkController(paper, path, q0, cfg=_cfg("qpsolvers", inner_rate_hz=rate))
        _, _, e, _ = _kinematic_run(paper, ctrl, q0, 20, none)
        err[rate] = float(np.sqrt(np.mean(e[3:] ** 2)))
    assert err[0.0] > 1e-3 and err[20.0] < 0.1 * err[0.0]
