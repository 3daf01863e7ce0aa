"""Excitation data for offline pretraining (``nmpc collect``).

The paper pretrains its per-joint MLPs offline on "data gathered from the
system" and asks only for "a rough familiarity ... with the robot behaviour".
How that data is gathered is ours. The design follows from two facts about
this plant:

* With the SPEC §1 motors, each joint behaves almost like a velocity source:
  the joint-side motor damping (≈ 47.6 N·m·s/rad) dominates, time constants are
  a few ms, and a held voltage ``V`` moves a joint by roughly
  ``(r / KE) · (V - V_hold) · Ts`` ≈ 0.145 rad per volt over ``Ts = 0.5 s``.
  Gravity needs only ≲ 0.5 V to hold without payload.
* The tracking controller moves slowly (one lap of a 2 m rectangle in 25 s),
  so most of what it will ask the model about is *small* voltages near the
  holding voltage, in postures that put the end-effector on the rectangle at
  x = 0.5 m (elbow up, wrist pointing forward-down: q2 ≈ 70-115°,
  q3 ≈ -155..-25°, q4 ≈ -110..10°, q1 within ±31°, since q1 is the azimuth
  of the end-effector). The default safe box (q1 ±60°, q2 -20..130°,
  q3 -160..10°, q4 -140..70°) contains these with room for the redundant
  degree of freedom, and no more: a wider box dilutes the samples
  (``tests/test_collect.py`` checks the coverage against an independent IK).

Design (per episode, ``steps_per_episode`` steps of one held voltage each):

1. **Start posture** uniform in the *inner box* (the safe joint box shrunk by
   ``edge_margin_deg``), at rest.
2. **Joint target** ``q*``: a random walk (std ``target_walk_deg`` per step),
   reflected into the inner box. A proportional pull
   ``target_gain_V_per_rad · (q* - q)`` moves the arm towards it. With the
   default gain (3 V/rad) a step closes ≈ 40 % of the error — a stable,
   non-oscillating discrete loop — and when the arm sits near its target the
   pull settles on the voltage that holds it against gravity: this is where the
   near-hold samples come from. Proportional alone, a heavy payload keeps the
   arm far below its target (20 kg needs ≈ 10 V at the elbow: 0.8 rad of error
   at 12 V/rad), so the loaded arm is seen hanging, never where a task holds
   it up. With ``target_integral_time_s`` = Ti > 0 the pull is PI,
   ``kp (e + (1/Ti) Σ e Ts)`` with ``e = q* - q`` and the sum kept within
   ``±V_max`` (no wind-up): the integral learns the holding voltage, and the
   loaded arm reaches its targets over the whole box.
3. **Pseudo-random steps** on top: per joint a value in [-1, 1], redrawn each
   step except with probability ``hold_probability``, scaled by
   ``step_amplitude_V`` times an *activity level* shared by the four joints.
   The level is held for a geometric number of steps (mean
   ``amplitude_hold_steps``) and redrawn as ``u²`` with ``u ~ U(0, 1)``; it
   scales the target walk too. The square favours calm phases (a third of the
   time below 10 % activity) in which all four joints move slowly on
   near-hold voltages, as under the tracking controller, while keeping large,
   fast moves in the data. (With the default settings about 20 % of the rows
   have every joint slower than 5 deg/s.)
4. **Supervisor**: inside the edge margin, a random step that points out of the
   box is dropped (the pull, whose target is inside, pushes back). Each step is
   then checked by looking ahead on the plant itself (state saved, step taken,
   state restored on a violation): if a joint would leave the safe box or
   exceed ``dq_max_deg_s``, its voltage is replaced by the pull alone, then by
   growing voltages pointing back into the box, until the step is admissible
   (or a last attempt is taken anyway and counted as ``unresolved``). Only the
   step actually taken is recorded, so every row is a true transition.
5. **Payload**: the workflow's ``plant.payload_mass`` in every episode, or with
   ``random_payload`` a mass drawn uniformly in ``[0, payload_max_kg]`` per
   episode (beyond the paper, which pretrains without payload variety); with
   ``vary``, other plant parameters scaled per episode by factors drawn
   log-uniformly in stated ranges, after the payload draw (data across plant
   variations for context models); with ``payload_switches``, the payload is drawn anew
   that many times per episode at random steps while the episode carries on, so the data
   contain the transition of a change itself (the rows after a switch are an episode of
   their own: one plant per episode). The last ``nominal_episodes`` episodes take
   the workflow's plant as configured (no draw): a context model places its
   reference context (``z = 0``, where the controller starts) at those episodes.

Every episode draws from its own generator, spawned from the seed by
``numpy.random.SeedSequence``, so the data depend on the workflow and the seed
only.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc import NmpcError
from nmpc.data.artefact import check_output
from nmpc.data.types import Transitions
from nmpc.workflows.schema import DATASET_ROW_BYTES, CollectConfig, Workflow, resolve_seed

__all__ = ["CollectProgress", "ExcitationPolicy", "Supervisor", "collect", "collect_transitions"]

_MAX_ATTEMPTS = 6  # proposal, pull only, then inward pushes of 1, 2, 4, 8 V on top of the pull


class ExcitationPolicy:
    """Proposes the voltage to hold over the next sampling step.

    Parameters
    ----------
    cfg
        The ``[collect]`` section.
    V_max
        Voltage saturation [V]; proposals are clipped to ``±V_max``.
    rng
        The episode's generator (the only source of randomness).
    """

    def __init__(
        self, cfg: CollectConfig, V_max: float, rng: np.random.Generator, Ts: float = 0.0
    ) -> None:
        if cfg.target_integral_time_s > 0.0 and Ts <= 0.0:
            raise ValueError("a PI pull (target_integral_time_s > 0) needs the sample time Ts")
        self.cfg = cfg
        self.Ts = float(Ts)
        self._integral = np.zeros(4)  # the pull's integral part [V]
        self.V_max = float(V_max)
        self.rng = rng
        margin = np.radians(cfg.edge_margin_deg)
        self.q_low = np.radians(np.asarray(cfg.q_low_deg, dtype=np.float64))
        self.q_high = np.radians(np.asarray(cfg.q_high_deg, dtype=np.float64))
        self.inner_low = self.q_low + margin
        self.inner_high = self.q_high - margin
        self.target = np.zeros(4)
        self._u = np.zeros(4)
        self._level = 0.0

    def start_posture(self) -> np.ndarray:
        """A random start posture, uniform in the inner box [rad]."""
        return self.rng.uniform(self.inner_low, self.inner_high)

    def reset(self, q0: np.ndarray) -> None:
        """Start an episode at posture ``q0`` [rad]: the target starts there."""
        self.target = np.clip(np.asarray(q0, dtype=np.float64), self.inner_low, self.inner_high)
        self._u = self.rng.uniform(-1.0, 1.0, 4)
        self._level = self.rng.uniform() ** 2
        self._integral = np.zeros(4)

    @property
    def level(self) -> float:
        """Current activity level in [0, 1]: scales the random steps and the target walk."""
        return self._level

    def _walk_target(self) -> None:
        step = self.rng.normal(0.0, np.radians(self.cfg.target_walk_deg) * self._level, 4)
        x = self.target + step
        lo, hi = self.inner_low, self.inner_high
        span = hi - lo
        # reflect into [lo, hi] (triangle wave), exact for any overshoot
        y = np.mod(x - lo, 2.0 * span)
        self.target = lo + np.where(y > span, 2.0 * span - y, y)

    def pull(self, q: np.ndarray) -> np.ndarray:
        """The pull towards the current target [V]: proportional, plus the integral part
        (accumulated by :meth:`propose`, once per step) when the pull is PI."""
        return (
            self.cfg.target_gain_V_per_rad * (self.target - np.asarray(q, dtype=np.float64))
            + self._integral
        )

    def _integrate(self, q: np.ndarray) -> None:
        """One step of the PI pull's integral, ``kp Ts / Ti · e``, kept within ``±V_max``."""
        Ti = self.cfg.target_integral_time_s
        if Ti <= 0.0:
            return
        e = self.target - q
        gain = self.cfg.target_gain_V_per_rad * self.Ts / Ti
        self._integral = np.clip(self._integral + gain * e, -self.V_max, self.V_max)

    def propose(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Voltages for the next step [V], given the measured ``q`` [rad], ``dq`` [rad/s].

        Advances the target walk and the step process, so call it once per step.
        """
        del dq  # the proposal depends on position only; dq is kept for the interface
        q = np.asarray(q, dtype=np.float64)
        # draw everything every step so that the stream of draws does not depend on the state
        level_change = self.rng.uniform() < 1.0 / self.cfg.amplitude_hold_steps
        level_new = self.rng.uniform() ** 2
        if level_change:
            self._level = level_new
        self._walk_target()
        self._integrate(q)
        redraw = self.rng.uniform(size=4) >= self.cfg.hold_probability
        fresh = self.rng.uniform(-1.0, 1.0, 4)
        self._u = np.where(redraw, fresh, self._u)
        rand = self.cfg.step_amplitude_V * self._level * self._u
        # inside the edge margin, drop a random step that points out of the box
        outward = ((q < self.inner_low) & (rand < 0.0)) | ((q > self.inner_high) & (rand > 0.0))
        rand = np.where(outward, 0.0, rand)
        return np.clip(self.pull(q) + rand, -self.V_max, self.V_max)


class Supervisor:
    """Admissibility of a step: joints inside the safe box, speeds under the limit.

    Parameters
    ----------
    cfg
        The ``[collect]`` section (box ``q_low_deg``/``q_high_deg``, ``dq_max_deg_s``).
    V_max
        Voltage saturation [V].
    """

    def __init__(self, cfg: CollectConfig, V_max: float) -> None:
        self.q_low = np.radians(np.asarray(cfg.q_low_deg, dtype=np.float64))
        self.q_high = np.radians(np.asarray(cfg.q_high_deg, dtype=np.float64))
        self.dq_max = float(np.radians(cfg.dq_max_deg_s))
        self.V_max = float(V_max)

    def violations(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Per joint: ``-1`` if it must move up (below the box or too fast downwards),
        ``+1`` if it must move down, ``0`` if admissible."""
        q = np.asarray(q, dtype=np.float64)
        dq = np.asarray(dq, dtype=np.float64)
        need_up = (q < self.q_low) | (dq < -self.dq_max)
        need_down = (q > self.q_high) | (dq > self.dq_max)
        return np.where(need_up, -1, np.where(need_down, 1, 0))

    def fallback(
        self,
        attempt: int,
        proposal: np.ndarray,
        pull: np.ndarray,
        current: np.ndarray,
        violation: np.ndarray,
    ) -> np.ndarray:
        """Voltages for retry ``attempt`` (1, 2, ...) after ``current`` gave ``violation``.

        Joints that were admissible keep their voltage; a violating joint gets the
        pull alone (attempt 1), then the pull plus ``2**(attempt - 2)`` V pointing
        back into the box.
        """
        del proposal
        bad = violation != 0
        if attempt == 1:
            fix = pull
        else:
            fix = pull - violation * (2.0 ** (attempt - 2))
        return np.clip(np.where(bad, fix, current), -self.V_max, self.V_max)


@dataclass(frozen=True)
class CollectProgress:
    """Progress of a collection: episodes and samples done, elapsed wall time [s]."""

    episodes_done: int
    episodes_total: int
    samples_done: int
    samples_total: int
    elapsed_s: float

    @property
    def rate(self) -> float:
        """Samples per second of wall time so far."""
        return self.samples_done / self.elapsed_s if self.elapsed_s > 0 else 0.0


def _episode(
    plant: Any, workflow: Workflow, index: int, rng: np.random.Generator, stats: dict[str, int]
) -> Transitions:
    cfg = workflow.collect
    Ts = workflow.Ts
    n = cfg.steps_per_episode
    policy = ExcitationPolicy(cfg, workflow.plant.V_max, rng, Ts)
    sup = Supervisor(cfg, workflow.plant.V_max)
    q0 = policy.start_posture()
    # the last `nominal_episodes` take the workflow's plant, nothing drawn (the others keep
    # the draws they have without them)
    as_built = index >= cfg.episodes - cfg.nominal_episodes
    payload = (
        float(rng.uniform(0.0, cfg.payload_max_kg))
        if cfg.random_payload and not as_built
        else float(workflow.plant.payload_mass)
    )
    params = _plant_params(workflow)
    params["payload_mass"] = payload
    # the factors come from a child of the episode's seed, so the excitation stream (and
    # every dataset without `vary`) is the same as without them
    seq = rng.bit_generator.seed_seq
    vrng = (
        np.random.default_rng(seq.spawn(1)[0])
        if cfg.vary and isinstance(seq, np.random.SeedSequence)
        else rng
    )
    for key, (lo, hi) in () if as_built else cfg.vary.items():
        factor = float(np.exp(vrng.uniform(np.log(lo), np.log(hi))))
        for name in key.split("+"):
            params[name] *= factor
    m = plant.reset(q0, np.zeros(4), params=params)
    policy.reset(m.q)
    q = np.empty((n + 1, 4))
    dq = np.empty((n + 1, 4))
    V = np.empty((n, 4))
    mass = np.full(n, payload)
    segment = np.zeros(n, dtype=np.int64)
    switch_at: dict[int, float] = {}
    n_sw = min(cfg.payload_switches, n - 1) if cfg.random_payload and not as_built else 0
    if n_sw and isinstance(seq, np.random.SeedSequence):
        # from another child of the episode's seed: the excitation stream stays the same
        srng = np.random.default_rng(seq.spawn(1)[0])
        # the j-th switch within ±1/4 of a segment of the j-th equal split: every plant
        # holds for at least half a segment (n / (2 (switches + 1)) steps)
        for j in range(1, n_sw + 1):
            kj = int((j + srng.uniform(-0.25, 0.25)) * n / (n_sw + 1))
            switch_at[min(max(kj, 1), n - 1)] = float(srng.uniform(0.0, cfg.payload_max_kg))
    q[0], dq[0] = m.q, m.dq
    for k in range(n):
        if k in switch_at:  # the payload changes at this sample instant
            payload = switch_at[k]
            plant.set_params({"payload_mass": payload})
        if k:
            mass[k] = payload
            segment[k] = segment[k - 1] + (k in switch_at)
        proposal = policy.propose(q[k], dq[k])
        v = proposal
        state = plant.get_state()
        for attempt in range(_MAX_ATTEMPTS):
            m = plant.step(v, Ts)
            viol = sup.violations(m.q, m.dq)
            if not viol.any():
                break
            if attempt == _MAX_ATTEMPTS - 1:
                stats["unresolved"] += 1
                break
            stats["retries"] += 1
            plant.set_state(state)
            v = sup.fallback(attempt + 1, proposal, policy.pull(q[k]), v, viol)
        if attempt > 0:
            stats["overrides"] += 1
        V[k] = v
        q[k + 1], dq[k + 1] = m.q, m.dq
    steps = np.arange(n, dtype=np.int64)
    # the rows after the j-th switch of this episode: episode E + (switches before it) + j
    episode = np.full(n, index, dtype=np.int64)
    if n_sw:
        first = cfg.episodes + index * cfg.payload_switches - 1
        episode = np.where(segment > 0, first + segment, episode)
    return Transitions(
        episode=episode,
        k=steps,
        t=steps * Ts,
        q=q[:-1],
        dq=dq[:-1],
        V=V,
        q_next=q[1:],
        dq_next=dq[1:],
        payload_mass=mass,
    )


def _plant_params(workflow: Workflow) -> dict[str, float]:
    params = workflow.plant.fmu_parameters()
    params.pop("solver_step", None)  # a fixed parameter, set when the plant is created
    return params


def _resolve_seed(workflow: Workflow, seed: int | None) -> int:
    return resolve_seed(workflow, seed)


_WORKER: dict[str, Any] = {}


def _worker_init(fmu_path: str, workflow_json: str) -> None:
    from nmpc.plant_fmu.plant import Plant
    from nmpc.workflows.schema import parse_workflow

    wf = parse_workflow(json.loads(workflow_json))
    _WORKER["workflow"] = wf
    _WORKER["plant"] = Plant(fmu_path, params=_plant_params(wf), solver_step=wf.plant.solver_step)


def _worker_episode(
    index: int, child: np.random.SeedSequence
) -> tuple[int, Transitions, dict[str, int]]:
    stats = {"overrides": 0, "retries": 0, "unresolved": 0}
    tr = _episode(_WORKER["plant"], _WORKER["workflow"], index, np.random.default_rng(child), stats)
    return index, tr, stats


def collect_transitions(
    workflow: Workflow,
    seed: int | None = None,
    plant: Any | None = None,
    progress: Callable[[CollectProgress], None] | None = None,
    workers: int = 1,
) -> tuple[Transitions, dict[str, Any]]:
    """Run the excitation on the plant and return the rows and collection statistics.

    ``plant`` is a :class:`nmpc.plant_fmu.plant.Plant` (one is created from the
    workflow when omitted and closed afterwards). ``workers`` > 1 runs episodes
    in that many processes, each with its own plant on the same FMU; the rows
    are the same as with one worker (every episode has its own generator).
    Statistics: ``samples``, ``overrides`` (steps whose voltage the supervisor
    replaced), ``retries`` (look-ahead steps undone), ``unresolved`` (steps
    taken although still inadmissible), ``wall_s``, ``samples_per_s``,
    ``workers``, ``fmu_sha256``.
    """
    seed = _resolve_seed(workflow, seed)
    if not isinstance(workers, int) or workers < 1:
        raise NmpcError(f"workers must be a positive integer, got {workers!r}")
    cfg = workflow.collect
    workers = min(workers, cfg.episodes)
    own = plant is None
    if plant is None:
        from nmpc.plant_fmu.plant import Plant

        plant = Plant(params=_plant_params(workflow), solver_step=workflow.plant.solver_step)
    children = np.random.SeedSequence(seed).spawn(cfg.episodes)
    stats = {"overrides": 0, "retries": 0, "unresolved": 0}
    parts: dict[int, Transitions] = {}
    t0 = time.perf_counter()
    total = cfg.episodes * cfg.steps_per_episode

    def done(index: int, tr: Transitions) -> None:
        parts[index] = tr
        if progress is not None:
            progress(
                CollectProgress(
                    len(parts),
                    cfg.episodes,
                    len(parts) * cfg.steps_per_episode,
                    total,
                    time.perf_counter() - t0,
                )
            )

    try:
        fmu_sha = str(plant.fmu_sha256)
        if workers == 1:
            for e, child in enumerate(children):
                done(e, _episode(plant, workflow, e, np.random.default_rng(child), stats))
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(
                workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
                initargs=(str(plant.fmu_path), workflow.to_json()),
            ) as pool:
                futures = [pool.submit(_worker_episode, e, c) for e, c in enumerate(children)]
                for fut in as_completed(futures):
                    e, tr, st = fut.result()
                    for k, v in st.items():
                        stats[k] += v
                    done(e, tr)
    finally:
        if own:
            plant.close()
    wall = time.perf_counter() - t0
    tr = Transitions.concat([parts[e] for e in range(cfg.episodes)])
    info: dict[str, Any] = dict(stats)
    info.update(
        samples=len(tr),
        wall_s=round(wall, 3),
        workers=workers,
        samples_per_s=round(len(tr) / wall, 1) if wall > 0 else None,
        fmu_sha256=fmu_sha,
    )
    return tr, info


def _rich_progress(total_episodes: int) -> tuple[Any, Callable[[CollectProgress], None]]:
    from nmpc.progress import StageBar

    bar = StageBar(
        "collect",
        total_episodes,
        count="{task.completed:.0f}/{task.total:.0f} episodes",
        extra=("{task.fields[samples]} samples", "{task.fields[rate]:.0f} samples/s"),
        fields={"samples": 0, "rate": 0.0},
    )

    def update(p: CollectProgress) -> None:
        bar.update(p.episodes_done, samples=p.samples_done, rate=p.rate)

    return bar, update


_COPIES = 4  # the rows exist as episode arrays, one batch, a frame and an Arrow table


def dataset_estimate(cfg: CollectConfig) -> tuple[int, int]:
    """(rows, bytes of memory) a collection with ``cfg`` needs at its peak."""
    rows = cfg.episodes * cfg.steps_per_episode
    return rows, rows * DATASET_ROW_BYTES * _COPIES


def _available_memory() -> int | None:
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(cfg: CollectConfig, available: int | None = None) -> None:
    """Refuse, before any simulation, a collection whose rows would not fit in memory."""
    rows, need = dataset_estimate(cfg)
    have = _available_memory() if available is None else available
    if have is not None and need > have:
        raise NmpcError(
            f"collect: {rows} rows (collect.episodes x collect.steps_per_episode) need about "
            f"{need / 1e9:.2f} GB of memory, {have / 1e9:.2f} GB are available"
        )


def collect(
    workflow: Workflow,
    out: str | Path,
    seed: int | None = None,
    force: bool = False,
    quiet: bool = False,
    progress: Callable[[CollectProgress], None] | None = None,
    plant: Any | None = None,
    workers: int = 1,
) -> Path:
    """Collect excitation data with the workflow's plant and write one Parquet dataset.

    Parameters
    ----------
    workflow
        The validated workflow (``[plant]``, ``[collect]``, ``Ts``).
    out
        The dataset file to write (``.parquet``).
    seed
        Seed of the excitation; the workflow's ``seed`` when omitted.
    force
        Overwrite an existing ``out``.
    quiet
        No progress bar (there is none anyway when stderr is not a terminal).
    progress
        Called after each episode instead of the default rich bar.
    plant
        A plant to reuse (created from the workflow and closed when omitted).
    workers
        Processes running episodes in parallel (the rows do not depend on it).

    Returns the path written. The output is checked before any simulation, so an
    existing file (without ``force``) or an unwritable directory fails at once;
    the file appears only complete (atomic rename).
    """
    from nmpc.data.dataset import write_dataset

    seed = _resolve_seed(workflow, seed)
    check_output(out, force, kind="file")
    check_memory(workflow.collect)
    bar = None
    if progress is None and not quiet:
        bar, progress = _rich_progress(workflow.collect.episodes)
        bar.__enter__()
    try:
        tr, info = collect_transitions(
            workflow, seed=seed, plant=plant, progress=progress, workers=workers
        )
    finally:
        if bar is not None:
            bar.__exit__(None, None, None)
    fmu_sha = info.pop("fmu_sha256")
    return write_dataset(
        tr,
        out,
        workflow_json=workflow.to_json(),
        seed=seed,
        fmu_sha256=fmu_sha,
        extra={"collect": info},
        force=force,
    )
