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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmpc import NmpcError, __version__
from nmpc.workflows.schema import CONTROLLERS, Workflow

__all__ = ["ClosedLoopController", "make_controller", "simulate", "SimulationInfo"]

_MODEL_FREE = ("oracle", "jacobian")


@dataclass
class SimulationInfo:
    """What the loop measured besides the log: counts and timings."""

    steps: int = 0
    fallbacks: int = 0
    solve_time_s: list[float] = field(default_factory=list)
    learn_time_s: list[float] = field(default_factory=list)


class ClosedLoopController:
    """A controller block of the loop: ``reset()``, ``step(t, q, dq) -> result``,
    ``observe(q, dq, V, q_next, dq_next) -> learn time [s]``.

    ``result`` has ``V`` (4,), ``cost``, ``status``, ``iterations``,
    ``solve_time_s`` and ``predicted_q`` (one-step prediction of q(k+1), or None).
    """

    def __init__(self, nmpc: Any, learner: Any = None, plant_sync: Callable[[], None] | None = None):
        self.nmpc = nmpc
        self.learner = learner
        self._sync = plant_sync

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        self.nmpc.reset()

    def step(self, t: float, q: np.ndarray, dq: np.ndarray) -> Any:
        if self._sync is not None:
            self._sync()
        return self.nmpc.step(t, q, dq)

    def observe(self, q, dq, V, q_next, dq_next) -> float:
        if self.learner is None:
            return 0.0
        t0 = time.perf_counter()
        self.learner.update(q, dq, V, q_next, dq_next)
        self.nmpc.predictor = self.learner.predictor
        return time.perf_counter() - t0


def _check_task(wf: Workflow, q0: np.ndarray) -> None:
    from nmpc.controller import geometry

    geometry.check_task(wf, q0)


def _start_posture(wf: Workflow) -> np.ndarray:
    from nmpc.controller import geometry

    if wf.simulate.q0_deg is not None:
        return np.deg2rad(np.asarray(wf.simulate.q0_deg, dtype=float))
    return geometry.start_posture(wf)


def make_controller(
    kind: str, wf: Workflow, model_dir: Path | None, plant: Any, seed: int
) -> tuple[ClosedLoopController, str | None]:
    """Build the controller ``kind`` for ``wf``; returns it and the model sha256 (or None)."""
    from nmpc.controller.nmpc import NMPC
    from nmpc.controller.path import Path as RefPath

    if kind not in CONTROLLERS:
        raise NmpcError(f"unknown controller {kind!r} (one of {', '.join(CONTROLLERS)})")
    path = RefPath.from_config(wf.path)
    if kind == "jacobian":
        from nmpc.controller.baseline import JacobianController

        return ClosedLoopController(JacobianController(wf, path)), None
    if kind == "oracle":
        from nmpc.controller.predictors import OraclePredictor

        oracle = OraclePredictor(plant.fmu_path, wf.Ts, params=wf.plant.fmu_parameters())
        nmpc = NMPC(wf.controller, path, wf.obstacles, oracle, wf.Ts)
        return ClosedLoopController(nmpc, plant_sync=lambda: oracle.sync(plant)), None
    if model_dir is None:
        raise NmpcError(f"controller {kind!r} needs a trained model: pass --model DIR")
    from nmpc.controller.model import load_model

    model = load_model(model_dir)
    model.check_compatible(wf)
    learner = None
    if kind == "neuro" and wf.online.enabled:
        from nmpc.controller.learner import OnlineLearner

        learner = OnlineLearner(model, wf.online, seed=seed)
        predictor = learner.predictor
    else:
        predictor = model.fast_predictor()
    nmpc = NMPC(wf.controller, path, wf.obstacles, predictor, wf.Ts)
    return ClosedLoopController(nmpc, learner), model.sha256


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
) -> Path:
    """Run ``scenario`` of ``wf`` in closed loop with ``controller``; write the MCAP log ``out``.

    Everything is validated before the first step (unknown scenario/controller,
    model incompatible with the workflow, start posture in collision, unreachable
    path). A solver failure never stops the run: the controller falls back to a
    safe input, which is counted and logged as an event. If anything else
    fails mid-run, the log written so far stays readable (``*.partial.mcap``).
    """
    from nmpc.controller.geometry import ArmGeometry
    from nmpc.controller.path import Path as RefPath
    from nmpc.data.artefact import check_output, sha256_file
    from nmpc.data.runlog import RunWriter
    from nmpc.plant_fmu.plant import Plant

    scen = wf.scenario(scenario)
    if controller not in CONTROLLERS:
        raise NmpcError(f"unknown controller {controller!r} (one of {', '.join(CONTROLLERS)})")
    seed = wf.seed if seed is None else seed
    out = check_output(out, force)
    q0 = _start_posture(wf)
    _check_task(wf, q0)
    rng = np.random.default_rng(seed)  # noqa: F841  (controllers are deterministic; seeded for learners)

    Ts = wf.Ts
    n_sub = max(1, int(round(Ts * wf.simulate.log_rate_hz)))
    dt_sub = Ts / n_sub
    n_steps = int(math.floor(scen.duration_s / Ts + 1e-9))
    geom = ArmGeometry.from_config(wf.plant, wf.controller.link_radius, wf.obstacles)
    ref_path = RefPath.from_config(wf.path)
    events = sorted(scen.events, key=lambda e: e.t)

    with Plant(params=wf.plant.fmu_parameters(), solver_step=wf.plant.solver_step) as plant:
        meas = plant.reset(q0, np.zeros(4))
        ctrl, model_sha = make_controller(controller, wf, Path(model_dir) if model_dir else None, plant, seed)
        ctrl.reset(meas.q, meas.dq)
        metadata = {
            "workflow": wf.to_json(),
            "workflow_name": wf.name,
            "scenario": scenario,
            "controller": controller,
            "seed": str(seed),
            "fmu_sha256": plant.fmu_sha256,
            "model_sha256": model_sha or "",
            "model_dir": str(model_dir) if model_dir else "",
            "package_version": __version__,
            "Ts": repr(Ts),
        }
        info = SimulationInfo()
        payload = wf.plant.payload_mass
        next_event = 0
        writer = RunWriter(out, metadata, force=force)
        try:
            with writer as log:

                def _log_plant(m: Any) -> None:
                    links = geom.link_points(m.q)
                    log.plant_state(m.t, m.q, m.dq, m.ee, payload, links)
                    d_obs = geom.obstacle_distances(m.q)
                    log.clearance(m.t, float(np.min(d_obs)) if d_obs.size else math.inf, d_obs)
                    log.scene(m.t, links)

                _log_plant(meas)
                for k in range(n_steps):
                    t = k * Ts
                    q, dq = meas.q.copy(), meas.dq.copy()
                    res = ctrl.step(t, q, dq)
                    V = np.asarray(res.V, dtype=float)
                    if res.status != "ok":
                        info.fallbacks += 1
                        log.event(t, "solver_fallback", {"status": str(res.status)})
                    ref = ref_path.position(t)
                    log.reference(t, ref, float(np.linalg.norm(meas.ee - ref)), float(ref_path.distance(meas.ee)))
                    for _ in range(n_sub):
                        t_next = meas.t + dt_sub
                        while next_event < len(events) and events[next_event].t <= meas.t + 1e-9:
                            ev = events[next_event]
                            plant.set_params(dict(ev.set))
                            payload = float(ev.set.get("payload_mass", payload))
                            log.event(meas.t, "parameter_change", dict(ev.set))
                            next_event += 1
                        meas = plant.step(V, t_next - meas.t)
                        _log_plant(meas)
                    learn_s = ctrl.observe(q, dq, V, meas.q, meas.dq)
                    log.control(t, V, float(res.cost), str(res.status), int(res.iterations), float(res.solve_time_s), learn_s)
                    if res.predicted_q is not None:
                        log.model_error(t + Ts, np.asarray(res.predicted_q), meas.q)
                    info.steps += 1
                    info.solve_time_s.append(float(res.solve_time_s))
                    info.learn_time_s.append(learn_s)
                    if progress is not None:
                        progress(t + Ts, scen.duration_s)
                    if not np.all(np.isfinite(meas.q)):
                        raise NmpcError(f"plant state became non-finite at t = {meas.t:.3f} s")
                ref = ref_path.position(meas.t)
                log.reference(meas.t, ref, float(np.linalg.norm(meas.ee - ref)), float(ref_path.distance(meas.ee)))
        except BaseException:
            writer.abort()
            raise
    return out
