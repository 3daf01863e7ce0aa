"""do-mpc as an NMPC peer: ``dompc`` beside ``frozen`` (the same nets, this project's solver),
``neuro``, ``oracle`` and ``jacobian``, closed loop on the FMU plant.

Every run is ``nmpc simulate``'s (:func:`nmpc.controller.closed_loop.simulate`), its metrics
those of ``nmpc report`` (:func:`nmpc.report.metrics.compute_metrics`). The runs of one
(workflow, scenario) follow each other in this process, so the step-time ratio dompc / frozen
printed for each is measured under one load::

    python benchmarks/dompc_peer.py --model paper=DIR --model fast=DIR --out runs/
    for s in 1 2 3 4 5 6; do nmpc layout random --seed $s -w fast -o layouts/layout-$s.toml; done
    python benchmarks/dompc_peer.py --model fast=DIR --workflow fast --layouts layouts/*.toml \\
        -c dompc -c frozen --scenario nominal --out runs/

Prints one row per run (RMS / max tracking error, min clearance, collisions, violations,
fallbacks, median / p99 step time) and the dompc / frozen step-time ratios; with
``--layouts`` the runs are on those layout workflows (``extends`` the workflow) and a
summary per controller follows. ``--reuse`` reads run logs already under ``--out``
instead of running them again (their step times then come from the earlier runs).
Needs the ``dompc`` extra.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from nmpc.controller.closed_loop import simulate
from nmpc.data.runlog import read_run
from nmpc.report.metrics import compute_metrics
from nmpc.workflows.schema import builtin_workflow, load_workflow

CONTROLLERS = ("dompc", "frozen", "neuro", "oracle", "jacobian")
HEAD = (
    f"{'workflow':10s} {'scenario':9s} {'controller':10s} {'RMS [mm]':>9s} {'max [mm]':>9s} "
    f"{'min clr [mm]':>12s} {'coll.':>5s} {'viol.':>5s} {'fallb.':>6s} "
    f"{'step med [ms]':>13s} {'p99 [ms]':>9s} {'wall [s]':>8s}"
)


def _row(wf_name: str, scen: str, ctrl: str, m: dict, wall: float) -> str:
    return (
        f"{wf_name:10s} {scen:9s} {ctrl:10s} {1e3 * m['rms_tracking_error_m']:9.1f} "
        f"{1e3 * m['max_tracking_error_m']:9.1f} {1e3 * m['min_clearance_m']:12.1f} "
        f"{m['collision_count']:5d} {m['violation_count']:5d} {m['fallback_count']:6d} "
        f"{1e3 * m['runtime_median_s']:13.2f} {1e3 * m['runtime_p99_s']:9.2f} {wall:8.1f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--model", action="append", default=[], help="WORKFLOW=DIR: the trained model of each"
    )
    ap.add_argument("--workflow", action="append", help="workflows (default: those of --model)")
    ap.add_argument("-s", "--scenario", action="append", help="default: nominal, payload")
    ap.add_argument(
        "-c", "--controller", action="append", help=f"default: {', '.join(CONTROLLERS)}"
    )
    ap.add_argument("--layouts", nargs="+", type=Path, help="layout workflow files")
    ap.add_argument("--out", type=Path, required=True, help="folder for the run logs")
    ap.add_argument("--reuse", action="store_true", help="read existing run logs, do not rerun")
    ap.add_argument(
        "--dompc-warm-start",
        choices=("shift", "dompc"),
        default="shift",
        help="dompc's warm start: shifted (default) or do-mpc's own (DoMpcController.warm_start)",
    )
    args = ap.parse_args()
    from nmpc.controller.dompc import DoMpcController

    DoMpcController.warm_start = args.dompc_warm_start
    models = dict(m.split("=", 1) for m in args.model)
    names = args.workflow or list(models)
    scenarios = args.scenario or ["nominal", "payload"]
    controllers = args.controller or list(CONTROLLERS)
    args.out.mkdir(parents=True, exist_ok=True)
    print(
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"load {os.getloadavg()[0]:.1f} at start, dompc warm start {args.dompc_warm_start}",
        flush=True,
    )
    print(HEAD, flush=True)
    rows: list[tuple[str, str, str, dict]] = []
    ratios: list[tuple[str, str, float]] = []
    for name in names:
        cases = (
            [(f.stem, load_workflow(f)) for f in args.layouts]
            if args.layouts
            else [(name, builtin_workflow(name))]
        )
        for label, wf in cases:
            for scen in scenarios:
                med: dict[str, float] = {}
                for c in controllers:
                    out = args.out / f"{label}-{scen}-{c}.mcap"
                    t0 = time.perf_counter()
                    if not (args.reuse and out.is_file()):
                        model = models.get(name)
                        simulate(wf, model, scen, c, out, force=True, quiet=True)
                    wall = time.perf_counter() - t0
                    m = compute_metrics(read_run(out))
                    rows.append((label, scen, c, m))
                    med[c] = m["runtime_median_s"]
                    print(_row(label, scen, c, m, wall), flush=True)
                if "dompc" in med and "frozen" in med:
                    ratios.append((label, scen, med["dompc"] / med["frozen"]))
    if ratios:
        print("\nstep time, median dompc / median frozen (same process, back to back):")
        for label, scen, r in ratios:
            print(f"  {label:24s} {scen:9s} {r:7.1f}x")
    if args.layouts:
        print("\nper controller over the layouts:")
        for scen in scenarios:
            for c in controllers:
                ms = [m for _, s, cc, m in rows if cc == c and s == scen]
                rms = [1e3 * m["rms_tracking_error_m"] for m in ms]
                print(
                    f"  {scen:9s} {c:10s} layouts with a collision "
                    f"{sum(m['collision_count'] > 0 for m in ms)}/{len(ms)}, "
                    f"RMS median / worst {np.median(rms):.1f} / {max(rms):.1f} mm, "
                    f"worst min clearance {1e3 * min(m['min_clearance_m'] for m in ms):.1f} mm, "
                    f"violations {sum(m['violation_count'] for m in ms)}, "
                    f"step median {1e3 * np.median([m['runtime_median_s'] for m in ms]):.1f} ms"
                )


if __name__ == "__main__":
    main()
