"""Random feasible layouts x qpik / jacobian: collisions, tracking, clearance, step time.

Each layout is a workflow written by ``nmpc layout random`` (a random rectangle path and four
spheres on the links of the natural posture, kept only when a collision-free inverse-kinematics
branch exists). Make them first, then run every controller on each in one process (the
pre-run feasibility check is paid once per layout)::

    for s in 1 2 3 4 5 6; do nmpc layout random --seed $s -w fast -o layouts/layout-$s.toml; done
    python benchmarks/qpik_layouts.py layouts/layout-*.toml --out runs/ [-c qpik -c jacobian]

Prints one row per layout and controller (the nominal scenario, metrics of
``nmpc.report.metrics``) and a summary per controller; the run logs stay under ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from nmpc.controller.closed_loop import simulate
from nmpc.data.runlog import read_run
from nmpc.report.metrics import compute_metrics
from nmpc.workflows.schema import load_workflow


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("layouts", nargs="+", type=Path, help="layout workflow files")
    ap.add_argument("--out", type=Path, required=True, help="folder for the run logs")
    ap.add_argument("-c", "--controller", action="append", help="controllers (default both)")
    ap.add_argument("-s", "--scenario", default="nominal")
    args = ap.parse_args()
    controllers = args.controller or ["qpik", "jacobian"]
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    print(
        f"{'layout':24s} {'controller':10s} {'RMS [mm]':>9s} {'max [mm]':>9s} "
        f"{'min clear [mm]':>14s} {'collisions':>10s} {'violations':>10s} {'fallbacks':>9s} "
        f"{'step med [ms]':>13s}",
        flush=True,
    )
    for f in args.layouts:
        wf = load_workflow(f)
        for c in controllers:
            out = args.out / f"{f.stem}-{args.scenario}-{c}.mcap"
            simulate(wf, None, args.scenario, c, out, force=True, quiet=True)
            m = compute_metrics(read_run(out))
            rows.append((f.stem, c, m))
            print(
                f"{f.stem:24s} {c:10s} {1e3 * m['rms_tracking_error_m']:9.1f} "
                f"{1e3 * m['max_tracking_error_m']:9.1f} {1e3 * m['min_clearance_m']:14.1f} "
                f"{m['collision_count']:10d} {m['violation_count']:10d} "
                f"{m['fallback_count']:9d} {1e3 * m['runtime_median_s']:13.2f}",
                flush=True,
            )
    print("\nper controller over the layouts:")
    for c in controllers:
        ms = [m for _, cc, m in rows if cc == c]
        hit = sum(1 for m in ms if m["collision_count"] > 0)
        print(
            f"  {c:10s} runs with a collision {hit}/{len(ms)}, "
            f"worst min clearance {1e3 * min(m['min_clearance_m'] for m in ms):.1f} mm, "
            f"median RMS {1e3 * float(np.median([m['rms_tracking_error_m'] for m in ms])):.1f} mm"
        )


if __name__ == "__main__":
    main()
