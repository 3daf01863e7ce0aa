"""``nmpc sweep``: many closed-loop runs of one base workflow, one Parquet table.

A sweep file (TOML; built-in ones in ``workflows/sweeps/``)::

    name = "robustness"
    workflow = "smoke"            # base: built-in name or a path relative to this file
    seed = 0                      # seed of the random draws and layouts
    [set]                         # applied to every job, by dotted name
    "scenarios.nominal.duration_s" = 4.0
    [axes]                        # cartesian product
    controller = ["neuro", "jacobian"]
    scenario = ["nominal"]
    seed = [0, 1]                 # the run's seed
    "controller.Np" = [5, 10]     # any workflow field by dotted name
    events = [[], [{ t = 2, scale = { Dv = 3 } }], [{ t = 2, set = { payload_mass = 5 } }]]
    [random]                      # n random draws, crossed with the product
    n = 4
    "controller.Q" = { uniform = [0.5, 2.0] }
    "controller.Nc" = { choice = [1, 2] }
    [layouts]                     # n random feasible layouts (nmpc.controller.layout), an axis
    n = 20
    rules = { n_spheres = 4 }

A table value for a section of the workflow (``online = [{ method = "rls" },
{ method = "ekf", process_noise = 1e-5 }]``) sets the fields it names and keeps the
section's others; a table value for a field that is itself a table (``collect.vary``)
replaces it. ``events`` replaces the scenario's events; ``scale`` multiplies the job's plant
parameter, ``set`` gives its value. Each job is one run (:func:`run_job`);
datasets and models are made once per distinct collect/train config, keyed as
the pipeline keys them, and shared by the jobs. Results: ``results.parquet``,
one row per job (:data:`BASE_COLUMNS`, the axes, :data:`METRIC_COLUMNS`),
rewritten atomically after every finished job. Layout under ``--out``::

    sweep.json  results.parquet  datasets/  models/  layouts/  runs/<job_id>.mcap
"""

from __future__ import annotations

import itertools
import json
import math
import os
import sys
import time
import traceback
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tomllib
from pydantic import BaseModel

from nmpc import NmpcError, __version__
from nmpc.controller.kinds import CONTROLLERS, KINDS
from nmpc.data.artefact import atomic_path, ensure_dir, sha256_file
from nmpc.workflows.schema import Workflow, builtin_sweep_names, section_hash

__all__ = [
    "Job",
    "Sweep",
    "SweepResult",
    "load_sweep",
    "parse_sweep",
    "expand_jobs",
    "job_workflow",
    "run_job",
    "run_sweep",
    "read_results",
    "RESULTS",
    "BASE_COLUMNS",
    "METRIC_COLUMNS",
    "TIMING_METRICS",
    "builtin_sweep_names",
]

RESULTS = "results.parquet"
_SPECIAL = ("scenario", "controller", "seed", "events", "layout")

BASE_COLUMNS: dict[str, pa.DataType] = {
    "job_id": pa.string(),
    "job_index": pa.int64(),
    "status": pa.string(),  # "ok" | "failed"
    "error": pa.string(),
    "wall_s": pa.float64(),
    "attempts": pa.int64(),
    "mcap_path": pa.string(),  # relative to the sweep directory
    "mcap_sha256": pa.string(),
    "workflow_sha256": pa.string(),
    "model_key": pa.string(),
}

#: every metric of :func:`nmpc.report.compute_metrics` (``status`` as ``run_status``,
#: lists and the per-event dicts as JSON text)
METRIC_COLUMNS: dict[str, pa.DataType] = {
    "label": pa.string(),
    "run_status": pa.string(),
    "truncated": pa.bool_(),
    "duration_s": pa.float64(),
    "Ts_s": pa.float64(),
    "warmup_s": pa.float64(),
    "control_steps": pa.int64(),
    "rms_tracking_error_m": pa.float64(),
    "max_tracking_error_m": pa.float64(),
    "final_tracking_error_m": pa.float64(),
    "rms_path_deviation_m": pa.float64(),
    "max_path_deviation_m": pa.float64(),
    "final_path_deviation_m": pa.float64(),
    "min_clearance_m": pa.float64(),
    "collision_count": pa.int64(),
    "time_in_collision_s": pa.float64(),
    "clearance_below_min_count": pa.int64(),
    "voltage_violation_count": pa.int64(),
    "velocity_violation_count": pa.int64(),
    "joint_limit_violation_count": pa.int64(),
    "violation_count": pa.int64(),
    "fallback_count": pa.int64(),
    "runtime_median_s": pa.float64(),
    "runtime_p99_s": pa.float64(),
    "runtime_max_s": pa.float64(),
    "runtime_fraction_under_Ts": pa.float64(),
    "solve_time_median_s": pa.float64(),
    "learn_time_median_s": pa.float64(),
    "solve_time_p99_s": pa.float64(),
    "prepare_time_median_s": pa.float64(),
    "nn_rms_error_rad": pa.float64(),
    "nn_rms_error_per_joint_rad": pa.string(),
    "events": pa.string(),
    "recovery_window_s": pa.float64(),
    "settling_floor_m": pa.float64(),
    "event_window_s": pa.float64(),
    "recovery_time_s": pa.float64(),
    "settling_time_s": pa.float64(),
}

#: wall-clock metrics: the only ones that differ between two runs of the same job
TIMING_METRICS = (
    "runtime_median_s",
    "runtime_p99_s",
    "runtime_max_s",
    "runtime_fraction_under_Ts",
    "solve_time_median_s",
    "learn_time_median_s",
    "solve_time_p99_s",
    "prepare_time_median_s",
)


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file."""

    name: str
    workflow: str  # resolved path or built-in name
    seed: int
    set: dict[str, Any]
    axes: dict[str, list[Any]]
    random_n: int
    random: dict[str, dict[str, Any]]
    layouts_n: int
    layout_rules: dict[str, Any]
    source: str
    raw: dict[str, Any]

    @property
    def sha256(self) -> str:
        return section_hash("sweep", self.raw)


@dataclass(frozen=True)
class Job:
    """One run: its axis values and everything :func:`run_job` needs (JSON-able)."""

    index: int
    job_id: str
    axes: dict[str, Any]
    workflow: dict[str, Any]  # resolved, before the layout
    scenario: str
    controller: str
    seed: int
    layout_seed: int | None
    layout_rules: dict[str, Any]
    model_key: str | None
    collect_key: str | None

    def spec(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _err(source: str, msg: str) -> NmpcError:
    return NmpcError(f"{source}: {msg}")


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep TOML file, or a built-in sweep by name (``workflows/sweeps/NAME.toml``)."""
    p = Path(path)
    if not p.is_file() and str(path) in builtin_sweep_names():  # a folder does not shadow it
        f = resources.files("nmpc.workflows").joinpath("sweeps", f"{path}.toml")
        return parse_sweep(tomllib.loads(f.read_text(encoding="utf-8")), None, f"sweeps/{path}")
    if not p.is_file():
        raise NmpcError(f"sweep file not found: {p} (built-in: {', '.join(builtin_sweep_names())})")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise _err(str(p), f"malformed TOML: {err}") from None
    return parse_sweep(data, p.parent, str(p))


def parse_sweep(data: dict[str, Any], here: Path | None = None, source: str = "sweep") -> Sweep:
    """Validate a parsed sweep file (see the module docstring)."""
    known = {"name", "description", "workflow", "seed", "set", "axes", "random", "layouts"}
    for k in data:
        if k not in known:
            raise _err(source, f"{k}: unknown key (known: {', '.join(sorted(known))})")
    wf = data.get("workflow")
    if not isinstance(wf, str):
        raise _err(source, "workflow: required, a built-in workflow name or a path")
    if here is not None and (here / wf).is_file():
        wf = str((here / wf).resolve())
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or seed < 0:
        raise _err(source, "seed: must be an integer >= 0")
    axes = data.get("axes", {})
    if not isinstance(axes, dict):
        raise _err(source, "axes: must be a table")
    for name, vals in axes.items():
        if not isinstance(vals, list) or not vals:
            raise _err(source, f"axes.{name}: must be a non-empty list of values")
        if name == "layout":
            raise _err(source, "axes.layout: use the [layouts] table")
        if name == "controller":
            for c in vals:
                if c not in CONTROLLERS:
                    raise _err(
                        source,
                        f"axes.controller: unknown controller {c!r} (one of {', '.join(CONTROLLERS)})",
                    )
    rnd = dict(data.get("random", {}))
    n = rnd.pop("n", 0)
    if not isinstance(n, int) or n < 0:
        raise _err(source, "random.n: must be an integer >= 0")
    for name, spec in rnd.items():
        ok = isinstance(spec, dict) and len(spec) == 1
        kind = next(iter(spec)) if ok else None
        if kind not in ("uniform", "choice", "integers"):
            raise _err(
                source,
                f"random.{name}: must be {{ uniform = [lo, hi] }}, {{ choice = [...] }} "
                "or { integers = [lo, hi] }",
            )
        vals = spec[kind]
        if not isinstance(vals, list) or (kind != "choice" and len(vals) != 2) or not vals:
            raise _err(source, f"random.{name}.{kind}: bad value list")
        if name in axes:
            raise _err(source, f"random.{name}: also an axis")
    if rnd and n == 0:
        raise _err(source, "random: draws given but n = 0")
    lay = dict(data.get("layouts", {}))
    ln = lay.pop("n", 0)
    rules = lay.pop("rules", {})
    if lay:
        raise _err(source, f"layouts: unknown key(s) {', '.join(lay)} (n, rules)")
    if not isinstance(ln, int) or ln < 0:
        raise _err(source, "layouts.n: must be an integer >= 0")
    from pydantic import ValidationError

    from nmpc.controller.layout import LayoutRules

    try:
        LayoutRules(**rules)
    except (ValidationError, TypeError) as err:
        raise _err(source, f"layouts.rules: {str(err).splitlines()[0]}") from None
    sets = data.get("set", {})
    if not isinstance(sets, dict):
        raise _err(source, "set: must be a table of dotted names")
    raw = {k: v for k, v in data.items() if k != "workflow"} | {"workflow": wf}
    return Sweep(
        name=str(data.get("name", "sweep")),
        workflow=wf,
        seed=seed,
        set=dict(sets),
        axes={k: list(v) for k, v in axes.items()},
        random_n=n,
        random=rnd,
        layouts_n=ln,
        layout_rules=dict(rules),
        source=source,
        raw=raw,
    )


def _set_dotted(data: dict[str, Any], name: str, value: Any, source: str) -> None:
    parts = name.split(".")
    cur = data
    for i, p in enumerate(parts[:-1]):
        nxt = cur.get(p)
        if nxt is None and p not in cur:
            raise _err(source, f"{name}: no field {'.'.join(parts[: i + 1])!r} in the workflow")
        if not isinstance(nxt, dict):
            raise _err(source, f"{name}: {'.'.join(parts[: i + 1])!r} is not a table")
        cur = nxt
    last = parts[-1]
    if isinstance(value, dict) and isinstance(cur.get(last), dict) and _is_section(parts):
        # a table value for a section of the workflow sets the fields it names; the
        # section's other fields keep the workflow's values
        cur[last] = {**cur[last], **value}
    else:
        cur[last] = value


def _is_section(parts: list[str]) -> bool:
    """Whether the dotted path names a table of the workflow schema (a pydantic model:
    ``online``, ``controller``, ``scenarios.payload`` ...) rather than a field whose value
    is itself a table (``collect.vary``), which a table value replaces."""
    t: Any = Workflow
    for p in parts:
        if isinstance(t, type) and issubclass(t, BaseModel):
            f = t.model_fields.get(p)
            if f is None:
                return False
            t = f.annotation
        elif typing.get_origin(t) is dict:
            t = typing.get_args(t)[1]
        else:
            return False
        while typing.get_origin(t) in (typing.Union, types.UnionType):
            t = next(a for a in typing.get_args(t) if a is not type(None))
    return isinstance(t, type) and issubclass(t, BaseModel)


def _events(value: Any, plant: dict[str, float], source: str) -> list[dict[str, Any]]:
    """Axis value -> absolute ``Event`` dicts (``scale`` resolved on the job's plant)."""
    items = value if isinstance(value, list) else [value]
    out = []
    for ev in items:
        if not isinstance(ev, dict) or "t" not in ev or not (set(ev) <= {"t", "set", "scale"}):
            raise _err(
                source, f"events: {ev!r}: need {{ t = ..., set = {{...}} and/or scale = {{...}} }}"
            )
        absolute = dict(ev.get("set", {}))
        for k, f in ev.get("scale", {}).items():
            if k not in plant:
                raise _err(source, f"events: unknown plant parameter {k!r}")
            absolute[k] = float(plant[k]) * float(f)
        out.append({"t": float(ev["t"]), "set": absolute})
    return out


def _draws(sweep: Sweep) -> list[dict[str, Any]]:
    if sweep.random_n == 0:
        return [{}]
    rng = np.random.default_rng([sweep.seed, 12])
    draws = []
    for _ in range(sweep.random_n):
        d = {}
        for name in sorted(sweep.random):
            kind, vals = next(iter(sweep.random[name].items()))
            if kind == "uniform":
                d[name] = float(rng.uniform(vals[0], vals[1]))
            elif kind == "integers":
                d[name] = int(rng.integers(int(vals[0]), int(vals[1]) + 1))
            else:
                d[name] = vals[int(rng.integers(0, len(vals)))]
        draws.append(d)
    return draws


def _layout_seeds(sweep: Sweep) -> list[int | None]:
    if sweep.layouts_n == 0:
        return [None]
    rng = np.random.default_rng([sweep.seed, 18])
    return [int(x) for x in rng.integers(0, 2**31 - 1, sweep.layouts_n)]


def _base_workflow(sweep: Sweep) -> Any:
    from nmpc.workflows.schema import load_workflow

    return load_workflow(sweep.workflow)


def expand_jobs(sweep: Sweep, fmu_sha256: str = "") -> list[Job]:
    """Every job of the sweep: product of the axes x random draws x layouts, in a
    deterministic order; each job's workflow validated (a bad value is an error naming it)."""
    from nmpc.workflows.pipeline import artefact_keys
    from nmpc.workflows.schema import parse_workflow

    base = _base_workflow(sweep)
    base_dict = base.to_dict()
    for name, v in sweep.set.items():
        _set_dotted(base_dict, name, v, f"{sweep.source}: set")
    names = list(sweep.axes)
    jobs: list[Job] = []
    combos = list(itertools.product(*(sweep.axes[n] for n in names))) if names else [()]
    for combo, draw, lseed in itertools.product(combos, _draws(sweep), _layout_seeds(sweep)):
        values = dict(zip(names, combo, strict=True)) | draw
        d = json.loads(json.dumps(base_dict))
        scenario = values.get("scenario", base.simulate.scenarios[0])
        controller = values.get("controller", "neuro")
        seed = int(values.get("seed", base.seed))
        for name, v in values.items():
            if name not in _SPECIAL:
                _set_dotted(d, name, v, f"{sweep.source}: axes")
        if "events" in values:
            if scenario not in d["scenarios"]:
                raise _err(sweep.source, f"scenario {scenario!r} is not in the workflow")
            d["scenarios"][scenario]["events"] = _events(values["events"], d["plant"], sweep.source)
        d["simulate"]["scenarios"] = [scenario]
        d["simulate"]["controllers"] = [controller]
        wf = parse_workflow(d, source=f"{sweep.source} job {len(jobs)}")
        wf.scenario(scenario)
        if controller not in CONTROLLERS:
            raise _err(sweep.source, f"unknown controller {controller!r}")
        keys = artefact_keys(wf, fmu_sha256, seed)
        needs_model = KINDS[controller].needs_model
        axes = dict(values)
        if lseed is not None:
            axes["layout"] = lseed
        wf_dict = wf.to_dict()
        job_id = section_hash(
            "job", wf_dict, scenario, controller, seed, lseed, sweep.layout_rules, fmu_sha256
        )[:16]
        jobs.append(
            Job(
                index=len(jobs),
                job_id=job_id,
                axes=axes,
                workflow=wf_dict,
                scenario=scenario,
                controller=controller,
                seed=seed,
                layout_seed=lseed,
                layout_rules=dict(sweep.layout_rules),
                model_key=keys["train"] if needs_model else None,
                collect_key=keys["collect"] if needs_model else None,
            )
        )
    return jobs


def job_workflow(spec: dict[str, Any], out_dir: Path | None = None) -> Any:
    """The job's final workflow: its resolved workflow plus its random layout (made once
    per layout seed and rules, cached as ``layouts/<key>.json`` under ``out_dir``)."""
    from nmpc.controller.layout import LayoutRules, layout_workflow, random_layout
    from nmpc.workflows.schema import parse_workflow

    wf = parse_workflow(spec["workflow"], source=f"job {spec['job_id']}")
    if spec.get("layout_seed") is None:
        return wf
    rules = LayoutRules(**spec["layout_rules"])
    cache = None if out_dir is None else _layout_cache(spec, Path(out_dir))
    if cache is not None and cache.is_file():
        lay = json.loads(cache.read_text())
        if "error" in lay:  # made once by the driver: no feasible layout for this seed
            raise NmpcError(lay["error"])
    else:
        got = random_layout(int(spec["layout_seed"]), rules, wf)
        lay = {
            "seed": got.seed,
            "rules": rules.model_dump(),
            "waypoints": got.waypoints,
            "closed": got.closed,
            "obstacles": got.obstacles,
            "q0_deg": got.q0_deg,
        }
        if cache is not None:
            ensure_dir(cache.parent)
            with atomic_path(cache, force=True) as tmp:
                tmp.write_text(json.dumps(lay, indent=1))
    return layout_workflow(wf, lay["waypoints"], lay["closed"], lay["obstacles"], lay["q0_deg"])


def _metric_row(metrics: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for k in METRIC_COLUMNS:
        src = "status" if k == "run_status" else k
        v = metrics.get(src)
        if k in ("events", "nn_rms_error_per_joint_rad"):
            v = None if v is None else json.dumps(v, sort_keys=True)
        elif isinstance(v, float) and not math.isfinite(v):
            v = None
        row[k] = v
    return row


def run_job(spec: dict[str, Any], out_dir: str) -> dict[str, Any]:
    """Run one job (a dict from :meth:`Job.spec`) and return its result row; never raises
    for a failing run: the row has ``status = "failed"`` and the error text."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    rel = Path("runs") / f"{spec['job_id']}.mcap"
    row: dict[str, Any] = {
        "job_id": spec["job_id"],
        "job_index": spec["index"],
        "status": "failed",
        "error": None,
        "attempts": 1,
        "mcap_path": None,
        "mcap_sha256": None,
        "workflow_sha256": None,
        "model_key": spec.get("model_key"),
    } | dict.fromkeys(METRIC_COLUMNS)
    try:
        from nmpc.controller.closed_loop import simulate
        from nmpc.data.runlog import read_run
        from nmpc.report import compute_metrics

        wf = job_workflow(spec, out)
        row["workflow_sha256"] = section_hash(wf.to_dict())
        model = None
        if KINDS[spec["controller"]].needs_model:
            model = out / "models" / str(spec["model_key"])
        ensure_dir(out / "runs")
        path = simulate(
            wf,
            model,
            spec["scenario"],
            spec["controller"],
            out / rel,
            seed=spec["seed"],
            force=True,
            quiet=True,
        )
        row["mcap_path"] = str(rel)
        row["mcap_sha256"] = sha256_file(path)
        metrics = compute_metrics(read_run(path))
        row |= _metric_row(metrics)
        bad = [
            k
            for k in ("rms_tracking_error_m", "max_tracking_error_m")
            if metrics.get(k) is not None and not math.isfinite(metrics[k])
        ]
        if bad:
            row["error"] = f"non-finite metric(s): {', '.join(bad)}"
        else:
            row["status"] = "ok"
    except Exception as err:  # a failed job is a row, never the end of the sweep
        msg = " ".join(str(err).split()) or type(err).__name__
        if not isinstance(err, NmpcError):
            tb = traceback.extract_tb(err.__traceback__)
            where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
            msg = f"{type(err).__name__}: {msg}{where}"
        row["error"] = msg
        partial = out / "runs" / f"{spec['job_id']}.partial.mcap"
        if partial.exists():
            row["mcap_path"] = str(partial.relative_to(out))
    row["wall_s"] = time.perf_counter() - t0
    return row


def _worker_init() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def _pool_init(driver_pid: int) -> None:
    """Initializer of the local pools' worker processes: exit when the driver is gone (a
    killed ``nmpc sweep`` must not leave workers that go on writing the runs a resumed
    sweep runs again)."""
    import threading

    def watch() -> None:
        while os.getppid() == driver_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="nmpc-driver-watch", daemon=True).start()


def _run_job_local(spec: dict[str, Any], out_dir: str) -> dict[str, Any]:
    _worker_init()
    return run_job(spec, out_dir)


def _schema(axis_types: dict[str, pa.DataType], meta: dict[str, str]) -> pa.Schema:
    fields = [pa.field(k, t) for k, t in BASE_COLUMNS.items()]
    fields += [pa.field(f"axis.{k}", t) for k, t in axis_types.items()]
    fields += [pa.field(k, t) for k, t in METRIC_COLUMNS.items()]
    return pa.schema(fields, metadata={k.encode(): v.encode() for k, v in meta.items()})


def _axis_types(jobs: list[Job]) -> dict[str, pa.DataType]:
    names: list[str] = []
    for j in jobs:
        names += [n for n in j.axes if n not in names]
    types: dict[str, pa.DataType] = {}
    for n in names:
        vals = [j.axes.get(n) for j in jobs if n in j.axes]
        if all(isinstance(v, bool) for v in vals):
            types[n] = pa.bool_()
        elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            types[n] = pa.int64()
        elif all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            types[n] = pa.float64()
        else:
            types[n] = pa.string()
    return types


def _axis_value(v: Any, t: pa.DataType) -> Any:
    if v is None:
        return None
    if t == pa.string():
        return v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    return float(v) if t == pa.float64() else v


class _Table:
    """The results table: rows by job id, rewritten atomically (temp + rename)."""

    def __init__(self, path: Path, jobs: list[Job], meta: dict[str, str], rows: dict[str, dict]):
        self.path = path
        self.types = _axis_types(jobs)
        self.schema = _schema(self.types, meta)
        self.jobs = {j.job_id: j for j in jobs}
        self.rows = rows

    def add(self, row: dict[str, Any]) -> None:
        job = self.jobs.get(row["job_id"])
        if job is not None:
            for n, t in self.types.items():
                row[f"axis.{n}"] = _axis_value(job.axes.get(n), t)
        self.rows[row["job_id"]] = row
        self.write()

    def write(self) -> None:
        names = self.schema.names
        rows = sorted(self.rows.values(), key=lambda r: (r.get("job_index") or 0, r["job_id"]))
        table = pa.Table.from_pylist([{k: r.get(k) for k in names} for r in rows], self.schema)
        with atomic_path(self.path, force=True) as tmp:
            pq.write_table(table, tmp)


def read_results(sweep_dir: str | Path) -> Any:
    """The results table of a sweep directory as a pandas DataFrame (``.attrs["sweep"]``:
    the sweep's metadata)."""
    p = Path(sweep_dir) / RESULTS if Path(sweep_dir).is_dir() else Path(sweep_dir)
    if not p.is_file():
        raise NmpcError(f"no sweep results table at {p}")
    table = pq.read_table(p)
    df = table.to_pandas()
    meta = table.schema.metadata or {}
    df.attrs["sweep"] = json.loads(meta.get(b"nmpc.sweep", b"{}"))
    return df


@dataclass
class SweepResult:
    out_dir: Path
    results: Path
    jobs: int
    ran: int = 0
    skipped: int = 0
    failed: int = 0
    wall_s: float = 0.0
    executor: str = "local"
    workers: int = 1
    prepared: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "results": str(self.results),
            "jobs": self.jobs,
            "ran": self.ran,
            "skipped": self.skipped,
            "failed": self.failed,
            "wall_s": round(self.wall_s, 3),
            "executor": self.executor,
            "workers": self.workers,
            "prepared": self.prepared,
        }


def _prepare_models(jobs: list[Job], out: Path, fmu_sha: str, log: Callable[[str], None]) -> list:
    """Collect and train once per distinct key (as the pipeline keys them)."""
    from nmpc.controller.train import train
    from nmpc.data.collect import collect
    from nmpc.workflows.schema import parse_workflow

    made = []
    seen: set[str] = set()
    for j in jobs:
        if j.model_key is None or j.model_key in seen:
            continue
        seen.add(j.model_key)
        wf = parse_workflow(j.workflow)
        ds = out / "datasets" / f"{j.collect_key}.parquet"
        if not ds.exists():
            log(f"collect {j.collect_key}")
            collect(wf, ds, seed=j.seed, force=True, quiet=True)
            made.append(f"collect:{j.collect_key}")
        model = out / "models" / str(j.model_key)
        if not model.exists():
            log(f"train {j.model_key}")
            train(ds, wf, model, seed=j.seed, force=True, quiet=True)
            made.append(f"train:{j.model_key}")
    return made


def _make_layout(spec: dict[str, Any], out: str) -> str | None:
    """Make (and cache) one job's layout; the error text when there is none (cached too)."""
    try:
        job_workflow(spec, Path(out))
        return None
    except NmpcError as err:
        rules = spec["layout_rules"]
        key_path = _layout_cache(spec, Path(out))  # job_workflow's key: the refusal is read there
        ensure_dir(key_path.parent)
        with atomic_path(key_path, force=True) as tmp:
            tmp.write_text(
                json.dumps({"seed": spec["layout_seed"], "rules": rules, "error": str(err)})
            )
        return str(err)


def _layout_cache(spec: dict[str, Any], out_dir: Path) -> Path:
    """Where :func:`job_workflow` caches the layout of ``spec``."""
    from nmpc.controller.layout import LayoutRules
    from nmpc.workflows.schema import parse_workflow

    wf = parse_workflow(spec["workflow"], source=f"job {spec['job_id']}")
    rules = LayoutRules(**spec["layout_rules"])
    c = wf.controller
    # what the generator reads (geometry, clearances, speed bound, joint limits, lap time):
    # workflows or axes that differ only in other settings share their layouts
    key = section_hash(
        "layout",
        spec["layout_seed"],
        rules.model_dump(),
        wf.plant,
        [c.link_radius, c.min_clearance, c.dq_max_deg_s],
        wf.joint_limits_deg(),
        wf.path.lap_time_s,
    )
    return out_dir / "layouts" / f"{key[:16]}.json"


def _prepare_layouts(
    jobs: list[Job], out: Path, workers: int, log: Callable[[str], None]
) -> list[str]:
    """Make every distinct random layout once, before the jobs, in parallel (a layout
    search takes minutes; jobs that share a layout then only read it)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    todo: dict[Path, dict[str, Any]] = {}
    for j in jobs:
        spec = j.spec()
        if spec.get("layout_seed") is None:
            continue
        path = _layout_cache(spec, out)
        if not path.is_file():
            todo.setdefault(path, spec)
    if not todo:
        return []
    log(f"layouts: making {len(todo)}")
    specs = list(todo.values())
    if workers <= 1 or len(specs) == 1:
        errs = [_make_layout(s, str(out)) for s in specs]
    else:
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_pool_init,
            initargs=(os.getpid(),),
        ) as pool:
            errs = list(pool.map(_make_layout, specs, [str(out)] * len(specs)))
    for s, e in zip(specs, errs, strict=True):
        if e is not None:
            log(f"layout seed {s['layout_seed']}: {e}")
    return [f"layout:{s['layout_seed']}" for s in specs]


def _local_executor(
    specs: list[dict], out: str, workers: int
) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    pending = list(specs)
    attempts: dict[str, int] = {}
    while pending:
        broken: list[dict] = []
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_pool_init, initargs=(os.getpid(),)
        ) as pool:
            futs = {pool.submit(_run_job_local, s, out): s for s in pending}
            for fut in as_completed(futs):
                spec = futs[fut]
                try:
                    row = fut.result()
                    row["attempts"] = attempts.get(spec["job_id"], 0) + 1
                    yield spec, row
                except BrokenProcessPool:
                    broken.append(spec)
        pending = []
        for spec in broken:  # a worker process died: bounded retry
            n = attempts[spec["job_id"]] = attempts.get(spec["job_id"], 0) + 1
            if n > _MAX_RETRIES:
                yield spec, _lost_row(spec, n, "worker process died")
            else:
                pending.append(spec)


_MAX_RETRIES = 2


def _lost_row(spec: dict[str, Any], attempts: int, why: str) -> dict[str, Any]:
    return {
        "job_id": spec["job_id"],
        "job_index": spec["index"],
        "status": "failed",
        "error": f"{why} ({attempts} attempts)",
        "attempts": attempts,
        "wall_s": None,
    }


def _ray_job(spec: dict[str, Any], out_dir: str) -> dict[str, Any]:
    _worker_init()
    return run_job(spec, out_dir)


def _ray_executor(
    specs: list[dict], out: str, workers: int, address: str | None
) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    try:
        import ray
    except ImportError:
        raise NmpcError("--ray needs the ray package: pip install 'nmpc-arm[ray]'") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address is None:
            kwargs["num_cpus"] = workers
        else:
            kwargs["address"] = address
        try:
            ray.init(**kwargs)
        except (ConnectionError, RuntimeError, ValueError) as err:
            raise NmpcError(f"cannot start or join Ray ({address or 'local'}): {err}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=_MAX_RETRIES)(_ray_job)
        refs = {remote.remote(s, out): s for s in specs}
        waiting = list(refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            spec = refs[done[0]]
            try:
                yield spec, ray.get(done[0])
            except ray.exceptions.RayError as err:  # lost worker after the retries
                yield spec, _lost_row(spec, _MAX_RETRIES + 1, f"Ray: {type(err).__name__}")
    finally:
        if started:
            ray.shutdown()


def run_sweep(
    sweep: Sweep,
    out: str | Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    use_ray: bool = False,
    resume: bool = False,
    force: bool = False,
    retry_failed: bool = False,
    log: Callable[[str], None] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> SweepResult:
    """Run every job of ``sweep`` not yet in ``out/results.parquet``.

    ``resume`` keeps the existing rows and runs only the jobs without one (with
    ``retry_failed``, also the jobs whose row failed); without it an existing table is
    refused unless ``force`` (which starts it anew). ``use_ray`` runs the
    jobs as Ray tasks (``ray_address``: None starts a local Ray, ``"auto"`` or an address joins a
    cluster), else a local process pool of ``workers`` (default: the CPU count).
    ``progress(done, failed, total)`` is called after every finished job.
    """
    from nmpc.plant_fmu.build import ensure_fmu

    t0 = time.perf_counter()
    say = log or (lambda _m: None)
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise NmpcError("--workers must be >= 1")
    out_dir = ensure_dir(out)
    results = out_dir / RESULTS
    if results.exists() and not (resume or force):
        raise NmpcError(
            f"{results} exists; pass --resume to run the missing jobs or --force to start anew"
        )
    fmu_sha = sha256_file(ensure_fmu())
    jobs = expand_jobs(sweep, fmu_sha)
    if not jobs:
        raise NmpcError(f"{sweep.source}: the sweep has no jobs")
    meta = {
        "nmpc.sweep": json.dumps(
            {
                "name": sweep.name,
                "source": sweep.source,
                "sha256": sweep.sha256,
                "config": sweep.raw,
                "fmu_sha256": fmu_sha,
                "package_version": __version__,
                "axes": sorted({n for j in jobs for n in j.axes}),
            },
            sort_keys=True,
            default=str,
        )
    }
    rows: dict[str, dict] = {}
    if resume and results.exists():
        try:
            old = pq.read_table(results).to_pylist()
        except (OSError, pa.ArrowInvalid) as err:
            raise NmpcError(f"cannot read {results} to resume: {err}") from None
        ids = {j.job_id for j in jobs}
        rows = {
            r["job_id"]: r
            for r in old
            if r["job_id"] in ids and not (retry_failed and r.get("status") != "ok")
        }
    table = _Table(results, jobs, meta, rows)
    with atomic_path(out_dir / "sweep.json", force=True) as tmp:
        tmp.write_text(json.dumps(json.loads(meta["nmpc.sweep"]), indent=2, sort_keys=True))
    todo = [j for j in jobs if j.job_id not in rows]
    res = SweepResult(out_dir, results, len(jobs), skipped=len(jobs) - len(todo), workers=workers)
    res.executor = f"ray:{ray_address or 'local'}" if use_ray else "local"
    res.prepared = _prepare_models(todo, out_dir, fmu_sha, say)
    res.prepared += _prepare_layouts(todo, out_dir, 1 if use_ray else workers, say)
    table.write()
    specs = [j.spec() for j in todo]
    failed = sum(1 for r in rows.values() if r.get("status") != "ok")
    done = len(rows)
    if progress:
        progress(done, failed, len(jobs))
    it = (
        _ray_executor(specs, str(out_dir), workers, ray_address)
        if use_ray
        else _local_executor(specs, str(out_dir), workers)
    )
    for _spec, row in it:
        table.add(row)
        res.ran += 1
        done += 1
        if row.get("status") != "ok":
            failed += 1
            res.failed += 1
        if progress:
            progress(done, failed, len(jobs))
    res.wall_s = time.perf_counter() - t0
    return res


#: reference controllers of :func:`summarize`'s ratios: key -> controller kind
RATIO_REFERENCES = {"vs_oracle": "oracle", "vs_oracle_late": "oracle_late"}


def _ratios_to(df: Any, reference: str) -> Any:
    """Per row, its RMS tracking error over that of the ``reference`` controller's job with
    the same value on every other axis (NaN where there is none, or where the row is the
    reference itself)."""
    import pandas as pd

    if "axis.controller" not in df.columns:
        return pd.Series(math.nan, index=df.index)
    others = [c for c in df.columns if c.startswith("axis.") and c != "axis.controller"]
    key = df[others].astype(str).agg("|".join, axis=1) if others else pd.Series("", df.index)
    ok = (df["status"] == "ok") & (df["axis.controller"] == reference)
    ref = df.loc[ok, "rms_tracking_error_m"].groupby(key[ok]).first()
    ratio = df["rms_tracking_error_m"] / key.map(ref).astype(float)
    return ratio.where((df["axis.controller"] != reference) & (df["status"] == "ok"))


def summarize(df: Any) -> list[dict[str, Any]]:
    """Rows grouped by every axis column with more than one value: count, failures and the
    main metrics (median/max RMS error, max error, min clearance, collisions, violations).
    Where the sweep ran the ``oracle`` (or ``oracle_late``, the floor of a learner) beside
    other controllers, ``vs_oracle`` (``vs_oracle_late``): the median over the group's jobs
    of each job's RMS over that of the reference's job with the same other axes (None where
    there is none)."""
    axes = [c for c in df.columns if c.startswith("axis.") and df[c].nunique(dropna=False) > 1]
    ratios = {k: _ratios_to(df, ref) for k, ref in RATIO_REFERENCES.items()}
    groups = df.groupby(axes, dropna=False) if axes else [((), df)]
    out = []
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        ok = g[g["status"] == "ok"]
        out.append(
            {
                **{a.removeprefix("axis."): v for a, v in zip(axes, key, strict=False)},
                "jobs": len(g),
                "failed": int((g["status"] != "ok").sum()),
                "rms_median_m": _num(ok["rms_tracking_error_m"].median()),
                "rms_max_m": _num(ok["rms_tracking_error_m"].max()),
                "max_error_m": _num(ok["max_tracking_error_m"].max()),
                "min_clearance_m": _num(ok["min_clearance_m"].min()),
                "collisions": int(ok["collision_count"].fillna(0).sum()),
                "violations": int(ok["violation_count"].fillna(0).sum()),
                **{k: _num(r.loc[g.index].median()) for k, r in ratios.items()},
            }
        )
    return out


def _num(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def is_tty() -> bool:
    return sys.stderr.isatty()
