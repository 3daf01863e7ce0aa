"""Arm geometry: forward kinematics (paper eq. 1), link capsules, distances to
spherical obstacles with gradients, end-effector Jacobian and inverse kinematics.

The DH chain of SPEC §1 puts joint 1 (a vertical column of zero length) at the
shoulder, so the arm is the three segments shoulder->elbow (link 2),
elbow->wrist (link 3) and wrist->end-effector (link 4), all lying in the
vertical plane at azimuth ``q1``. Every function is vectorised over leading
axes of ``q`` (``(..., 4)``) so the NMPC evaluates its Np predicted postures at
once. Lengths in metres, angles in radians.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.optimize import minimize

from nmpc import NmpcError

if TYPE_CHECKING:
    from nmpc.workflows.schema import Obstacle, PlantConfig, Workflow

__all__ = [
    "Arm",
    "Spheres",
    "link_points",
    "link_points_jac",
    "end_effector",
    "end_effector_jac",
    "segment_sphere_distance",
    "clearances",
    "clearances_jac",
    "min_clearance",
    "inverse_kinematics",
    "NATURAL_POSTURE_DEG",
    "START_MARGIN_M",
    "ArmGeometry",
    "start_posture",
    "check_task",
]


@dataclass(frozen=True)
class Arm:
    """Kinematic model of the arm: link lengths l2, l3, l4 [m] and capsule radius [m]."""

    l2: float = 0.5
    l3: float = 0.4
    l4: float = 0.3
    link_radius: float = 0.025

    @property
    def lengths(self) -> np.ndarray:
        """(3,) lengths of links 2-4 [m]."""
        return np.array([self.l2, self.l3, self.l4])

    @property
    def reach(self) -> float:
        """Largest distance of the end-effector from the shoulder, l2 + l3 + l4 [m]."""
        return self.l2 + self.l3 + self.l4

    @classmethod
    def from_config(cls, plant: PlantConfig, link_radius: float) -> Arm:
        """Lengths from a :class:`~nmpc.workflows.schema.PlantConfig` (kinematics only)."""
        return cls(float(plant.l2), float(plant.l3), float(plant.l4), float(link_radius))


@dataclass(frozen=True)
class Spheres:
    """Spherical obstacles: ``centers`` (M, 3) [m], ``radii`` (M,) [m]."""

    centers: np.ndarray
    radii: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, dtype=float).reshape(-1, 3)
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        if c.shape[0] != r.shape[0]:
            raise NmpcError(f"obstacles: {c.shape[0]} centres but {r.shape[0]} radii")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(r > 0)):
            raise NmpcError("obstacles: centres must be finite and radii positive")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)

    def __len__(self) -> int:
        return int(self.radii.shape[0])

    @classmethod
    def from_config(cls, obstacles: Sequence[Obstacle]) -> Spheres:
        """From the workflow's ``[[obstacles]]`` entries (``center``, ``radius``)."""
        return cls(
            np.array([o.center for o in obstacles], dtype=float).reshape(-1, 3),
            np.array([o.radius for o in obstacles], dtype=float),
        )


def _planar(q: np.ndarray, arm: Arm) -> tuple[np.ndarray, ...]:
    """Cumulative planar angles and the radial/vertical coordinates of the joints."""
    phi = np.cumsum(q[..., 1:4], axis=-1)  # (..., 3) absolute angles of links 2-4
    L = arm.lengths
    c, s = np.cos(phi), np.sin(phi)
    rho = np.cumsum(L * c, axis=-1)  # (..., 3) radial coordinate of elbow, wrist, tip
    z = np.cumsum(L * s, axis=-1)
    return phi, c, s, rho, z


def link_points(q: np.ndarray, arm: Arm = Arm()) -> np.ndarray:
    """Shoulder, elbow, wrist and end-effector positions, shape (..., 4, 3) [m].

    Link k (k = 2, 3, 4) is the segment from point k-2 to point k-1.
    """
    q = np.asarray(q, dtype=float)
    _, _, _, rho, z = _planar(q, arm)
    c1, s1 = np.cos(q[..., 0:1]), np.sin(q[..., 0:1])
    pts = np.zeros(q.shape[:-1] + (4, 3))
    pts[..., 1:, 0] = c1 * rho
    pts[..., 1:, 1] = s1 * rho
    pts[..., 1:, 2] = z
    return pts


def link_points_jac(q: np.ndarray, arm: Arm = Arm()) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 4, 3) and their Jacobians d point / d q, shape (..., 4, 3, 4) [m/rad]."""
    q = np.asarray(q, dtype=float)
    _, c, s, rho, z = _planar(q, arm)
    L = arm.lengths
    c1, s1 = np.cos(q[..., 0:1]), np.sin(q[..., 0:1])  # (..., 1)
    pts = np.zeros(q.shape[:-1] + (4, 3))
    pts[..., 1:, 0] = c1 * rho
    pts[..., 1:, 1] = s1 * rho
    pts[..., 1:, 2] = z
    # d rho_p / d q_k = -sum_{k-1 <= i <= p} L_i s_i ; d z_p / d q_k = sum L_i c_i  (k = 2..4)
    ls, lc = L * s, L * c  # (..., 3)
    mask = np.tril(np.ones((3, 3)))  # mask[p, i] = 1 for i <= p
    drho = np.zeros(q.shape[:-1] + (3, 3))  # [p, k-2]
    dz = np.zeros(q.shape[:-1] + (3, 3))
    for k in range(3):
        sel = mask.copy()
        sel[:, :k] = 0.0  # link i contributes to d/dq_{k+2} only if i >= k
        drho[..., k] = -(ls[..., None, :] * sel).sum(-1)
        dz[..., k] = (lc[..., None, :] * sel).sum(-1)
    J = np.zeros(q.shape[:-1] + (4, 3, 4))
    J[..., 1:, 0, 0] = -s1 * rho
    J[..., 1:, 1, 0] = c1 * rho
    J[..., 1:, 0, 1:] = c1[..., None] * drho
    J[..., 1:, 1, 1:] = s1[..., None] * drho
    J[..., 1:, 2, 1:] = dz
    return pts, J


def end_effector(q: np.ndarray, arm: Arm = Arm()) -> np.ndarray:
    """End-effector position (paper eq. 1), shape (..., 3) [m]."""
    return link_points(q, arm)[..., 3, :]


def end_effector_jac(q: np.ndarray, arm: Arm = Arm()) -> tuple[np.ndarray, np.ndarray]:
    """End-effector position (..., 3) and Jacobian d ee / d q (..., 3, 4) [m/rad]."""
    pts, J = link_points_jac(q, arm)
    return pts[..., 3, :], J[..., 3, :, :]


def segment_sphere_distance(
    a: np.ndarray, b: np.ndarray, centers: np.ndarray, radii: np.ndarray, link_radius: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed surface distance between capsules [a, b] and spheres, with gradients.

    ``a``, ``b``: (..., S, 3) segment ends; ``centers`` (M, 3), ``radii`` (M,).
    Returns ``d`` (..., S, M) = |c - closest point| - radius - link_radius [m] (negative
    when they overlap) and its gradients w.r.t. ``a`` and ``b``, each (..., S, M, 3).
    """
    ab = b - a  # (..., S, 3)
    ac = centers - a[..., None, :]  # (..., S, M, 3)
    den = np.einsum("...k,...k->...", ab, ab)[..., None]  # (..., S, 1)
    num = np.einsum("...mk,...k->...m", ac, ab)
    t = np.clip(np.divide(num, den, out=np.zeros_like(num), where=den > 1e-24), 0.0, 1.0)
    p = a[..., None, :] + t[..., None] * ab[..., None, :]
    v = centers - p  # from the closest point to the centre
    dist = np.sqrt(np.einsum("...k,...k->...", v, v))
    n = v / np.maximum(dist, 1e-12)[..., None]
    d = dist - radii - link_radius
    # Envelope theorem: t is optimal (or clamped), so only the explicit dependence counts.
    grad_a = -n * (1.0 - t)[..., None]
    grad_b = -n * t[..., None]
    return d, grad_a, grad_b


def clearances(q: np.ndarray, obstacles: Spheres, arm: Arm = Arm()) -> np.ndarray:
    """Surface distances of links 2-4 (capsules) to each obstacle, shape (..., 3, M) [m]."""
    pts = link_points(q, arm)
    d, _, _ = segment_sphere_distance(
        pts[..., :3, :], pts[..., 1:, :], obstacles.centers, obstacles.radii, arm.link_radius
    )
    return d


def clearances_jac(
    q: np.ndarray, obstacles: Spheres, arm: Arm = Arm()
) -> tuple[np.ndarray, np.ndarray]:
    """Clearances (..., 3, M) [m] and their gradients d/dq, shape (..., 3, M, 4) [m/rad]."""
    pts, J = link_points_jac(q, arm)
    d, ga, gb = segment_sphere_distance(
        pts[..., :3, :], pts[..., 1:, :], obstacles.centers, obstacles.radii, arm.link_radius
    )
    grad = np.einsum("...smk,...skq->...smq", ga, J[..., :3, :, :]) + np.einsum(
        "...smk,...skq->...smq", gb, J[..., 1:, :, :]
    )
    return d, grad


def min_clearance(q: np.ndarray, obstacles: Spheres, arm: Arm = Arm()) -> np.ndarray:
    """True minimum clearance over links and obstacles, shape (...) [m]; +inf without obstacles."""
    q = np.asarray(q, dtype=float)
    if len(obstacles) == 0:
        return np.full(q.shape[:-1], np.inf)
    return clearances(q, obstacles, arm).min(axis=(-2, -1))


def inverse_kinematics(
    target: Sequence[float] | np.ndarray,
    q_pref: Sequence[float] | np.ndarray,
    arm: Arm = Arm(),
    obstacles: Spheres | None = None,
    min_clearance_m: float = 0.0,
    q_init: Sequence[float] | np.ndarray | None = None,
    tol_m: float = 1e-7,
    q_limits: tuple[np.ndarray, np.ndarray] | None = None,
    multi_start: bool = True,
) -> np.ndarray:
    """A posture (4,) [rad] with the end-effector on ``target`` [m], closest to ``q_pref``.

    Minimises |q - q_pref|² subject to ee(q) = target and, with ``obstacles``, to a
    clearance of at least ``min_clearance_m`` for every link/obstacle pair and, with
    ``q_limits`` (lower, upper) [rad], within those joint limits. Starts
    from ``q_init`` (default ``q_pref``), then, with ``multi_start``, from six bends of
    ``q_pref`` until one start converges. Raises :class:`NmpcError` when the target is
    out of reach or no such posture is found.
    """
    tgt = np.asarray(target, dtype=float)
    qp = np.asarray(q_pref, dtype=float)
    if tgt.shape != (3,) or qp.shape != (4,):
        raise NmpcError("inverse kinematics: target must have 3 and q_pref 4 components")
    if np.linalg.norm(tgt) > arm.reach:
        raise NmpcError(
            f"point {tgt.tolist()} is {np.linalg.norm(tgt):.3f} m from the shoulder, "
            f"beyond the reach l2+l3+l4 = {arm.reach:.3f} m"
        )
    x0 = qp.copy() if q_init is None else np.asarray(q_init, dtype=float).copy()
    bounds = None if q_limits is None else list(zip(q_limits[0], q_limits[1], strict=True))

    def f(q: np.ndarray) -> tuple[float, np.ndarray]:
        e = q - qp
        return float(e @ e), 2.0 * e

    cons = [
        {
            "type": "eq",
            "fun": lambda q: end_effector(q, arm) - tgt,
            "jac": lambda q: end_effector_jac(q, arm)[1],
        }
    ]
    if obstacles is not None and len(obstacles) > 0:
        cons.append(
            {
                "type": "ineq",
                "fun": lambda q: clearances(q, obstacles, arm).ravel() - min_clearance_m,
                "jac": lambda q: clearances_jac(q, obstacles, arm)[1].reshape(-1, 4),
            }
        )
    # deterministic multi-start: the given start, then the preference bent at the elbow/wrist
    starts = [x0] + [
        qp + np.radians(dv)
        for dv in (
            (0, 30, -30, 0),
            (0, -30, 30, 0),
            (0, 0, 30, -30),
            (0, 0, -30, 30),
            (0, 45, -60, 15),
            (0, -45, 60, -15),
        )
        if multi_start
    ]
    best: np.ndarray | None = None
    for start in starts:
        res = minimize(
            f,
            start,
            jac=True,
            method="SLSQP",
            constraints=cons,
            bounds=bounds,
            options={"maxiter": 300, "ftol": 1e-12},
        )
        q = res.x
        ok = bool(np.linalg.norm(end_effector(q, arm) - tgt) <= max(tol_m, 1e-6))
        if q_limits is not None:
            ok = ok and bool(np.all(q >= q_limits[0] - 1e-9) and np.all(q <= q_limits[1] + 1e-9))
        if obstacles is not None and len(obstacles) > 0:
            ok = ok and bool(min_clearance(q, obstacles, arm) >= min_clearance_m - 1e-6)
        if ok:
            best = q
            break
    if best is None:
        raise NmpcError(
            f"no posture found with the end-effector on {tgt.tolist()} (clearance >= {min_clearance_m} m)"
        )
    return best


NATURAL_POSTURE_DEG = (0.0, 70.0, -80.0, -60.0)
"""Posture preference (elbow up, wrist bent down) [deg]; q1 is replaced by the target's azimuth."""

START_MARGIN_M = 0.02
"""Extra clearance above ``min_clearance`` asked of the computed start posture [m]."""


class ArmGeometry:
    """Arm kinematics plus the workflow's obstacles: what the loop and the checks use."""

    def __init__(self, arm: Arm, obstacles: Spheres):
        self.arm = arm
        self.obstacles = obstacles

    @classmethod
    def from_config(
        cls, plant: PlantConfig, link_radius: float, obstacles: Sequence[Obstacle]
    ) -> ArmGeometry:
        """From ``PlantConfig`` (link lengths), the capsule radius [m] and ``[[obstacles]]``."""
        return cls(Arm.from_config(plant, link_radius), Spheres.from_config(list(obstacles)))

    def link_points(self, q: np.ndarray) -> np.ndarray:
        """Shoulder, elbow, wrist, end-effector (..., 4, 3) [m]."""
        return link_points(q, self.arm)

    def end_effector(self, q: np.ndarray) -> np.ndarray:
        return end_effector(q, self.arm)

    def obstacle_distances(self, q: np.ndarray) -> np.ndarray:
        """Per-obstacle clearance (min over links 2-4), shape (..., M) [m]."""
        q = np.asarray(q, dtype=float)
        if len(self.obstacles) == 0:
            return np.zeros(q.shape[:-1] + (0,))
        return clearances(q, self.obstacles, self.arm).min(axis=-2)

    def min_clearance(self, q: np.ndarray) -> np.ndarray:
        """True minimum clearance (...) [m] (+inf without obstacles)."""
        return min_clearance(q, self.obstacles, self.arm)


def _natural_preference(target: np.ndarray) -> np.ndarray:
    pref = np.radians(NATURAL_POSTURE_DEG)
    pref[0] = np.arctan2(target[1], target[0])
    return pref


def start_posture(
    wf: Workflow, q_init: np.ndarray | None = None, multi_start: bool = True
) -> np.ndarray:
    """The start posture (4,) [rad] of a workflow: end-effector on the first waypoint,
    within the joint limits, closest to :data:`NATURAL_POSTURE_DEG` with clearance
    >= min_clearance + START_MARGIN_M; the search starts from ``q_init`` [rad] when given
    (a nearby solution, e.g. the start posture before one obstacle was added), and
    ``multi_start=False`` tries that start only (fast, may miss a posture).
    Raises :class:`NmpcError` when there is none."""
    geom = ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    target = np.asarray(wf.path.waypoints[0], dtype=float)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    try:
        return inverse_kinematics(
            target,
            _natural_preference(target),
            geom.arm,
            geom.obstacles,
            float(wf.controller.min_clearance) + START_MARGIN_M,
            q_init=q_init,
            q_limits=(lo, hi),
            multi_start=multi_start,
        )
    except NmpcError as err:
        raise NmpcError(f"no collision-free start posture on the first waypoint: {err}") from None


def check_task(wf: Workflow, q0: np.ndarray, samples_per_m: float = 200.0) -> None:
    """Checks before a run; :class:`NmpcError` with one line on the first failure.

    * every waypoint within reach l2+l3+l4 of the shoulder;
    * the path itself (sampled every ``1/samples_per_m`` m) keeps the end-effector capsule
      off every obstacle (surface distance > link_radius + min_clearance);
    * the start posture ``q0`` [rad] is finite and clears every obstacle by min_clearance.
    """
    from nmpc.controller.path import PolylinePath

    geom = ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    arm, obs = geom.arm, geom.obstacles
    dmin = float(wf.controller.min_clearance)
    for i, w in enumerate(wf.path.waypoints):
        r = float(np.linalg.norm(w))
        if r > arm.reach:
            raise NmpcError(
                f"path waypoint {i} {list(w)} is {r:.3f} m from the shoulder, beyond the reach "
                f"l2+l3+l4 = {arm.reach:.3f} m"
            )
    path = PolylinePath.from_config(wf.path)
    if len(obs):
        pts = path.point_at(
            np.linspace(0.0, path.length, max(2, int(path.length * samples_per_m) + 1))
        )
        gap = (
            np.linalg.norm(pts[:, None, :] - obs.centers[None], axis=2)
            - obs.radii
            - arm.link_radius
        )
        j, m = np.unravel_index(int(np.argmin(gap)), gap.shape)
        if gap[j, m] < dmin:
            raise NmpcError(
                f"the path passes {gap[j, m]:.3f} m from obstacle {m} at {np.round(pts[j], 3).tolist()}, "
                f"less than min_clearance = {dmin} m (path point inside or too near an obstacle)"
            )
    q0 = np.asarray(q0, dtype=float)
    if q0.shape != (4,) or not np.all(np.isfinite(q0)):
        raise NmpcError("start posture q0 must be 4 finite joint angles")
    if len(obs):
        d = geom.obstacle_distances(q0)
        k_obs = int(np.argmin(d))
        if d[k_obs] < dmin:
            raise NmpcError(
                f"start posture {np.round(np.degrees(q0), 2).tolist()} deg collides with obstacle {k_obs} "
                f"(clearance {d[k_obs]:.3f} m < min_clearance {dmin} m)"
            )
