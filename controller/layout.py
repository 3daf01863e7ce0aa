"""Task layouts: the feasibility check of a path + obstacles, and random layouts.

**Feasibility** (:func:`check_layout`): starting from the start posture, the
inverse kinematics is followed along one lap of the path, each posture the one
closest to the previous with a clearance of at least ``min_clearance + margin``
to every obstacle. The layout is feasible when such a posture exists at every
sample and the branch is continuous: the joint speed needed between two samples
at the path's speed stays under the controller's ``dq_max_deg_s``. This is a
necessary condition for any controller (the end-effector on the path, the links
off the obstacles), checked on samples: :func:`preflight
<nmpc.controller.closed_loop.preflight>` runs it coarsely before every run.

**Over several laps** (:func:`plan_branch`): one lap's branch can end in another part of
the redundancy than it began, from where no branch goes on into the next lap (measured:
3 of 20 random layouts, where every controller, the full-model oracle included, then
tracked badly or collided in lap 2). ``plan_branch`` is a shortest path over all laps at
once through the closed-form inverse kinematics (:func:`ik_family`); the pre-run check of a
run of several laps and the generator (``LayoutRules.laps``) ask for it, and the posture
plan is made with it.

**Random layouts** (:func:`random_layout`): a reachable rectangle or polyline of
sizes drawn from :class:`LayoutRules`, then spheres put on the links of the
arm's *natural posture* (the obstacle-blind inverse kinematics closest to
:data:`~nmpc.controller.geometry.NATURAL_POSTURE_DEG`) at random points of the
path, so that the natural posture collides and the arm has to use its
redundant degree of freedom. A sphere is kept only when the layout stays
feasible (the start posture is kept while a new sphere clears it, and otherwise
looked for from the current one, :data:`REUSE_START`); a whole layout only when
the fine check passes and a branch goes on over ``rules.laps`` laps. Everything is drawn
from ``numpy.random.default_rng(seed)``: the same seed and rules give the same
layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from nmpc import NmpcError

__all__ = [
    "LayoutCheck",
    "PosturePlan",
    "plan_postures",
    "plan_branch",
    "run_laps",
    "ik_family",
    "LayoutRules",
    "Layout",
    "check_layout",
    "require_feasible",
    "require_feasible_for_run",
    "random_layout",
    "layout_workflow",
    "layout_toml",
    "rules_hash",
    "PREFLIGHT_SAMPLES",
    "PREFLIGHT_TRIES",
    "FINE_SAMPLES",
]

SOFT_CLEARANCE_WEIGHT = 100.0
"""Weight [1/m²] of the clearance shortfall below the wanted clearance against the squared
joint distance [rad²] to the previous posture, in the posture plan's branch (a 1 cm
shortfall weighs as much as a 0.1 rad step)."""

PREFLIGHT_SAMPLES = 25
"""Samples per lap of the coarse check that ``preflight`` runs before every run."""

FINE_SAMPLES = 121
"""Samples per lap of the fine check (generated layouts, tests)."""

PREFLIGHT_TRIES = (
    (PREFLIGHT_SAMPLES, 0.0),
    (FINE_SAMPLES, 0.0),
    (PREFLIGHT_SAMPLES, 0.03),
    (FINE_SAMPLES, 0.03),
)
"""(samples, margin [m]) of the checks the pre-run check tries in turn until one finds a
branch: the coarse one first (cheap, enough for most layouts), then finer and more
cautious ones before a layout is refused (the first one's reason is given)."""


@dataclass
class LayoutCheck:
    """Result of :func:`check_layout`: ``ok``, a one-line ``reason`` when not, the
    branch found (``postures`` (n, 4) [rad] at the ``points`` (n, 3) [m]) and the
    clearance of each posture [m]."""

    ok: bool
    reason: str = ""
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    postures: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    clearances: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_joint_speed_deg_s: float = 0.0

    def __bool__(self) -> bool:
        return self.ok


def _geometry(wf: Any):
    from nmpc.controller.geometry import ArmGeometry
    from nmpc.controller.path import PolylinePath

    geom = ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    return geom, PolylinePath.from_config(wf.path)


def _ik_step(
    target: np.ndarray,
    q_prev: np.ndarray,
    geom: Any,
    need: float,
    thorough: bool = True,
    q_limits: tuple[np.ndarray, np.ndarray] | None = None,
    want: float = 0.0,
) -> np.ndarray:
    """The posture closest to ``q_prev`` on ``target`` with clearance >= ``need`` (within
    ``q_limits`` [rad] when given): one short SLSQP from ``q_prev`` (the common case along
    a path), else the multi-start :func:`~nmpc.controller.geometry.inverse_kinematics`.
    ``want`` > ``need`` [m]: the distance is traded against clearance below ``want``, by
    :data:`SOFT_CLEARANCE_WEIGHT` per m² of shortfall and link-obstacle pair (a branch that
    keeps away from the obstacles where it can)."""
    from scipy.optimize import minimize

    from nmpc.controller import geometry as G

    arm, obs = geom.arm, geom.obstacles
    cons = [
        {
            "type": "eq",
            "fun": lambda q: G.end_effector(q, arm) - target,
            "jac": lambda q: G.end_effector_jac(q, arm)[1],
        }
    ]
    if len(obs):
        cons.append(
            {
                "type": "ineq",
                "fun": lambda q: G.clearances(q, obs, arm).ravel() - need,
                "jac": lambda q: G.clearances_jac(q, obs, arm)[1].reshape(-1, 4),
            }
        )

    soft = want > need and len(obs) > 0

    def f(q: np.ndarray) -> tuple[float, np.ndarray]:
        e = q - q_prev
        val, grad = float(e @ e), 2.0 * e
        if soft:
            d, J = G.clearances_jac(q, obs, arm)
            short = np.maximum(want - d.ravel(), 0.0)
            val += SOFT_CLEARANCE_WEIGHT * float(short @ short)
            grad = grad - 2.0 * SOFT_CLEARANCE_WEIGHT * (short @ J.reshape(-1, 4))
        return val, grad

    res = minimize(
        f,
        q_prev,
        jac=True,
        method="SLSQP",
        constraints=cons,
        bounds=None if q_limits is None else list(zip(q_limits[0], q_limits[1], strict=True)),
        options={"maxiter": 60, "ftol": 1e-10},
    )
    q = res.x
    inside = q_limits is None or bool(
        np.all(q >= q_limits[0] - 1e-9) and np.all(q <= q_limits[1] + 1e-9)
    )
    if (
        inside
        and np.linalg.norm(G.end_effector(q, arm) - target) <= 1e-6
        and (not len(obs) or float(G.min_clearance(q, obs, arm)) >= need - 1e-6)
    ):
        return q
    if not thorough:
        raise NmpcError(f"no posture found with the end-effector on {target.tolist()}")
    return G.inverse_kinematics(target, q_prev, arm, obs, need, q_init=q_prev, q_limits=q_limits)


def check_layout(
    wf: Any,
    q0: np.ndarray | None = None,
    *,
    samples: int = FINE_SAMPLES,
    margin_m: float = 0.01,
    thorough: bool = True,
    want_margin_m: float = 0.0,
) -> LayoutCheck:
    """Is there a continuous collision-free inverse-kinematics branch along ``wf``'s path?

    ``q0`` [rad]: the start posture (default: ``simulate.q0_deg`` or the computed one).
    ``samples``: points over one lap; ``margin_m``: clearance asked above
    ``controller.min_clearance`` [m]; ``thorough=False`` skips the multi-start inverse
    kinematics where the one from the previous posture fails (faster, may refuse a
    feasible layout). Never raises for an infeasible layout: the
    answer is ``LayoutCheck(ok=False, reason=...)``. ``want_margin_m`` > ``margin_m``: the
    branch keeps that margin where it can (a soft clearance, see :func:`_ik_step`).
    """
    from nmpc.controller import geometry as G

    if samples < 2:
        raise NmpcError("check_layout needs samples >= 2")
    geom, path = _geometry(wf)
    need = float(wf.controller.min_clearance) + float(margin_m)
    if q0 is None:
        try:
            if wf.simulate.q0_deg is not None:
                q0 = np.radians(np.asarray(wf.simulate.q0_deg, dtype=float))
            else:
                q0 = G.start_posture(wf)
        except NmpcError as err:
            return LayoutCheck(False, str(err))
    q = np.asarray(q0, dtype=float)
    s = np.linspace(0.0, path.length, samples)
    pts = path.point_at(s)
    far = np.linalg.norm(pts, axis=1) > geom.arm.reach
    if far.any():
        i = int(np.argmax(far))
        return LayoutCheck(
            False,
            f"path point {np.round(pts[i], 3).tolist()} (s = {s[i]:.2f} m) is beyond the reach "
            f"l2+l3+l4 = {geom.arm.reach:.3f} m",
            pts,
        )
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    limits = (lo, hi)
    if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
        return LayoutCheck(
            False,
            f"the start posture {np.round(np.degrees(q), 1).tolist()} deg is outside the joint "
            f"limits {list(wf.joint_limits_deg()[0])} .. {list(wf.joint_limits_deg()[1])} deg",
            pts,
        )
    qs, clear = [q], [float(geom.min_clearance(q))]
    if clear[0] < need - 1e-6:
        return LayoutCheck(
            False,
            f"the start posture clears the obstacles by {clear[0]:.3f} m, less than "
            f"min_clearance + margin = {need:.3f} m",
            pts,
        )
    dt = path.lap_time_s * (s[1] - s[0]) / path.length
    vmax = math.radians(float(wf.controller.dq_max_deg_s))
    top = 0.0
    for i in range(1, samples):
        try:
            q_new = _ik_step(
                pts[i], q, geom, need, thorough, limits, want=need - margin_m + want_margin_m
            )
        except NmpcError:
            return LayoutCheck(
                False,
                f"no posture within the joint limits with clearance >= {need:.3f} m "
                "(min_clearance + margin) reaches "
                f"path point {np.round(pts[i], 3).tolist()} (s = {s[i]:.2f} m of {path.length:.2f})"
                " near the previous one",
                pts[:i],
                np.array(qs),
                np.array(clear),
                top,
            )
        speed = float(np.abs(q_new - q).max() / dt)
        top = max(top, speed)
        if speed > vmax:
            return LayoutCheck(
                False,
                f"the collision-free branch jumps at s = {s[i]:.2f} m: "
                f"{math.degrees(speed):.0f} deg/s needed, more than dq_max = "
                f"{wf.controller.dq_max_deg_s:g} deg/s",
                pts[:i],
                np.array(qs),
                np.array(clear),
                math.degrees(top),
            )
        q = q_new
        qs.append(q)
        clear.append(float(geom.min_clearance(q)))
    return LayoutCheck(True, "", pts, np.array(qs), np.array(clear), math.degrees(top))


def require_feasible(wf: Any, q0: np.ndarray | None = None, **kwargs: Any) -> LayoutCheck:
    """:func:`check_layout`, raising :class:`NmpcError` with its reason when infeasible."""
    res = check_layout(wf, q0, **kwargs)
    if not res.ok:
        raise NmpcError(f"infeasible layout: {res.reason}")
    return res


def _layout_key(wf: Any, q0: np.ndarray, *extra: Any) -> str:
    """A key of what a layout check or plan reads (the arm, the controller settings, the
    joint limits, the path, the obstacles, the start posture) and ``extra``."""
    from nmpc.workflows.schema import section_hash

    return section_hash(
        *extra,
        wf.plant,
        wf.controller,
        wf.joint_limits_deg(),
        wf.path,
        list(wf.obstacles),
        [float(v) for v in q0],
    )


_RUN_VERDICTS: dict[str, str] = {}  # geometry key -> "" (feasible) or the reason


def require_feasible_for_run(wf: Any, q0: np.ndarray, duration_s: float | None = None) -> None:
    """The check every run makes before it starts (:data:`PREFLIGHT_TRIES`: coarse at the
    run's own ``min_clearance`` first, finer and with a margin before refusing), and, for a
    run of more than one lap (``duration_s`` [s]), that a branch goes on over all of them
    (:func:`plan_branch`, else the greedy branch lap after lap). Remembered per layout for
    this process: the runs of a pipeline or of a sweep worker share a layout and pay for
    the check once."""
    laps = run_laps(wf, duration_s) if duration_s is not None else 1
    key = _layout_key(wf, q0, laps)
    if key not in _RUN_VERDICTS:
        # the check follows one branch greedily (the posture closest to the previous one),
        # so a coarse step or a tight clearance can lead it into a corner that a finer or
        # more cautious branch avoids; any branch found proves the layout feasible
        reason = ""
        for samples, margin in PREFLIGHT_TRIES:
            res = check_layout(wf, q0, samples=samples, margin_m=margin)
            if res.ok:
                reason = ""
                break
            reason = reason or res.reason  # the first (coarse, tightest) attempt's reason
        if not reason and laps > 1:
            # the soft margin does not change whether a branch exists; with the plan's own
            # margin the plan (plan_postures) reuses this branch
            whole = _run_branch(wf, q0, laps, FINE_SAMPLES)
            if not whole.ok and _greedy_laps(wf, q0, laps)[1]:
                reason = (
                    f"a branch clears one lap but none goes on over the run's {laps} laps "
                    f"({whole.reason}): shorten the run or move an obstacle"
                )
        _RUN_VERDICTS[key] = reason
    if _RUN_VERDICTS[key]:
        raise NmpcError(f"infeasible layout: {_RUN_VERDICTS[key]}")


@dataclass(frozen=True)
class PosturePlan:
    """A collision-free posture along the path over time (planned redundancy): postures
    ``q`` (n, 4) [rad] at times ``t`` (n,) [s] (increasing, from 0), linearly interpolated;
    beyond ``t[-1]`` the last lap repeats (``period_s``, a closed path) or the last posture
    holds. ``min_clearance_m``: the smallest clearance of its postures [m]."""

    t: np.ndarray
    q: np.ndarray
    min_clearance_m: float
    period_s: float | None

    def posture(self, t: np.ndarray | float) -> np.ndarray:
        """Planned posture(s) at time(s) ``t`` [s], shape (..., 4) [rad]."""
        t = np.asarray(t, dtype=float)
        end = float(self.t[-1])
        if self.period_s is not None:
            p = self.period_s
            t = np.where(t > end, end - p + np.mod(t - end, p), t)
        return np.stack([np.interp(t, self.t, self.q[:, i]) for i in range(4)], axis=-1)


PLAN_GRID = 360
"""Values per branch of the last link's absolute angle (the redundant degree of freedom,
1 degree apart) at which :func:`plan_branch` samples the inverse kinematics."""

JOINT_SOFT_DEG = 5.0
"""Distance to a joint limit [deg] below which :func:`plan_branch` pays
:data:`JOINT_SOFT_WEIGHT` per rad² of shortfall (room for the joint-limit tube)."""

JOINT_SOFT_WEIGHT = 10.0


def ik_family(
    target: np.ndarray, arm: Any, limits: tuple[np.ndarray, np.ndarray], grid: int = PLAN_GRID
) -> np.ndarray:
    """Every posture with the end-effector on ``target`` [m] within ``limits`` [rad], sampled
    along the redundancy: the azimuth ``q1`` towards the target or away from it, the last
    link's absolute angle ``q2 + q3 + q4`` on ``grid`` values, the elbow either way; shape
    (k, 4) [rad] (closed form, the planar three-link chain). Each angle is taken in
    ``[lo, lo + 2π)`` of its limits (one representation per posture)."""
    x, y, z = (float(v) for v in target)
    r, az = math.hypot(x, y), math.atan2(y, x)
    psi = np.linspace(-np.pi, np.pi, grid, endpoint=False)
    l2, l3, l4 = arm.l2, arm.l3, arm.l4
    out = []
    for q1, rho in ((az, r), (az + np.pi, -r)):
        wr, wz = rho - l4 * np.cos(psi), z - l4 * np.sin(psi)
        c3 = (wr**2 + wz**2 - l2**2 - l3**2) / (2 * l2 * l3)
        ok = np.abs(c3) <= 1.0
        for sign in (1.0, -1.0):
            q3 = sign * np.arccos(np.clip(c3[ok], -1.0, 1.0))
            q2 = np.arctan2(wz[ok], wr[ok]) - np.arctan2(l3 * np.sin(q3), l2 + l3 * np.cos(q3))
            q4 = psi[ok] - q2 - q3
            out.append(np.stack([np.full_like(q2, q1), q2, q3, q4], axis=-1))
    q = np.concatenate(out)
    lo, hi = limits
    q = lo + np.mod(q - lo, 2 * np.pi)
    return q[np.all(q <= hi + 1e-12, axis=1)]


MID_TRIES = 20
"""Rounds per sample in which :func:`plan_branch` replaces steps that pass an obstacle
between two samples by the next best step."""


def _step_clearance(qa: np.ndarray, qb: np.ndarray, obs: Any, arm: Any) -> np.ndarray:
    """Smallest clearance [m] of 3 postures interpolated between each ``qa`` and ``qb``
    (k, 4) [rad]: a step between two clear postures may still pass through an obstacle."""
    from nmpc.controller import geometry as G

    f = np.array([0.25, 0.5, 0.75])[:, None, None]
    return G.min_clearance(qa[None] + f * (qb - qa)[None], obs, arm).min(0)


def plan_branch(
    wf: Any,
    q0: np.ndarray,
    *,
    laps: int = 1,
    close: bool = False,
    samples: int = FINE_SAMPLES,
    margin_m: float = 0.0,
    want_margin_m: float = 0.0,
    max_speed_deg_s: float | None = None,
    grid: int = PLAN_GRID,
) -> LayoutCheck:
    """The best collision-free inverse-kinematics branch from ``q0`` [rad] along ``laps``
    laps of ``wf``'s path (a closed path; an open one has one lap) and, with ``close``, back
    to ``q0`` at the end: a branch that repeats lap after lap.

    A shortest path (dynamic programming) through the postures of :func:`ik_family` at
    ``samples`` points per lap: each posture clears every obstacle by ``min_clearance +
    margin_m`` (hard) and stays within the joint limits; consecutive ones differ by at most
    ``max_speed_deg_s`` (default ``dq_max``) at the path's speed, per joint. The cost is
    the sum of the squared joint steps [rad²] (the smoothest branch), plus
    :data:`SOFT_CLEARANCE_WEIGHT` per m² of clearance below ``min_clearance +
    want_margin_m`` and link-obstacle pair, plus :data:`JOINT_SOFT_WEIGHT` per rad² closer
    than :data:`JOINT_SOFT_DEG` to a joint limit. Unlike the greedy branch of
    :func:`check_layout`, which takes the closest posture at each step and can end a lap
    where the next lap cannot go on, it sees every lap at once. ``ok=False`` with a reason
    when no such branch exists on the grid. A step between two samples must clear the
    obstacles at 3 interpolated postures too. ``clearances``: each posture's, and the
    smallest of the interpolated ones before it."""
    from nmpc.controller import geometry as G

    geom, path = _geometry(wf)
    arm, obs = geom.arm, geom.obstacles
    need = float(wf.controller.min_clearance) + float(margin_m)
    want = float(wf.controller.min_clearance) + float(want_margin_m)
    laps = max(1, int(laps)) if path.closed else 1
    q0 = np.asarray(q0, dtype=float)
    s = np.linspace(0.0, path.length, samples)
    pts = path.point_at(s)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    soft = math.radians(JOINT_SOFT_DEG)
    vmax = float(wf.controller.dq_max_deg_s if max_speed_deg_s is None else max_speed_deg_s)
    dt = path.lap_time_s * s[1] / path.length
    step = math.radians(vmax) * dt
    n = laps * (samples - 1) + 1

    def score(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cost = JOINT_SOFT_WEIGHT * (
            np.maximum(lo + soft - Q, 0.0) ** 2 + np.maximum(Q - hi + soft, 0.0) ** 2
        ).sum(1)
        if not len(obs):
            return Q, cost, np.full(len(Q), np.inf)
        d = G.clearances(Q, obs, arm).reshape(len(Q), -1)
        keep = d.min(1) >= need - 1e-9
        short = np.maximum(want - d[keep], 0.0)
        return Q[keep], cost[keep] + SOFT_CLEARANCE_WEIGHT * (short**2).sum(1), d[keep].min(1)

    family: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def nodes(i: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scored postures of layer ``i``, at path point ``k`` (the start posture alone
        at the start, and at the end with ``close``)."""
        if i == 0 or (close and i == n - 1):
            return score(q0[None])
        if k not in family:
            family[k] = score(ik_family(pts[k], arm, (lo, hi), grid))
        return family[k]

    Q, cost, cl = nodes(0, 0)
    if not len(Q):
        return LayoutCheck(False, "the start posture does not clear the obstacles", pts)
    layers, clears, back = [Q], [cl], []
    for i in range(1, n):
        k = i % (samples - 1) if path.closed else i  # the point on the path of layer i
        Qb, cb, clb = nodes(i, k)
        lap = (i - 1) // (samples - 1) + 1
        where = f"path point {np.round(pts[k], 3).tolist()} of lap {lap}"
        if not len(Qb):
            return LayoutCheck(
                False, f"no collision-free posture within the joint limits reaches {where}", pts
            )
        tot = np.broadcast_to(cost, (len(Qb), len(Q))).copy()
        far = np.zeros(tot.shape, dtype=bool)
        for j in range(4):
            dj = Qb[:, None, j] - Q[None, :, j]
            tot += dj * dj
            far |= np.abs(dj) > step
        tot[far] = np.inf
        rows = np.arange(len(Qb))
        for attempt in range(MID_TRIES + 1):  # the chosen steps must clear between samples too
            arg = tot.argmin(1)
            best = tot[rows, arg]
            live = np.flatnonzero(np.isfinite(best))
            if not len(obs) or not len(live):
                break
            bad = live[_step_clearance(Q[arg[live]], Qb[live], obs, arm) < need - 1e-9]
            if not len(bad):
                break
            if attempt == MID_TRIES:  # rounds used up: those postures have no clear step
                best[bad] = np.inf
            tot[bad, arg[bad]] = np.inf
        cost = best + cb
        if not np.isfinite(cost).any():
            return LayoutCheck(
                False,
                f"no collision-free branch within {vmax:g} deg/s continues to {where}"
                + (" (and back to the start posture)" if close and i == n - 1 else ""),
                pts,
            )
        layers.append(Qb)
        clears.append(clb)
        back.append(arg)
        Q = Qb
    idx = [int(np.argmin(cost))]
    for arg in reversed(back):
        idx.append(int(arg[idx[-1]]))
    idx.reverse()
    qs = np.array([layers[i][j] for i, j in enumerate(idx)])
    cl = np.array([clears[i][j] for i, j in enumerate(idx)])
    if len(obs) and n > 1:  # between the samples: the interpolated postures
        cl[1:] = np.minimum(cl[1:], _step_clearance(qs[:-1], qs[1:], obs, arm))
    top = float(np.abs(np.diff(qs, axis=0)).max() / dt) if n > 1 else 0.0
    full = np.concatenate([pts] + [pts[1:]] * (laps - 1)) if laps > 1 else pts
    return LayoutCheck(True, "", full, qs, cl, math.degrees(top))


_PLANS: dict[str, PosturePlan | None] = {}  # geometry + horizon key -> plan, for this process


_BRANCHES: dict[str, LayoutCheck] = {}  # geometry + laps + samples key -> branch, this process


def _run_branch(wf: Any, q0: np.ndarray, laps: int, samples: int) -> LayoutCheck:
    """:func:`plan_branch` over ``laps`` laps with the plan's soft margin
    (``controller.posture_margin_m``), remembered per layout for this process: the pre-run
    check and the posture plan of a run ask for the same branch."""
    key = _layout_key(wf, q0, "branch", laps, samples)
    if key not in _BRANCHES:
        _BRANCHES[key] = plan_branch(
            wf,
            q0,
            laps=laps,
            samples=samples,
            want_margin_m=float(wf.controller.posture_margin_m),
        )
    return _BRANCHES[key]


def run_laps(wf: Any, duration_s: float | None) -> int:
    """Laps of ``wf``'s closed path in a run of ``duration_s`` [s] (default: two); 1 for an
    open path."""
    lap = float(wf.path.lap_time_s)
    if not wf.path.closed:
        return 1
    return max(1, math.ceil((2 * lap if duration_s is None else float(duration_s)) / lap - 1e-9))


def _greedy_laps(wf: Any, q0: np.ndarray, laps: int) -> tuple[list[LayoutCheck], str]:
    """The greedy branch of :func:`check_layout` lap after lap, each lap from where the
    previous one ended with the first of the plan's tries that finds one; the laps found
    and, when a lap has none, the first try's reason."""
    c = wf.controller
    m, n = float(c.posture_margin_m), int(c.posture_samples)
    # the greedy branch can run into a corner that another step or margin avoids (as in the
    # pre-run check): the soft margin first, then a hard one, then the pre-run check's tries
    tries = [(n, 0.0, m), (n, m, 0.0)] + [(k, h, w) for k, h in PREFLIGHT_TRIES for w in (m, 0.0)]
    found: list[LayoutCheck] = []
    q = np.asarray(q0, dtype=float)
    for k in range(laps):
        res, reason = None, ""
        # a later lap only at full resolution: where only a coarse branch continues, the fine
        # one needs more than dq_max between samples (measured: on 3 of 20 random layouts a
        # coarse second lap led into collisions)
        for samples, hard, want in dict.fromkeys(t for t in tries if k == 0 or t[0] >= n):
            res = check_layout(wf, q, samples=samples, margin_m=hard, want_margin_m=want)
            if res.ok:
                break
            reason = reason or res.reason
        if res is None or not res.ok:
            return found, f"lap {k + 1}: {reason}"
        found.append(res)
        q = res.postures[-1]
    return found, ""


def plan_postures(wf: Any, q0: np.ndarray, duration_s: float | None = None) -> PosturePlan | None:
    """The posture plan of ``wf`` from the start posture ``q0`` [rad] over a run of
    ``duration_s`` [s] (default: two laps of a closed path): the branch of
    :func:`plan_branch` over all the run's laps at once (``controller.posture_samples`` per
    lap; clearance >= ``min_clearance``, and ``posture_margin_m`` more where the branch can
    keep it). Where that finds none (its grid can miss a narrow passage), the greedy branch
    of :func:`check_layout` lap after lap, as far as it goes. On a closed path one more lap
    follows, planned from the plan's last posture (the horizon reaches past the run's end:
    :func:`_continued`); beyond that the last lap repeats. None when no branch is found.
    Remembered per layout for this process."""

    c = wf.controller
    lap = float(wf.path.lap_time_s)
    laps = run_laps(wf, duration_s)
    key = _layout_key(wf, q0, "plan", laps)
    if key in _PLANS:
        return _PLANS[key]
    period = lap if wf.path.closed else None
    whole = _run_branch(wf, q0, laps, int(c.posture_samples))
    plan = None
    if whole.ok:
        t = np.linspace(0.0, laps * lap, len(whole.postures))
        plan = PosturePlan(t, whole.postures, float(whole.clearances.min()), period)
    else:
        found, _ = _greedy_laps(wf, q0, laps)
        ts, qs, cs = [], [], []
        for k, res in enumerate(found):
            tk = k * lap + np.linspace(0.0, lap, len(res.postures))
            start = 0 if k == 0 else 1  # a lap starts where the previous one ended
            ts.append(tk[start:])
            qs.append(res.postures[start:])
            cs.append(res.clearances[start:])
        if ts:
            plan = PosturePlan(
                np.concatenate(ts), np.concatenate(qs), float(np.concatenate(cs).min()), period
            )
    if plan is not None and period is not None:
        plan = _continued(wf, plan, period)
    _PLANS[key] = plan
    return plan


def _continued(wf: Any, plan: PosturePlan, lap: float) -> PosturePlan:
    """``plan`` with one more lap planned from its last posture (the greedy branch of
    :func:`check_layout`), where one is found: the NMPC's horizon reaches past the run's
    end, and the last lap repeated from there would jump back to where that lap began
    (measured: up to 26° on joint 4, which the 50-Hz controller with Nc = 5 chased with a
    wrist flick over the velocity bound in the run's last steps). The run's part of the
    plan is unchanged."""
    found, _ = _greedy_laps(wf, plan.q[-1], 1)
    if not found:
        return plan
    res = found[0]
    t_end = float(plan.t[-1])
    tk = t_end + np.linspace(0.0, lap, len(res.postures))
    return PosturePlan(
        np.concatenate([plan.t, tk[1:]]),
        np.concatenate([plan.q, res.postures[1:]]),
        min(plan.min_clearance_m, float(res.clearances[1:].min())),
        plan.period_s,
    )


Range = tuple[float, float]

REUSE_START = True
"""Sphere placement in :func:`random_layout` keeps the start posture while a new sphere
clears it, and otherwise looks for it from the current one with a single start (the fine
check of the finished layout is unchanged). ``False`` runs the multi-start search for every
candidate sphere, as before (``benchmarks/layout_draw.py`` compares the two)."""


class LayoutRules(BaseModel):
    """What :func:`random_layout` may draw (lengths [m], angles [deg])."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    shape: Literal["rectangle", "polyline", "any"] = Field(
        "rectangle", description="path kind ('any': either, 50/50)"
    )
    center_x: Range = Field((0.45, 0.6), description="x of the path's centre [m]")
    center_y: Range = Field((-0.1, 0.1), description="y of the path's centre [m]")
    center_z: Range = Field((0.25, 0.4), description="z of the path's centre [m]")
    width: Range = Field((0.3, 0.6), description="rectangle width (horizontal) [m]")
    height: Range = Field((0.2, 0.4), description="rectangle height (vertical) [m]")
    yaw_deg: Range = Field((-25.0, 25.0), description="rotation of the rectangle about z [deg]")
    polyline_points: tuple[int, int] = Field((3, 5), description="polyline corner count")
    segment: Range = Field((0.15, 0.35), description="polyline segment length [m]")
    min_radius_from_base: float = Field(0.3, ge=0.0, description="path kept this far out [m]")
    max_reach_fraction: float = Field(0.92, gt=0.0, le=1.0, description="of l2+l3+l4 [-]")
    n_spheres: int = Field(4, ge=0, le=16, description="spheres per layout")
    radius: Range = Field((0.04, 0.06), description="sphere radius [m]")
    margin_m: float = Field(0.03, ge=0.0, description="clearance above min_clearance [m]")
    sphere_tries: int = Field(100, ge=1, description="placements tried per drawn path")
    check_samples: int = Field(FINE_SAMPLES, ge=2, description="samples of the final check")
    laps: int = Field(
        2,
        ge=1,
        le=20,
        description="laps of a closed path over which a collision-free branch must go on "
        "(plan_branch): a branch can end a lap where the next one cannot continue",
    )
    max_tries: int = Field(30, ge=1, description="layouts drawn before giving up")

    @model_validator(mode="after")
    def _ordered(self) -> LayoutRules:
        for name in ("center_x", "center_y", "center_z", "width", "height", "yaw_deg", "segment"):
            lo, hi = getattr(self, name)
            if hi < lo:
                raise ValueError(f"{name}: the upper bound is below the lower one")
        if self.radius[0] <= 0 or self.radius[1] < self.radius[0]:
            raise ValueError("radius: need 0 < low <= high")
        if self.polyline_points[0] < 2 or self.polyline_points[1] < self.polyline_points[0]:
            raise ValueError("polyline_points: need 2 <= low <= high")
        return self


@dataclass(frozen=True)
class Layout:
    """A generated layout: path waypoints [m], ``closed``, obstacles (centre, radius) [m],
    the start posture [deg] and the seed and rules it came from."""

    waypoints: tuple[tuple[float, float, float], ...]
    closed: bool
    obstacles: tuple[tuple[tuple[float, float, float], float], ...]
    q0_deg: tuple[float, float, float, float]
    seed: int
    rules: LayoutRules

    def path_dict(self, lap_time_s: float) -> dict[str, Any]:
        return {
            "waypoints": [list(w) for w in self.waypoints],
            "closed": self.closed,
            "lap_time_s": lap_time_s,
        }

    def obstacle_dicts(self) -> list[dict[str, Any]]:
        return [{"center": list(c), "radius": r} for c, r in self.obstacles]


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _draw_path(rng: np.random.Generator, rules: LayoutRules) -> tuple[np.ndarray, bool]:
    c = np.array([_u(rng, rules.center_x), _u(rng, rules.center_y), _u(rng, rules.center_z)])
    shape = rules.shape
    if shape == "any":
        shape = "rectangle" if rng.random() < 0.5 else "polyline"
    if shape == "rectangle":
        w, h = _u(rng, rules.width), _u(rng, rules.height)
        az = math.atan2(c[1], c[0]) + math.radians(_u(rng, rules.yaw_deg))
        side = np.array([-math.sin(az), math.cos(az), 0.0])  # horizontal, across the radial
        up = np.array([0.0, 0.0, 1.0])
        pts = [c + sx * w / 2 * side + sz * h / 2 * up for sx, sz in ((-1, 1), (1, 1), (1, -1))]
        pts.append(c - w / 2 * side - h / 2 * up)
        return np.array(pts), True
    n = int(rng.integers(rules.polyline_points[0], rules.polyline_points[1] + 1))
    pts = [c]
    for _ in range(n - 1):
        d = rng.normal(size=3)
        d[0] *= 0.3  # mostly across the arm's reach, not towards it
        d /= np.linalg.norm(d)
        pts.append(pts[-1] + _u(rng, rules.segment) * d)
    return np.array(pts), False


def _reachable(pts: np.ndarray, reach: float, rules: LayoutRules) -> bool:
    r = np.linalg.norm(pts, axis=1)
    rho = np.linalg.norm(pts[:, :2], axis=1)
    return bool(
        np.all(r <= rules.max_reach_fraction * reach)
        and np.all(rho >= rules.min_radius_from_base)
        and np.all(pts[:, 0] > 0.1)
    )


def layout_workflow(base: Any, waypoints: Any, closed: bool, obstacles: Any, q0_deg: Any) -> Any:
    """``base`` with its path, obstacles and start posture replaced (validated)."""
    from nmpc.workflows.schema import parse_workflow

    data = base.to_dict()
    data["path"] = {**data["path"], "waypoints": [list(map(float, w)) for w in waypoints]}
    data["path"]["closed"] = bool(closed)
    data["obstacles"] = [{"center": list(map(float, c)), "radius": float(r)} for c, r in obstacles]
    data["simulate"] = {
        **data["simulate"],
        "q0_deg": None if q0_deg is None else [float(x) for x in q0_deg],
    }
    return parse_workflow(data, source="layout")


def _natural_branch(wf: Any, pts: np.ndarray) -> np.ndarray:
    from nmpc.controller import geometry as G

    arm = G.Arm.from_config(wf.plant, wf.controller.link_radius)
    lo, hi = (np.radians(np.asarray(b, dtype=float)) for b in wf.joint_limits_deg())
    limits = (lo, hi)
    qs, qn = [], None
    for p in pts:
        pref = np.radians(G.NATURAL_POSTURE_DEG)
        pref[0] = math.atan2(p[1], p[0])
        qn = G.inverse_kinematics(p, pref, arm, q_init=qn, q_limits=limits)
        qs.append(qn)
    return np.array(qs)


def _try_layout(rng: np.random.Generator, base: Any, rules: LayoutRules) -> tuple[Any, list] | None:
    from nmpc.controller import geometry as G
    from nmpc.controller.path import PolylinePath

    arm = G.Arm.from_config(base.plant, base.controller.link_radius)
    wps, closed = _draw_path(rng, rules)
    if not _reachable(wps, arm.reach, rules):
        return None
    wf = layout_workflow(base, wps, closed, [], None)
    path = PolylinePath.from_config(wf.path)
    pts = path.point_at(np.linspace(0.0, path.length, 25))
    if not _reachable(pts, arm.reach, rules):
        return None
    try:
        natural = _natural_branch(wf, pts)
    except NmpcError:
        return None
    dense = path.point_at(np.linspace(0.0, path.length, max(50, int(path.length * 200))))
    need_path = base.controller.link_radius + base.controller.min_clearance + rules.margin_m
    need = base.controller.min_clearance + rules.margin_m
    need_start = base.controller.min_clearance + G.START_MARGIN_M
    spheres: list = []
    branch: LayoutCheck | None = None
    try:  # the start posture with the spheres kept so far (none yet)
        q0_cur = G.start_posture(wf)
    except NmpcError:
        return None
    for _ in range(rules.sphere_tries):
        if len(spheres) >= rules.n_spheres:
            break
        i = int(rng.integers(0, len(pts)))
        link = int(rng.integers(0, 3))  # segment shoulder-elbow, elbow-wrist, wrist-tip
        lo_hi = ((0.6, 0.95), (0.1, 0.9), (0.1, 0.35))[link]  # off the shoulder and the tip
        frac = float(rng.uniform(*lo_hi))
        lp = G.link_points(natural[i], arm)
        center = lp[link] + frac * (lp[link + 1] - lp[link])
        radius = _u(rng, rules.radius)
        if np.min(np.linalg.norm(dense - center, axis=1)) - radius < need_path:
            continue  # the end-effector's own path must stay clear
        if any(np.linalg.norm(center - np.asarray(c)) < r + radius for c, r in spheres):
            continue
        trial = [*spheres, (tuple(float(x) for x in center), float(radius))]
        cand = layout_workflow(base, wps, closed, trial, None)
        one = G.Spheres(np.array([center]), np.array([radius]))
        if REUSE_START and float(G.min_clearance(q0_cur, one, arm)) >= need_start:
            # a constraint inactive at the current optimum leaves it optimal: the start
            # posture is unchanged, no multi-start search needed
            q0 = q0_cur
        else:
            try:
                if REUSE_START:
                    q0 = G.start_posture(cand, q_init=q0_cur, multi_start=False)
                else:
                    q0 = G.start_posture(cand)
            except NmpcError:
                continue
        if (
            branch is not None
            and np.allclose(branch.postures[0], q0, atol=1e-6)
            and float(G.min_clearance(branch.postures, one, arm).min()) >= need
        ):
            spheres, q0_cur = trial, q0  # the current branch already clears it
            continue
        quick = check_layout(
            cand, q0, samples=PREFLIGHT_SAMPLES, margin_m=rules.margin_m, thorough=False
        )
        if quick.ok:
            spheres, branch, q0_cur = trial, quick, q0
    if len(spheres) < rules.n_spheres:
        return None
    final = layout_workflow(base, wps, closed, spheres, None)
    q0 = q0_cur
    if not check_layout(final, q0, samples=rules.check_samples, margin_m=rules.margin_m).ok:
        return None
    if closed and rules.laps > 1:
        laps = plan_branch(
            final, q0, laps=rules.laps, samples=rules.check_samples, margin_m=rules.margin_m
        )
        if not laps.ok:
            return None
    return (wps, closed, q0), spheres


def random_layout(seed: int, rules: LayoutRules | None = None, base: Any = None) -> Layout:
    """A random feasible layout (path + spheres) for the arm of ``base`` (a workflow,
    default the built-in ``paper``); reproducible from ``seed``.

    Raises :class:`NmpcError` when ``rules.max_tries`` draws give no feasible layout.
    """
    from nmpc.workflows.schema import builtin_workflow

    rules = rules or LayoutRules()
    base = base if base is not None else builtin_workflow("paper")
    if seed < 0:
        raise NmpcError("layout seed must be >= 0")
    rng = np.random.default_rng([int(seed), 18])
    for _ in range(rules.max_tries):
        got = _try_layout(rng, base, rules)
        if got is None:
            continue
        (wps, closed, q0), spheres = got

        def p3(v: Any) -> tuple[float, float, float]:
            return (round(float(v[0]), 6), round(float(v[1]), 6), round(float(v[2]), 6))

        qd = (np.degrees(q0) + 180.0) % 360.0 - 180.0  # the same posture, angles in [-180, 180)
        return Layout(
            waypoints=tuple(p3(w) for w in wps),
            closed=closed,
            obstacles=tuple((p3(c), round(float(r), 6)) for c, r in spheres),
            q0_deg=(float(qd[0]), float(qd[1]), float(qd[2]), float(qd[3])),
            seed=int(seed),
            rules=rules,
        )
    raise NmpcError(
        f"no feasible layout in {rules.max_tries} draws for seed {seed} (loosen the layout rules)"
    )


def rules_hash(rules: LayoutRules) -> str:
    """sha256 of the rules (canonical JSON)."""
    from nmpc.workflows.schema import section_hash

    return section_hash("layout-rules", rules.model_dump())


def layout_toml(layout: Layout, extends: str, base: Any) -> str:
    """A workflow TOML that ``extends`` the base and sets path, obstacles and start posture."""
    import tomli_w

    doc = {
        "extends": extends,
        "name": f"{base.name}-layout-{layout.seed}",
        "description": (
            f"random layout, seed {layout.seed}, rules sha256 {rules_hash(layout.rules)[:16]} "
            f"(nmpc layout random); rules: {layout.rules.model_dump_json()}"
        ),
        "path": layout.path_dict(base.path.lap_time_s),
        "simulate": {"q0_deg": [round(x, 6) for x in layout.q0_deg]},
        "obstacles": layout.obstacle_dicts(),
    }
    return tomli_w.dumps(doc)
