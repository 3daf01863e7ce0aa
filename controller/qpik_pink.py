"""The ``pink`` backend of :mod:`nmpc.controller.qpik`: the arm in Pinocchio, its link
capsules and the obstacles in coal, the differential-IK QP assembled by ``pin-pink``.

The kinematic model is built from the SPEC's DH table (standard DH, ``frame_i =
frame_{i-1} Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``) with the workflow's link lengths; the
links 2-4 are coal capsules of radius ``link_radius`` on their joints, the obstacles coal
spheres on the universe joint, one collision pair per link and obstacle.
``benchmarks/qpik_backend.py`` measures its agreement with
:mod:`nmpc.controller.geometry` (to rounding) and its speed.

What pink provides: the configuration (Pinocchio forward kinematics, frame Jacobians, coal
distances and nearest points), ``ConfigurationLimit`` and ``VelocityLimit``,
``SelfCollisionBarrier`` (the distance rows ``d_dot >= -alpha(d - d_s)``, here with
``alpha(h) = gain h`` inside the influence distance and inactive beyond it: the
Faverjon-Tournassoud damper) and the QP assembly (``build_ik``). What this module adds: the
end-effector point task and the null-space posture task (pink's ``FrameTask`` works on
the SE(3) logarithm, whose position rows depend on the orientation error, and its
``PostureTask`` is not restricted to the null space).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError

if TYPE_CHECKING:
    from nmpc.workflows.schema import Workflow

__all__ = ["dh_rows", "pinocchio_arm", "PinkQp"]

#: a gain_function value that keeps a far pair's barrier row inactive [m]
_INACTIVE = 1e3


def _imports() -> tuple[Any, Any, Any]:
    try:
        import coal
        import pink
        import pinocchio as pin
    except ImportError:  # pragma: no cover - the extra is installed in CI
        raise NmpcError(
            "qpik backend 'pink' needs pin-pink (Pinocchio, coal): pip install 'nmpc-arm[qpik]' "
            'or set [qpik] backend = "qpsolvers"'
        ) from None
    return pin, coal, pink


def dh_rows(wf: Workflow) -> list[tuple[float, float, float]]:
    """The SPEC's standard DH table ``(alpha [rad], a [m], d [m])`` of links 1-4."""
    p = wf.plant
    return [(np.pi / 2, 0.0, 0.0), (0.0, p.l2, 0.0), (0.0, p.l3, 0.0), (0.0, p.l4, 0.0)]


def pinocchio_arm(
    wf: Workflow, q_limits: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[Any, Any]:
    """``(model, collision_model)``: the kinematic chain with the frame ``"ee"``, the joint
    limits (``q_limits`` [rad], default the workflow's) and velocity limit of the workflow,
    and the capsule/sphere collision pairs."""
    pin, coal, _ = _imports()
    model = pin.Model()
    placement = pin.SE3.Identity()
    parent = 0
    joints: list[int] = []
    lengths: list[float] = []
    for i, (alpha, a, d) in enumerate(dh_rows(wf)):
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{i + 1}")
        model.appendBodyToJoint(parent, pin.Inertia.Zero(), pin.SE3.Identity())
        joints.append(parent)
        lengths.append(a)
        # the next joint sits at Tz(d) Tx(a) Rx(alpha) in this joint's moving frame
        placement = pin.SE3(pin.utils.rotate("x", alpha), np.array([a, 0.0, d]))
    model.addFrame(pin.Frame("ee", parent, placement, pin.FrameType.OP_FRAME))
    if q_limits is None:
        lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    else:
        lo, hi = (np.asarray(b, dtype=float) for b in q_limits)
    model.lowerPositionLimit, model.upperPositionLimit = lo, hi
    model.velocityLimit = np.full(4, np.radians(wf.controller.dq_max_deg_s))

    geom = pin.GeometryModel()
    along_x = pin.utils.rotate("y", np.pi / 2)  # coal's capsule axis is z; the links lie along x
    links: list[int] = []
    for jid, length in zip(joints[1:], lengths[1:], strict=True):
        links.append(
            geom.addGeometryObject(
                pin.GeometryObject(
                    f"link{len(links) + 2}",
                    jid,
                    pin.SE3(along_x, np.array([length / 2, 0.0, 0.0])),
                    coal.Capsule(float(wf.controller.link_radius), float(length)),
                )
            )
        )
    for m, o in enumerate(wf.obstacles):
        sid = geom.addGeometryObject(
            pin.GeometryObject(
                f"obstacle{m}",
                0,
                pin.SE3(np.eye(3), np.asarray(o.center, dtype=float)),
                coal.Sphere(float(o.radius)),
            )
        )
        for lid in links:
            geom.addCollisionPair(pin.CollisionPair(lid, sid))
    return model, geom


class PinkQp:
    """One differential-IK QP per call, assembled by pink (see the module doc).

    ``solve(q, aim, dt)`` returns the joint velocity [rad/s] as the Problem's
    ``Delta q / dt``; the caller does the relaxation on failure with :meth:`problem`.
    """

    def __init__(
        self,
        wf: Workflow,
        q_posture: np.ndarray,
        *,
        q_limits: tuple[np.ndarray, np.ndarray],
        posture_weight: float,
        posture_gain: float,
        damping: float,
        d_s: float,
        d_i: float,
        damper_rate: float,
    ) -> None:
        pin, _, pink = _imports()
        from pink.barriers import SelfCollisionBarrier
        from pink.limits import ConfigurationLimit, VelocityLimit
        from pink.tasks import Task

        self._pin = pin
        self._build_ik = pink.build_ik
        self.model, self.geom = pinocchio_arm(wf, q_limits)
        self.data = self.model.createData()
        self.gdata = pin.GeometryData(self.geom)
        self.config = pink.Configuration(
            self.model,
            self.data,
            np.zeros(4),
            copy_data=False,
            collision_model=self.geom,
            collision_data=self.gdata,
        )
        self.ee_id = self.model.getFrameId("ee")
        self.damping = damping
        self.n_pairs = len(self.geom.collisionPairs)
        ee_id = self.ee_id
        self._J = np.zeros((3, 4))
        self._N = np.eye(4)
        outer = self

        class PointTask(Task):
            """End-effector position on ``aim`` [m] (world frame): ``J dq dt = aim - ee``."""

            aim = np.zeros(3)

            def __init__(self) -> None:
                super().__init__(cost=1.0)

            def compute_error(self, cfg: Any) -> np.ndarray:
                return np.asarray(cfg.data.oMf[ee_id].translation - self.aim)

            def compute_jacobian(self, cfg: Any) -> np.ndarray:
                return outer._J

            def __repr__(self) -> str:
                return "PointTask(ee)"

        class NullSpacePosture(Task):
            """``N dq dt = N k_p dt (q_post - q)``, ``N = I - J^+ J`` of the point task."""

            dt = 1.0

            def __init__(self) -> None:
                super().__init__(cost=float(np.sqrt(posture_weight)))

            def compute_error(self, cfg: Any) -> np.ndarray:
                return outer._N @ (posture_gain * self.dt * (cfg.q - q_posture))

            def compute_jacobian(self, cfg: Any) -> np.ndarray:
                return outer._N

            def __repr__(self) -> str:
                return "NullSpacePosture"

        self.point, self.posture = PointTask(), NullSpacePosture()
        self.tasks = [self.point] + ([self.posture] if posture_weight > 0 else [])
        self.limits = [
            ConfigurationLimit(self.model, config_limit_gain=1.0),
            VelocityLimit(self.model),
        ]
        self.barriers: list[Any] = []
        if self.n_pairs:
            barrier = SelfCollisionBarrier(
                n_collision_pairs=self.n_pairs,
                gain=damper_rate,
                safe_displacement_gain=0.0,
                d_min=d_s,
            )
            reach = d_i - d_s
            # Faverjon-Tournassoud: a pair beyond the influence distance is not constrained
            barrier.gain_function = lambda h: h if h < reach else _INACTIVE
            self.barriers.append(barrier)

    def distances(self) -> np.ndarray:
        """Surface distances [m] of the pairs at the last :meth:`update` posture, in the
        order of the barrier rows (``SelfCollisionBarrier`` orders its rows by
        ``argpartition`` of the distances)."""
        d = np.array([r.min_distance for r in self.gdata.distanceResults])
        if not len(d):
            return d
        return d[np.argpartition(-d, -self.n_pairs)[-self.n_pairs :]]

    def ee_jacobian(self) -> np.ndarray:
        """End-effector position Jacobian (3, 4) [m/rad] at the last :meth:`update` posture."""
        return self._J

    def end_effector(self) -> np.ndarray:
        """End-effector position [m] at the last :meth:`problem` posture."""
        return np.array(self.data.oMf[self.ee_id].translation)

    def update(self, q: np.ndarray) -> None:
        """Forward kinematics, Jacobians and distances at ``q`` [rad]."""
        from nmpc.controller.baseline import damped_pinv

        pin = self._pin
        self.config.update(np.asarray(q, dtype=float))
        J = pin.getFrameJacobian(self.model, self.data, self.ee_id, pin.LOCAL_WORLD_ALIGNED)[:3]
        self._J = np.array(J)
        self._N = np.eye(4) - damped_pinv(self._J) @ self._J

    def problem(self, aim: np.ndarray, dt: float) -> tuple[Any, int]:
        """The qpsolvers Problem in ``Delta q`` after :meth:`update`, and the number of its
        last rows that are barrier rows."""
        self.point.aim = np.asarray(aim, dtype=float)
        self.posture.dt = dt
        prob = self._build_ik(
            self.config,
            self.tasks,
            dt,
            damping=self.damping,
            limits=self.limits,
            barriers=self.barriers,
        )
        return prob, (self.n_pairs if self.barriers else 0)
