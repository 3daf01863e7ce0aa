"""The closed-loop co-simulation behind ``nmpc simulate``.

Every sampling instant t_k = k·Ts the loop reads the plant, asks the controller
for voltages, holds them for Ts while stepping the FMU at the log rate (the
plant, the clearance and the 3-D scene are logged at every sub-step), applies
the scenario's events at their time, and lets the online learner see the new
measurement. Plant, controller and learner each expose ``reset``/``step``
(``update`` for the learner), so the loop itself is a few lines.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError, __version__
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.kinds import ControllerKind, ControlStep, controller_kind
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import ControllerConfig, Workflow, resolve_seed

if TYPE_CHECKING:
    from nmpc.controller.fastpred import NetParams
    from nmpc.controller.predictors import Predictor
    from nmpc.data.types import Transitions
    from nmpc.plant_fmu.plant import Plant

__all__ = [
    "ClosedLoopController",
    "RunSetup",
    "check_task",
    "controller_config",
    "preflight",
    "make_controller",
    "simulate",
    "start_posture",
]


class ClosedLoopController:
    """A controller block of the loop: ``reset()``, ``step(t, q, dq) -> result``,
    ``observe(q, dq, V, q_next, dq_next) -> learn time [s]``.

    ``result`` is a :class:`~nmpc.controller.kinds.ControlStep`.
    """

    def __init__(
        self, nmpc: Any, learner: Any = None, plant_sync: Callable[[], None] | None = None
    ):
        self.nmpc = nmpc
        self.learner = learner
        self._sync = plant_sync
        self.learn_error: str | None = None
        """Why the last :meth:`observe` skipped its update (None: it did not)."""
        self.posture_plan: Any = None
        """The NMPC's :class:`~nmpc.controller.layout.PosturePlan`, or None (none planned)."""

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        self.nmpc.reset()

    def step(self, t: float, q: np.ndarray, dq: np.ndarray) -> ControlStep:
        if self._sync is not None:
            self._sync()
        return self.nmpc.step(t, q, dq)

    def observe(self, q, dq, V, q_next, dq_next) -> float:
        if self.learner is None:
            return 0.0
        t0 = time.perf_counter()
        self.learn_error = None
        try:
            self.learner.update(q, dq, V, q_next, dq_next)
        except (NmpcError, ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
            # a failed update never stops the run: the model keeps its last weights
            self.learn_error = " ".join(f"{type(err).__name__}: {err}".split())[:300]
        self.nmpc.predictor = self.learner.predictor
        return time.perf_counter() - t0


class _LateSync:
    """The ``oracle_late`` controller's sync: the plant's state at each control step, with
    the plant parameters of the step before. A change of the plant (a scenario event) reaches
    its model one control period after it reaches the plant, as it reaches a learner at the
    earliest (the first transition with the change is measured one period later): the
    lowest error any controller that learns from measurements can have."""

    def __init__(self, oracle: Any, plant: Any) -> None:
        self.oracle, self.plant = oracle, plant
        self.known: dict[str, float] = plant.get_params()

    def __call__(self) -> None:
        now = self.plant.get_params()
        self.oracle.sync(self.plant, self.known if now != self.known else None)
        self.known = now


def check_task(wf: Workflow, q0: np.ndarray) -> None:
    """Refuse, before any run, a task that cannot be done: the geometric checks of
    :func:`nmpc.controller.geometry.check_task` (reach, path through an obstacle, start
    posture in collision) and a start posture whose end-effector is off the first waypoint."""
    from nmpc.controller import geometry as geo

    geo.check_task(wf, q0)
    arm = geo.Arm.from_config(wf.plant, wf.controller.link_radius)
    off = float(np.linalg.norm(geo.end_effector(q0, arm) - np.asarray(wf.path.waypoints[0])))
    if off > 0.01:
        raise NmpcError(
            f"the start posture puts the end-effector {off * 1e3:.0f} mm from the first waypoint "
            f"(simulate.q0_deg must reach {list(wf.path.waypoints[0])})"
        )


def start_posture(wf: Workflow) -> np.ndarray:
    """``simulate.q0_deg`` [rad], or the computed start posture of
    :func:`nmpc.controller.geometry.start_posture`."""
    from nmpc.controller import geometry as geo

    if wf.simulate.q0_deg is not None:
        return np.deg2rad(np.asarray(wf.simulate.q0_deg, dtype=float))
    return geo.start_posture(wf)


@dataclass(frozen=True)
class RunSetup:
    """What :func:`preflight` checked and :func:`simulate` runs with: the controller kind,
    the start posture [rad], the arm the controller knows, the reference path, the
    obstacles, and the loaded model and its ``model.json`` (None for a model-free kind)."""

    kind: ControllerKind
    q0: np.ndarray
    arm: Arm
    path: PolylinePath
    obstacles: Spheres
    model: NetParams | None
    model_dir: Path | None
    model_meta: dict[str, Any] | None


def controller_config(
    wf: Workflow, kind: ControllerKind, model_meta: dict[str, Any] | None
) -> ControllerConfig:
    """The NMPC settings of ``kind``: ``[controller]`` with the joint-position bounds (eq. 9)
    that every controller honours. When the workflow does not set them: the box the model
    was trained in (``model.json`` ``joint_box_deg``) for a kind with a model, the
    workflow's joint limits (:meth:`~nmpc.workflows.schema.Workflow.joint_limits_deg`)
    otherwise."""
    cfg = wf.controller
    if cfg.q_min_deg is not None:
        return cfg
    box = (model_meta or {}).get("joint_box_deg") if kind.needs_model else None
    lo, hi = (tuple(box["low"]), tuple(box["high"])) if box else wf.joint_limits_deg()
    return cfg.model_copy(update={"q_min_deg": lo, "q_max_deg": hi})


def _with_posture_plan(
    ctrl: ClosedLoopController, wf: Workflow, q0: np.ndarray, duration_s: float | None
) -> ClosedLoopController:
    """Give ``ctrl``'s NMPC its planned postures when ``controller.posture_weight`` > 0; the
    plan (None: none found, the run goes without the term) is kept as ``ctrl.posture_plan``."""
    if wf.controller.posture_weight > 0.0:
        from nmpc.controller.layout import plan_postures

        ctrl.posture_plan = plan_postures(wf, q0, duration_s)
        if ctrl.posture_plan is not None:
            ctrl.nmpc.posture = ctrl.posture_plan.posture
    return ctrl


def make_controller(
    setup: RunSetup, wf: Workflow, plant: Plant, seed: int, duration_s: float | None = None
) -> tuple[ClosedLoopController, str | None]:
    """Build the controller of ``setup`` for ``wf``; returns it and the model sha256 (or None).
    ``duration_s``: the run's length [s], over which an NMPC's posture plan is made."""
    from nmpc.controller.nmpc import NMPC
    from nmpc.data.artefact import sha256_dir

    kind = setup.kind
    cfg = controller_config(wf, kind, setup.model_meta)
    if kind.name == "jacobian":
        from nmpc.controller.baseline import JacobianController

        return ClosedLoopController(JacobianController(wf, setup.path)), None
    if kind.name == "qpik":
        from nmpc.controller.qpik import QpIkController

        return ClosedLoopController(QpIkController(wf, setup.path, q_posture=setup.q0)), None
    if kind.name in ("oracle", "oracle_late"):
        from nmpc.controller.predictors import OraclePredictor

        oracle = OraclePredictor(
            plant.fmu_path,
            wf.Ts,
            params=wf.plant.fmu_parameters(),
            solver_step=wf.plant.solver_step,
            V_max=wf.controller.V_max,
        )
        nmpc = NMPC(cfg, setup.path, setup.obstacles, oracle, wf.Ts, arm=setup.arm)
        sync = (
            _LateSync(oracle, plant) if kind.name == "oracle_late" else lambda: oracle.sync(plant)
        )
        ctrl = ClosedLoopController(nmpc, plant_sync=sync)
        return _with_posture_plan(ctrl, wf, setup.q0, duration_s), None
    model, model_dir = setup.model, setup.model_dir
    if model is None or model_dir is None:
        raise NmpcError(f"controller {kind.name!r} needs a trained model: pass --model DIR")
    learner = None
    predictor: Predictor
    if kind.learns and wf.online.enabled:
        from nmpc.controller.learner import OnlineLearner

        learner = OnlineLearner(model, wf.online, replay=_replay_data(wf, model_dir), seed=seed)
        predictor = learner.predictor
    else:
        from nmpc.controller.fastpred import FastPredictor

        predictor = FastPredictor(model)
    if kind.name == "dompc":  # do-mpc as a peer (the dompc extra), imported only when asked for
        from nmpc.controller.dompc import DoMpcController

        nmpc = DoMpcController(cfg, setup.path, setup.obstacles, predictor, wf.Ts, arm=setup.arm)
    else:
        nmpc = NMPC(cfg, setup.path, setup.obstacles, predictor, wf.Ts, arm=setup.arm)
    ctrl = ClosedLoopController(nmpc, learner)
    return _with_posture_plan(ctrl, wf, setup.q0, duration_s), sha256_dir(model_dir)


def _replay_data(wf: Workflow, model_dir: Path) -> Transitions | None:
    """The offline transitions the model was trained on, when ``online.replay`` asks for them."""
    if wf.online.replay == 0:
        return None
    from nmpc.controller.numpy_model import read_model_meta
    from nmpc.controller.train import load_transitions

    ds = read_model_meta(model_dir).get("dataset", {}).get("path")
    if not ds or not Path(ds).is_file():
        raise NmpcError(
            f"online.replay = {wf.online.replay} needs the model's training dataset, "
            f"which is not found (model.json names {ds!r})"
        )
    return load_transitions(ds)[0]


def preflight(
    wf: Workflow,
    model_dir: str | Path | None,
    scenario: str,
    controller: str,
    out: str | Path,
    force: bool = False,
) -> RunSetup:
    """Every check that can fail before a run, in one place; returns the run's set-up.

    Unknown scenario or controller, a controller's missing optional extra (``dompc``), a
    missing or incompatible model, an existing
    output without ``force``, an unreachable path, a path through an obstacle, a
    start posture in collision or off the first waypoint, a layout without a
    collision-free inverse-kinematics branch along the path (coarse
    :func:`~nmpc.controller.layout.check_layout`): one :class:`NmpcError` each.
    """
    from nmpc.data.artefact import check_output

    wf.scenario(scenario)
    kind = controller_kind(controller)
    if kind.name == "dompc":  # the optional extra, before anything starts
        from nmpc.controller.dompc import import_do_mpc

        import_do_mpc()
    model, meta = None, None
    mdir = Path(model_dir) if model_dir is not None else None
    if kind.needs_model:
        if mdir is None:
            raise NmpcError(f"controller {controller!r} needs a trained model: pass --model DIR")
        from nmpc.controller.numpy_model import load_params, read_model_meta

        model, _ = load_params(mdir, workflow=wf)  # small nets: loading is the check
        meta = read_model_meta(mdir)
    check_output(out, force, kind="file", inputs=[mdir] if mdir is not None else [])
    from nmpc.data.runlog import check_partial

    check_partial(out, force)
    q0 = start_posture(wf)
    check_task(wf, q0)
    if wf.obstacles:
        from nmpc.controller.layout import require_feasible_for_run

        require_feasible_for_run(wf, q0, wf.scenario(scenario).duration_s)
    return RunSetup(
        kind=kind,
        q0=q0,
        arm=Arm.from_config(
            wf.plant, wf.controller.link_radius
        ),  # the controller knows the kinematics
        path=PolylinePath.from_config(wf.path),
        obstacles=Spheres.from_config(wf.obstacles),
        model=model,
        model_dir=mdir if kind.needs_model else None,
        model_meta=meta,
    )


def simulate(
    wf: Workflow,
    model_dir: str | Path | None,
    scenario: str,
    controller: str,
    out: str | Path,
    *,
    seed: int | None = None,
    force: bool = False,
    quiet: bool = False,
    progress: Callable[[float, float], None] | None = None,
    setup: RunSetup | None = None,
) -> Path:
    """Run ``scenario`` of ``wf`` in closed loop with ``controller``; write the MCAP log ``out``.

    Everything is validated before the first step (unknown scenario/controller,
    model incompatible with the workflow, start posture in collision, unreachable
    path). A solver failure never stops the run: the controller falls back to a
    safe input, which is counted and logged as an event; so does a numerical error
    (arithmetic, value, linear algebra) raised by a controller's step, for which the
    last voltages are held. If anything else
    fails mid-run, the log written so far stays readable (``*.partial.mcap``).
    ``setup``: the result of :func:`preflight` for the same arguments, when the caller
    already ran it (the checks are not repeated).
    ``progress(t, duration)`` is called after every control step; without it a
    bar is drawn on stderr when that is a terminal and ``quiet`` is false.
    """
    from nmpc.controller import geometry as geo
    from nmpc.data.content import content_sha256
    from nmpc.data.runlog import EVENT_SAFETY_MARGIN, RunWriter, StaticScene
    from nmpc.plant_fmu.plant import Plant

    scen = wf.scenario(scenario)
    seed = resolve_seed(wf, seed)
    if setup is None:
        setup = preflight(wf, model_dir, scenario, controller, out, force)

    Ts = wf.Ts
    n_sub = max(1, int(round(Ts * wf.simulate.log_rate_hz)))
    dt_sub = Ts / n_sub
    n_steps = int(math.floor(scen.duration_s / Ts + 1e-9))
    arm, spheres, ref_path = setup.arm, setup.obstacles, setup.path
    base = np.zeros((1, 3))  # link 1 has zero length: base and shoulder coincide
    events = sorted(scen.events, key=lambda e: e.t)

    from threadpoolctl import threadpool_limits

    from nmpc.progress import StageBar

    # the default bar (stderr, only on a terminal and when not quiet); a caller's
    # ``progress`` replaces it
    bar = StageBar(
        "simulate",
        scen.duration_s,
        label=f"{scenario}/{controller}",
        count="{task.completed:.1f}/{task.total:.0f} s simulated",
        quiet=quiet or progress is not None,
    )
    if progress is None:
        progress = lambda t, _total: bar.update(t)  # noqa: E731

    # the loop's linear algebra is on 4-40 element arrays: BLAS threads only add
    # synchronisation (SLSQP ran 10-40x slower with them on a loaded 2-core machine)
    with (
        threadpool_limits(limits=1, user_api="blas"),
        bar,
        Plant(params=wf.plant.fmu_parameters(), solver_step=wf.plant.solver_step) as plant,
    ):
        meas = plant.reset(setup.q0, np.zeros(4))
        ctrl, model_sha = make_controller(setup, wf, plant, seed, scen.duration_s)
        ctrl.reset(meas.q, meas.dq)
        metadata = {
            "workflow": wf.to_json(),
            "workflow_name": wf.name,
            "scenario": scenario,
            "controller": controller,
            "seed": str(seed),
            "fmu_sha256": plant.fmu_sha256,
            "model_sha256": model_sha or "",
            "model_content_sha256": content_sha256(setup.model_dir) if setup.model_dir else "",
            "model_dir": str(model_dir) if model_dir else "",
            "package_version": __version__,
            "Ts": repr(Ts),
        }
        payload = wf.plant.payload_mass
        next_event = 0
        scene = StaticScene(spheres.centers, spheres.radii, ref_path.waypoints, ref_path.closed)
        with RunWriter(
            out, metadata, force=force, scene=scene
        ) as log:  # an exception keeps NAME.partial.mcap
            if setup.kind.nmpc and wf.controller.posture_weight > 0.0:
                plan = ctrl.posture_plan
                log.event(
                    0.0,
                    "posture_plan",
                    {"weight": float(wf.controller.posture_weight), "planned": False}
                    if plan is None
                    else {
                        "weight": float(wf.controller.posture_weight),
                        "planned": True,
                        "min_clearance_m": plan.min_clearance_m,
                        "postures": int(len(plan.t)),
                        "planned_s": float(plan.t[-1]),
                    },
                )

            def _log_plant(m: Any) -> None:
                links = np.vstack([base, geo.link_points(m.q, arm)])
                log.plant_state(m.t, m.q, m.dq, m.ee, payload, links)
                if len(spheres):
                    d_obs = geo.clearances(m.q, spheres, arm).min(axis=0)
                    log.clearance(m.t, float(d_obs.min()), d_obs)
                else:
                    log.clearance(m.t, math.inf, np.zeros(0))

            def _apply_events(t_now: float) -> None:
                # events take effect from the first instant at or after their time
                nonlocal next_event, payload
                while next_event < len(events) and events[next_event].t <= t_now + 1e-9:
                    ev = events[next_event]
                    plant.set_params(dict(ev.set))
                    payload = float(ev.set.get("payload_mass", payload))
                    log.event(t_now, "parameter_change", {"scheduled_t": ev.t, **ev.set})
                    next_event += 1

            _apply_events(meas.t)
            _log_plant(meas)
            tube_on = False
            V_held = np.zeros(4)
            for k in range(n_steps):
                t = k * Ts
                q, dq = meas.q.copy(), meas.dq.copy()
                t_step = time.perf_counter()
                try:
                    res = ctrl.step(t, q, dq)
                except (ArithmeticError, ValueError, np.linalg.LinAlgError) as err:
                    # a controller's numerical failure never ends the run: the last
                    # voltages are held for this period, logged as a fallback
                    why = " ".join(f"controller error: {type(err).__name__}: {err}".split())
                    res = ControlStep(
                        V=V_held.copy(),
                        cost=math.nan,
                        status="fallback",
                        iterations=0,
                        solve_time_s=time.perf_counter() - t_step,
                        solver_status=why[:300],
                        fallback=True,
                    )
                V = np.asarray(res.V, dtype=float)
                V_held = V
                engaged = (
                    res.clearance_margin > 0.0
                    or res.joint_margin_deg > 0.0
                    or res.velocity_margin_deg_s > 0.0
                )
                if engaged != tube_on:
                    tube_on = engaged
                    log.event(
                        t,
                        EVENT_SAFETY_MARGIN,
                        {
                            "engaged": tube_on,
                            "margin_m": float(res.clearance_margin),
                            "joint_margin_deg": float(res.joint_margin_deg),
                            "velocity_margin_deg_s": float(res.velocity_margin_deg_s),
                        },
                    )
                if res.fallback:
                    log.event(
                        t,
                        "solver_fallback",
                        {
                            "status": str(res.status),
                            "solver_status": res.solver_status,
                        },
                    )
                ref = ref_path.reference(t)
                log.reference(
                    t, ref, float(np.linalg.norm(meas.ee - ref)), float(ref_path.distance(meas.ee))
                )
                for i in range(n_sub):
                    meas = plant.step(V, t + (i + 1) * dt_sub - meas.t)
                    _apply_events(meas.t)
                    _log_plant(meas)
                learn_s = ctrl.observe(q, dq, V, meas.q, meas.dq)
                if ctrl.learn_error is not None:
                    log.event(t, "learner_fallback", {"error": ctrl.learn_error})
                log.control(
                    t,
                    V,
                    float(res.cost),
                    str(res.status),
                    int(res.iterations),
                    float(res.solve_time_s),
                    learn_s,
                    float(res.prepare_time_s),
                )
                if res.predicted_q is not None:
                    log.model_error(t + Ts, np.asarray(res.predicted_q), meas.q)
                if progress is not None:
                    progress(t + Ts, scen.duration_s)
                if not np.all(np.isfinite(meas.q)):
                    raise NmpcError(f"plant state became non-finite at t = {meas.t:.3f} s")
            ref = ref_path.reference(meas.t)
            log.reference(
                meas.t, ref, float(np.linalg.norm(meas.ee - ref)), float(ref_path.distance(meas.ee))
            )
    return Path(out)
