"""Collection throughput and dataset size.

Prints, for the paper workflow's ``[collect]`` settings:

* the raw plant rate (``Plant.step`` with a held voltage, no policy): the
  ceiling, measured in the same run as the baseline;
* ``nmpc collect``'s rate (excitation policy + supervisor look-ahead) in
  samples/s and as a fraction of the raw rate (target: >= 5000 samples/s);
* the same with ``--workers`` processes (episodes in parallel, same rows);
* the size of a dataset of ``--samples`` rows (default 100 000) on disk.

Run: ``python benchmarks/collect.py [--samples 100000] [--workflow paper] [--workers N]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from nmpc.data.collect import collect_transitions
from nmpc.data.dataset import read_dataset, write_dataset
from nmpc.plant_fmu.plant import Plant
from nmpc.workflows.schema import load_workflow, parse_workflow


def _params(wf):
    p = wf.plant.fmu_parameters()
    p.pop("solver_step")
    return p


def _raw_rate(plant: Plant, Ts: float, n: int) -> float:
    plant.reset(np.radians([0.0, 90.0, -90.0, -45.0]))
    V = np.array([0.3, 0.5, -0.2, 0.1])
    t0 = time.perf_counter()
    for _ in range(n):
        plant.step(V, Ts)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workflow", default="paper")
    ap.add_argument("--samples", type=int, default=100_000, help="rows of the size-test dataset")
    ap.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="processes for the parallel figure [default: all cores]",
    )
    args = ap.parse_args()
    wf = load_workflow(args.workflow)
    c = wf.collect
    with Plant(params=_params(wf), solver_step=wf.plant.solver_step) as plant:
        raw = _raw_rate(plant, wf.Ts, 2000)
        tr, info = collect_transitions(wf, plant=plant)
        rate = len(tr) / info["wall_s"]
        print(
            f"workflow {wf.name}: {c.episodes} episodes x {c.steps_per_episode} steps, "
            f"Ts = {wf.Ts} s, solver_step = {wf.plant.solver_step} s"
        )
        print(f"raw plant step rate      : {raw:8.0f} samples/s")
        print(
            f"collect (policy+supervisor): {rate:8.0f} samples/s "
            f"({rate / raw:.2f} of raw; target >= 5000)"
        )
        if args.workers > 1:
            tr_w, info_w = collect_transitions(wf, plant=plant, workers=args.workers)
            rate_w = len(tr_w) / info_w["wall_s"]
            same = np.array_equal(tr_w.V, tr.V)
            print(
                f"collect, {args.workers} workers     : {rate_w:8.0f} samples/s "
                f"({rate_w / rate:.2f} x one worker; identical rows: {same})"
            )
        print(
            f"supervisor: {info['overrides']} overrides, {info['retries']} retries, "
            f"{info['unresolved']} unresolved of {len(tr)} steps"
        )
        # dataset size: the same excitation, more episodes
        episodes = max(1, -(-args.samples // c.steps_per_episode))
        big = parse_workflow(
            {**wf.to_dict(), "collect": {**wf.to_dict()["collect"], "episodes": episodes}}
        )
        t0 = time.perf_counter()
        tr_big, _ = collect_transitions(big, plant=plant)
        t_collect = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "big.parquet"
        t0 = time.perf_counter()
        write_dataset(tr_big, p, workflow_json=big.to_json(), seed=big.seed, fmu_sha256="0" * 64)
        t_write = time.perf_counter() - t0
        t0 = time.perf_counter()
        read_dataset(p)
        t_read = time.perf_counter() - t0
        size = p.stat().st_size
    raw_bytes = len(tr_big) * 24 * 8
    print(
        f"{len(tr_big)}-sample dataset: {size / 1e6:.2f} MB on disk "
        f"({size / len(tr_big):.0f} B/sample, {size / raw_bytes:.2f} of raw float64), "
        f"collected in {t_collect:.1f} s ({len(tr_big) / t_collect:.0f} samples/s), "
        f"written in {t_write:.2f} s, read in {t_read:.2f} s"
    )


if __name__ == "__main__":
    main()
