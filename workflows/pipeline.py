"""``nmpc pipeline``: collect -> train -> simulate (scenario x controller) -> report.

Every artefact is addressed by a content key: the sha256 of the config
sections it depends on and of the keys of its inputs. An artefact whose keyed
file already exists, is recorded in the manifest under that key and still has
the recorded sha256 is up to date and reused; one whose bytes changed since
(cut, edited, damaged) is re-run, and the log says so. A changed config section
re-runs exactly the stages downstream of it. ``manifest.json`` in the output
directory lists every artefact with its key, inputs, file sha256, timing-independent
content hash (:func:`nmpc.data.content.content_sha256`: equal for two runs with the
same seed) and timing, and which stages ran in the last invocation.

One pipeline at a time writes an output directory: a second run on the same
``--out`` is refused at once with a one-line error (the lock is
``.nmpc.lock`` in the directory, an OS file lock released when the process
ends, however it ends). Every path written is checked to lie inside ``--out``.

Layout under ``--out``::

    datasets/<key>.parquet   models/<key>/   runs/<scenario>-<controller>-<key>.mcap
    report/                  manifest.json
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nmpc import NmpcError, __version__
from nmpc.controller.kinds import KINDS, controller_kind
from nmpc.data.artefact import (
    atomic_path,
    check_under,
    output_lock,
    safe_name,
    sha256_dir,
    sha256_file,
)
from nmpc.data.content import content_sha256
from nmpc.workflows.schema import Workflow, resolve_seed, section_hash

__all__ = [
    "STAGES",
    "PipelineResult",
    "CheckResult",
    "run_pipeline",
    "evaluate_checks",
    "artefact_keys",
]

STAGES = ("collect", "train", "simulate", "report")
_KEY_LEN = 16


@dataclass
class CheckResult:
    name: str
    run: str
    value: float | int | None
    limit: float | int
    passed: bool

    def describe(self) -> str:
        op = ">=" if self.name.startswith("min_") else "<="
        val = "n/a" if self.value is None else f"{self.value:.6g}"
        state = "ok" if self.passed else "FAILED"
        return f"{state}: {self.name} [{self.run}] = {val} (limit {op} {self.limit:g})"


@dataclass
class PipelineResult:
    out_dir: Path
    manifest_path: Path
    ran: list[str] = field(default_factory=list)
    reused: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)
    checks: list[CheckResult] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def failed_checks(self) -> list[CheckResult]:
        return [c for c in self.checks if not c.passed]

    def to_dict(self) -> dict[str, Any]:
        return {
            "out_dir": str(self.out_dir),
            "manifest": str(self.manifest_path),
            "ran": self.ran,
            "reused": self.reused,
            "damaged": self.damaged,
            "wall_s": self.wall_s,
            "checks": [c.__dict__ for c in self.checks],
            "passed": not self.failed_checks,
        }


def _key(*parts: Any) -> str:
    return section_hash(*parts)[:_KEY_LEN]


def artefact_keys(wf: Workflow, fmu_sha256: str, seed: int) -> dict[str, str]:
    """Content keys of every artefact of ``wf`` (pure function of config + inputs)."""
    keys: dict[str, str] = {}
    keys["collect"] = _key("collect", wf.Ts, wf.plant, wf.collect, seed, fmu_sha256)
    keys["train"] = _key("train", wf.Ts, wf.model, wf.train, seed, keys["collect"])
    for scen in wf.simulate.scenarios:
        for ctrl in wf.simulate.controllers:
            kind = KINDS[ctrl]
            model_key = keys["train"] if kind.needs_model else None
            online = wf.online if kind.learns else None
            # a controller's own section joins its key (none for the others: their keys stay)
            own = (wf.qpik,) if ctrl == "qpik" else ()
            keys[f"simulate:{scen}:{ctrl}"] = _key(
                "simulate",
                ctrl,
                *own,
                wf.Ts,
                wf.plant,
                wf.controller,
                online,
                wf.path,
                list(wf.obstacles),
                wf.scenarios[scen],
                wf.simulate.log_rate_hz,
                wf.simulate.q0_deg,
                seed,
                fmu_sha256,
                model_key,
            )
    run_keys = [keys[k] for k in sorted(keys) if k.startswith("simulate:")]
    keys["report"] = _key("report", wf.report, wf.simulate.warmup_s, run_keys)
    return keys


def _load_manifest(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}  # an unreadable manifest only costs re-running the stages
    return doc if isinstance(doc, dict) and isinstance(doc.get("artefacts", {}), dict) else {}


def _write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True))


def _metric(metrics: dict[str, Any], *names: str) -> float | None:
    for n in names:
        if n in metrics and metrics[n] is not None:
            return metrics[n]
    return None


# check name -> (metric names to look up, True if the limit is a lower bound)
_CHECKS: dict[str, tuple[tuple[str, ...], bool]] = {
    "max_rms_error_m": (("rms_tracking_error_m",), False),
    "max_error_m": (("max_tracking_error_m",), False),
    "min_clearance_m": (("min_clearance_m",), True),
    "max_collisions": (("collision_count",), False),
    "max_violations": (("violation_count",), False),
    "max_step_time_p99_s": (("runtime_p99_s",), False),
}


def evaluate_checks(wf: Workflow, run_metrics: dict[str, dict[str, Any]]) -> list[CheckResult]:
    """Evaluate ``[checks]`` on every run's metrics (``"scenario/controller" ->
    compute_metrics``): the limits on the runs of ``checks.scenarios`` (all when None), and
    ``min_learning_gain``: per named scenario, the frozen run's RMS tracking error over the
    neuro run's (a missing run fails the check; a gate whose runs the workflow does not
    simulate at all, e.g. inherited by a workflow without the frozen controller, is not
    evaluated)."""
    checks = wf.checks
    gated = None if checks.scenarios is None else set(checks.scenarios)
    results: list[CheckResult] = []
    for name, limit in checks.model_dump(exclude={"scenarios", "min_learning_gain"}).items():
        if limit is None:
            continue
        metric_names, lower = _CHECKS[name]
        for run, metrics in run_metrics.items():
            if gated is not None and run.split("/", 1)[0] not in gated:
                continue
            value = _metric(metrics, *metric_names)
            if value is None:
                passed = False
            else:
                passed = value >= limit if lower else value <= limit
            results.append(CheckResult(name, run, value, limit, bool(passed)))
    sim = wf.simulate
    for scen, gain in checks.min_learning_gain.items():
        if scen not in sim.scenarios or not {"neuro", "frozen"} <= set(sim.controllers):
            continue
        neuro, frozen = run_metrics.get(f"{scen}/neuro"), run_metrics.get(f"{scen}/frozen")
        value = None
        if neuro is not None and frozen is not None:
            a, b = (_metric(m, "rms_tracking_error_m") for m in (frozen, neuro))
            if a is not None and b is not None and b > 0.0:
                value = float(a / b)
        passed = value is not None and value >= gain
        results.append(CheckResult("min_learning_gain", f"{scen}/neuro", value, gain, passed))
    return results


@dataclass
class _Ctx:
    """What deciding "run or reuse" needs: keys, the manifest, the result being built."""

    out: Path
    keys: dict[str, str]
    manifest: dict[str, Any]
    manifest_path: Path
    result: PipelineResult
    force: bool
    only: set[str]
    log: Callable[[str], None]

    def intact(self, name: str, path: Path) -> bool | None:
        """Whether ``path`` still has the sha256 the manifest recorded for ``name``
        (None: nothing recorded under the current key, or no file)."""
        rec = self.manifest.get("artefacts", {}).get(name, {})
        if not path.exists() or rec.get("key") != self.keys[name] or "sha256" not in rec:
            return None
        try:
            digest = sha256_dir(path) if path.is_dir() else sha256_file(path)
        except OSError:
            return False
        return bool(digest == rec["sha256"])

    def run_or_reuse(
        self, name: str, stage: str, path: Path, inputs: list[str], make: Callable[[], Path]
    ) -> Path:
        key = self.keys[name]
        check_under(self.out, path)
        arts = self.manifest.setdefault("artefacts", {})
        state = self.intact(name, path)
        if stage not in self.only:
            if not path.exists():
                raise NmpcError(
                    f"--only skips {stage}, but its artefact {path.name} does not exist yet; run it first"
                )
            if state is False:
                raise NmpcError(
                    f"--only skips {stage}, but its artefact {path.name} changed since it was "
                    "written (sha256 differs from the manifest); run that stage again"
                )
            self.result.reused.append(name)
            return path
        if state is True and not self.force:
            self.result.reused.append(name)
            self.log(f"[dim]up to date[/dim] {name} -> {path}")
            return path
        if state is False:
            self.result.damaged.append(name)
            self.log(
                f"[yellow]damaged[/yellow] {name}: {path} differs from the sha256 in the manifest; re-running"
            )
        self.log(f"[bold]running[/bold] {name}")
        t0 = time.perf_counter()
        arts.pop(name, None)  # nothing is up to date until the stage has finished
        produced = make()
        wall = time.perf_counter() - t0
        check_under(self.out, produced)
        digest = sha256_dir(produced) if produced.is_dir() else sha256_file(produced)
        arts[name] = {
            "stage": stage,
            "key": key,
            "path": str(produced.relative_to(self.out)),
            "sha256": digest,
            "content_sha256": content_sha256(produced),
            "inputs": inputs,
            "wall_s": round(wall, 3),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        self.result.ran.append(name)
        _write_manifest(self.manifest_path, self.manifest)
        return produced


def run_pipeline(
    wf: Workflow,
    out: str | Path,
    *,
    only: Sequence[str] | None = None,
    force: bool = False,
    seed: int | None = None,
    quiet: bool = False,
    log: Callable[[str], None] | None = None,
) -> PipelineResult:
    """Run (or reuse) every stage of ``wf`` under ``out``; evaluate the checks.

    ``only`` restricts the stages that may run; the artefacts of the others
    must exist already. ``force`` re-runs the selected stages even when up to date.
    Raises :class:`NmpcError` when another pipeline holds ``out``.
    """
    t_start = time.perf_counter()
    only_set = set(only) if only else set(STAGES)
    unknown = only_set - set(STAGES)
    if unknown:
        raise NmpcError(
            f"unknown stage(s) {', '.join(sorted(unknown))} (stages: {', '.join(STAGES)})"
        )
    for ctrl in wf.simulate.controllers:
        controller_kind(ctrl)  # the schema checks too; a one-line error either way
        safe_name(ctrl, "controller name")
    for scen in wf.simulate.scenarios:
        safe_name(scen, "scenario name")
    seed = resolve_seed(wf, seed)
    with output_lock(out) as out_dir:
        return _run_locked(wf, out_dir, only_set, force, seed, quiet, log, t_start)


def _run_locked(
    wf: Workflow,
    out_dir: Path,
    only_set: set[str],
    force: bool,
    seed: int,
    quiet: bool,
    log: Callable[[str], None] | None,
    t_start: float,
) -> PipelineResult:
    from nmpc.controller.closed_loop import simulate
    from nmpc.controller.train import train
    from nmpc.data.collect import collect
    from nmpc.data.runlog import read_run
    from nmpc.plant_fmu.build import ensure_fmu
    from nmpc.report import compute_metrics, make_report

    fmu = ensure_fmu()
    fmu_sha = sha256_file(fmu)
    keys = artefact_keys(wf, fmu_sha, seed)
    manifest_path = out_dir / "manifest.json"
    manifest = _load_manifest(manifest_path)
    manifest.update(
        {"workflow": wf.name, "package_version": __version__, "seed": seed, "fmu_sha256": fmu_sha}
    )
    result = PipelineResult(out_dir=out_dir, manifest_path=manifest_path)
    say = log or (lambda _msg: None)
    ctx = _Ctx(out_dir, keys, manifest, manifest_path, result, force, only_set, say)

    ds_path = out_dir / "datasets" / f"{keys['collect']}.parquet"
    ds = ctx.run_or_reuse(
        "collect",
        "collect",
        ds_path,
        [fmu_sha],
        lambda: collect(wf, ds_path, seed=seed, force=True, quiet=quiet),
    )
    model_dir = out_dir / "models" / keys["train"]
    needs_model = any(KINDS[c].needs_model for c in wf.simulate.controllers)
    model: Path | None = None
    if needs_model:
        model = ctx.run_or_reuse(
            "train",
            "train",
            model_dir,
            [keys["collect"]],
            lambda: train(ds, wf, model_dir, seed=seed, force=True, quiet=quiet),
        )
    runs: dict[str, Path] = {}
    for scen in wf.simulate.scenarios:
        for ctrl in wf.simulate.controllers:
            name = f"simulate:{scen}:{ctrl}"
            run_path = out_dir / "runs" / f"{scen}-{ctrl}-{keys[name]}.mcap"
            uses_model = KINDS[ctrl].needs_model
            inputs = [fmu_sha] + ([keys["train"]] if uses_model else [])

            def _sim(scen: str = scen, ctrl: str = ctrl, run_path: Path = run_path) -> Path:
                return simulate(
                    wf,
                    model if KINDS[ctrl].needs_model else None,
                    scen,
                    ctrl,
                    run_path,
                    seed=seed,
                    force=True,
                    quiet=quiet,
                )

            runs[f"{scen}/{ctrl}"] = ctx.run_or_reuse(name, "simulate", run_path, inputs, _sim)
    report_dir = out_dir / "report"
    run_keys = [keys[k] for k in sorted(keys) if k.startswith("simulate:")]
    ctx.run_or_reuse(
        "report",
        "report",
        report_dir,
        run_keys,
        lambda: make_report(list(runs.values()), report_dir, formats=wf.report.formats, force=True),
    )
    run_metrics = {}
    for run_name, path in runs.items():
        run_metrics[run_name] = compute_metrics(read_run(path))
    result.checks = evaluate_checks(wf, run_metrics)
    result.wall_s = time.perf_counter() - t_start
    manifest["last_invocation"] = {
        "ran": result.ran,
        "reused": result.reused,
        "wall_s": round(result.wall_s, 3),
        "checks": [c.__dict__ for c in result.checks],
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    _write_manifest(manifest_path, manifest)
    return result
