"""Benchmark: `nmpc report` on the paper's two scenarios together.

Synthesises two 50 s runs (nominal and payload, paper workflow: Ts = 0.5 s, state and
clearance logged at 50 Hz, Foxglove scene included) with ``RunWriter``, then times
reading them and making one comparative report (html + png). Target: <= 15 s.

    python benchmarks/report.py [--formats html,png] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from nmpc.data.runlog import RunWriter, read_run
from nmpc.report import compute_metrics, make_report
from nmpc.workflows.schema import builtin_workflow


def synthesize(
    path: Path, scenario: str, seed: int, duration_s: float = 50.0, rate_hz: float = 50.0
) -> Path:
    """One plausible run: the end effector circles in the path plane, payload at 25 s."""
    wf = builtin_workflow("paper")
    rng = np.random.default_rng(seed)
    meta = {
        "workflow": wf.to_json(),
        "scenario": scenario,
        "controller": "neuro",
        "seed": str(seed),
        "fmu_sha256": "0" * 64,
        "model_sha256": "1" * 64,
    }
    per_ts = int(round(wf.Ts * rate_hz))
    t_ev = 25.0 if scenario == "payload" else None
    with RunWriter(path, meta, force=True) as log:
        for k in range(int(duration_s * rate_hz) + 1):
            t = k / rate_hz
            w = 2 * np.pi / 25.0
            ee = np.array([0.5, 0.3 * np.sin(w * t), 0.3 + 0.2 * np.cos(w * t)])
            q = np.array(
                [np.arctan2(ee[1], ee[0]), 0.6 + 0.2 * np.sin(w * t), -1.0, 0.3 * np.cos(w * t)]
            )
            links = np.array(
                [
                    [0, 0, 0],
                    [0, 0, 0.3],
                    [0.3 * np.cos(q[0]), 0.3 * np.sin(q[0]), 0.65],
                    [0.45, ee[1] * 0.7, 0.55],
                    ee,
                ]
            )
            pm = 20.0 if (t_ev is not None and t >= t_ev) else 0.0
            log.plant_state(t, q, 0.3 * np.cos(w * t) * np.ones(4), ee, pm, links)
            d = 0.08 + 0.05 * np.sin(0.7 * t + np.arange(4))
            log.clearance(t, d.min(), d)
            if k % per_ts == 0:
                if t_ev is not None and abs(t - t_ev) < 1e-9:
                    log.event(t, "parameter_change", {"payload_mass": 20.0})
                log.control(
                    t,
                    12 * np.sin(w * t + np.arange(4)),
                    1 + rng.random(),
                    "ok",
                    4,
                    1e-3 * (1 + rng.random()),
                    3e-4 * rng.random(),
                )
                bump = 0.03 * np.exp(-(t - t_ev) / 2.0) if (t_ev is not None and t >= t_ev) else 0.0
                log.reference(
                    t, ee, 0.01 * (1 + 0.5 * rng.random()) + bump, 0.005 * (1 + rng.random())
                )
                log.model_error(t, q + (1e-3 + bump / 10) * rng.standard_normal(4), q)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formats", default="html,png")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        t0 = time.perf_counter()
        runs = [
            synthesize(root / "nominal.mcap", "nominal", 1),
            synthesize(root / "payload.mcap", "payload", 2),
        ]
        t_write = time.perf_counter() - t0
        size_mb = sum(r.stat().st_size for r in runs) / 1e6
        reads, metrics, totals = [], [], []
        for i in range(args.repeat):
            t0 = time.perf_counter()
            logs = [read_run(r) for r in runs]
            t1 = time.perf_counter()
            for log in logs:
                compute_metrics(log)
            t2 = time.perf_counter()
            make_report(runs, root / f"report{i}", formats=args.formats)
            t3 = time.perf_counter()
            reads.append(t1 - t0)
            metrics.append(t2 - t1)
            totals.append(t3 - t2)  # make_report reads the runs itself: the end-to-end figure
        print(
            f"two 50 s runs at 50 Hz: written in {t_write:.2f} s ({t_write / 2 * 1e3 / 2500:.3f} ms per log-rate sample), "
            f"{size_mb:.2f} MB together"
        )
        print(f"read_run, both runs:        median {statistics.median(reads):.3f} s")
        print(f"compute_metrics, both runs: median {statistics.median(metrics) * 1e3:.2f} ms")
        print(
            f"make_report ({args.formats}), both runs together: median {statistics.median(totals):.2f} s, "
            f"max {max(totals):.2f} s over {args.repeat} (target <= 15 s)"
        )


if __name__ == "__main__":
    main()
