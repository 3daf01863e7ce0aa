"""pin-pink or qpsolvers on the project's kinematics for ``--controller qpik``? Measured.

The arm two ways: the project's closed-form kinematics and capsule distances
(:mod:`nmpc.controller.geometry`), and the SPEC's DH chain built in Pinocchio with link
capsules and obstacle spheres as coal geometries
(:func:`nmpc.controller.qpik_pink.pinocchio_arm`), as ``pin-pink`` needs them for its
``SelfCollisionBarrier``. ``QpIkController`` runs on either (``[qpik] backend``).

Prints, on the paper workflow:

* agreement: end-effector position and Jacobian, capsule/sphere clearances (Pinocchio +
  coal against the closed forms) on random postures in the joint limits, and the joint
  trajectories of the two backends over 50 s of the path on a kinematic integrator;
* time per call, interleaved: forward kinematics + Jacobian, the 12 clearances, one
  controller QP on each backend (end-effector task, null-space posture task, velocity and
  joint limits, the velocity dampers, DAQP), and pink's stock ``solve_ik`` with
  ``FrameTask`` + ``PostureTask`` and the same limits and barrier.

Needs the ``bench`` and ``qpik`` extras (``pin-pink``, ``qpsolvers``, ``daqp``)::

    python benchmarks/qpik_backend.py [--n 300]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import pink
import pinocchio as pin
from pink.barriers import SelfCollisionBarrier
from pink.limits import ConfigurationLimit, VelocityLimit
from pink.tasks import FrameTask, PostureTask

from nmpc.controller import geometry as G
from nmpc.controller.path import PolylinePath
from nmpc.controller.qpik import QpIkController
from nmpc.controller.qpik_pink import pinocchio_arm
from nmpc.workflows.schema import QpikConfig, builtin_workflow

BACKENDS = ("pink", "qpsolvers")


def _interleaved_us(fs: dict[str, Callable[[], object]], n: int) -> dict[str, float]:
    """Median CPU time per call [us] of each function (this thread's CPU time, so that
    other work on a loaded machine does not count), calls interleaved."""
    for f in fs.values():
        f()
    ts: dict[str, list[float]] = {k: [] for k in fs}
    for _ in range(n):
        for k, f in fs.items():
            t0 = time.thread_time()
            f()
            ts[k].append(time.thread_time() - t0)
    return {k: 1e6 * float(np.median(v)) for k, v in ts.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="timed calls per measurement")
    args = ap.parse_args()
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    q0 = G.start_posture(wf)
    ctrl = {b: QpIkController(wf, path, q0, cfg=QpikConfig(backend=b)) for b in BACKENDS}
    arm, spheres = ctrl["qpsolvers"].arm, ctrl["qpsolvers"].obstacles
    model, geom = pinocchio_arm(wf)
    data, gdata = model.createData(), pin.GeometryData(geom)
    ee_id = model.getFrameId("ee")
    rng = np.random.default_rng(0)
    lo, hi = (np.radians(np.asarray(b)) for b in wf.joint_limits_deg())
    Q = rng.uniform(lo, hi, (200, 4))

    # -- agreement of the models ----------------------------------------------------
    e_pos = e_jac = e_d = 0.0
    for q in Q:
        pin.framesForwardKinematics(model, data, q)
        pin.computeJointJacobians(model, data, q)
        Jp = pin.getFrameJacobian(model, data, ee_id, pin.LOCAL_WORLD_ALIGNED)[:3]
        ee, J = G.end_effector_jac(q, arm)
        e_pos = max(e_pos, float(np.abs(data.oMf[ee_id].translation - ee).max()))
        e_jac = max(e_jac, float(np.abs(Jp - J).max()))
        pin.updateGeometryPlacements(model, data, geom, gdata, q)
        pin.computeDistances(geom, gdata)
        d_coal = np.array([r.min_distance for r in gdata.distanceResults])
        d_ours = G.clearances(q, spheres, arm).T.ravel()  # pairs in (obstacle, link) order
        e_d = max(e_d, float(np.abs(d_coal - d_ours).max()))
    print(f"agreement on {len(Q)} random postures (max abs difference):")
    print(f"  end-effector position {e_pos:.1e} m, Jacobian {e_jac:.1e} m/rad")
    print(f"  capsule-sphere clearances (coal vs closed form) {e_d:.1e} m")

    # -- agreement of the controllers: 50 s of the paper path on a kinematic integrator --
    runs = {}
    for b, c in ctrl.items():
        q, qs = q0.copy(), []
        for k in range(int(50 / wf.Ts)):
            dq, _ = c.plan(k * wf.Ts, q)
            q = q + wf.Ts * dq
            qs.append(q)
        runs[b] = np.array(qs)
    dev = float(np.degrees(np.abs(runs["pink"] - runs["qpsolvers"]).max()))
    print(f"  joint trajectories of the two backends, 100 steps: {dev:.1e} deg")

    # -- time per call ----------------------------------------------------------------
    q = q0.copy()

    def pin_kin() -> None:
        pin.framesForwardKinematics(model, data, q)
        pin.computeJointJacobians(model, data, q)
        pin.getFrameJacobian(model, data, ee_id, pin.LOCAL_WORLD_ALIGNED)

    def pin_dist() -> None:
        pin.updateGeometryPlacements(model, data, geom, gdata, q)
        pin.computeDistances(geom, gdata)

    # pink out of the box: FrameTask (position only) + PostureTask, same limits and barrier
    stock = pink.Configuration(model, data, q, collision_model=geom, collision_data=gdata)
    ee_task = FrameTask("ee", position_cost=1.0, orientation_cost=0.0)
    ee_task.set_target(pin.SE3(np.eye(3), path.reference(wf.Ts)))
    posture = PostureTask(cost=float(np.sqrt(wf.qpik.posture_weight)))
    posture.set_target(q0)
    c = ctrl["qpsolvers"]
    barrier = SelfCollisionBarrier(
        n_collision_pairs=len(geom.collisionPairs),
        gain=c.gamma / c.dt,
        safe_displacement_gain=0.0,
        d_min=c.d_s,
    )
    limits = [ConfigurationLimit(model, config_limit_gain=1.0), VelocityLimit(model)]

    def pink_stock() -> None:
        stock.update(q)
        pink.solve_ik(
            stock,
            [ee_task, posture],
            wf.Ts,
            solver="daqp",
            limits=limits,
            barriers=[barrier],
            safety_break=False,
        )

    t = _interleaved_us(
        {
            "kin_own": lambda: G.end_effector_jac(q, arm),
            "kin_pin": pin_kin,
            "dist_own": lambda: G.clearances_jac(q, spheres, arm),
            "dist_pin": pin_dist,
            "qp_own": lambda: ctrl["qpsolvers"].solve(0.0, q),
            "qp_pink": lambda: ctrl["pink"].solve(0.0, q),
            "qp_stock": pink_stock,
        },
        args.n,
    )
    print(f"\nmedian CPU time per call, {args.n} interleaved calls [us]:")
    print(f"  {'':44s} {'project kinematics':>18s} {'Pinocchio/coal':>15s}")
    print(f"  {'FK + end-effector Jacobian':44s} {t['kin_own']:18.0f} {t['kin_pin']:15.0f}")
    print(f"  {'12 clearances (own: + gradients)':44s} {t['dist_own']:18.0f} {t['dist_pin']:15.0f}")
    print(
        f"  {'one QpIkController QP (backend qpsolvers|pink)':44s} "
        f"{t['qp_own']:18.0f} {t['qp_pink']:15.0f}"
    )
    print(f"  {'pink.solve_ik, stock FrameTask + PostureTask':44s} {'':18s} {t['qp_stock']:15.0f}")


if __name__ == "__main__":
    main()
