"""Sweep executors: a 24-job sweep with 1 and 2 local workers (speed-up) and on a local
Ray (overhead per job), and whether the metrics are equal (timings aside).

    python benchmarks/sweep.py [--jobs 24] [--duration 3] [--out /tmp/nmpc-bench-sweep]

Jobs: the smoke workflow's nominal scenario shortened to ``--duration`` s, jacobian
controller (no model to train), the tracking weight varied so that every job is distinct.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from nmpc.workflows.sweep import (
    METRIC_COLUMNS,
    TIMING_METRICS,
    parse_sweep,
    read_results,
    run_sweep,
)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=24)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--out", default="/tmp/nmpc-bench-sweep")
    ap.add_argument("--no-ray", action="store_true")
    a = ap.parse_args()
    sw = parse_sweep(
        {
            "name": "bench",
            "workflow": "smoke",
            "set": {"scenarios.nominal.duration_s": a.duration},
            "axes": {
                "controller": ["jacobian"],
                "controller.Q": [round(0.5 + 0.05 * i, 3) for i in range(a.jobs)],
            },
        }
    )
    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    runs = [("local", 1, False), ("local", 2, False)] + ([] if a.no_ray else [("ray", 2, True)])
    wall, tables = {}, {}
    for name, w, ray in runs:
        key = f"{name}-{w}"
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = run_sweep(sw, out / key, workers=w, use_ray=ray)
        wall[key] = time.perf_counter() - t0
        tables[key] = read_results(out / key).set_index("job_id").sort_index()
        print(
            f"{key}: {res.ran} jobs, {res.failed} failed, {wall[key]:.1f} s "
            f"({wall[key] / res.ran:.2f} s/job), load avg before {load0:.2f}, after {os.getloadavg()[0]:.2f}"
        )
    cols = [c for c in METRIC_COLUMNS if c not in TIMING_METRICS]
    ref = tables["local-1"][cols]
    equal = {k: bool(t[cols].equals(ref)) for k, t in tables.items()}
    doc = {
        "jobs": a.jobs,
        "duration_s": a.duration,
        "cores": os.cpu_count(),
        "wall_s": {k: round(v, 2) for k, v in wall.items()},
        "speedup_2_workers": round(wall["local-1"] / wall["local-2"], 2),
        "metrics_equal_to_local_1": equal,
    }
    if "ray-2" in wall:
        doc["ray_overhead_per_job_s"] = round((wall["ray-2"] - wall["local-2"]) / a.jobs, 3)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
