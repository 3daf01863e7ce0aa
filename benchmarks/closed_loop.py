"""Runtime of one control step (NMPC solve + online update) in the closed loop.

Runs a scenario of a workflow (default: the paper's nominal scenario, neuro
controller) through ``nmpc.controller.closed_loop.simulate`` and prints the
per-step solve, learn and total times from the run log, against the sampling
time Ts (the paper's bound: runtime < Ts in MATLAB).

    python benchmarks/closed_loop.py [--workflow paper] [--model DIR] [--scenario nominal]
                                     [--controller neuro] [--solver sqp|slsqp|rti|rti_prepare]
                                     [--no-kernels]

``--solver rti_prepare`` is ``solver = "rti"`` with ``rti_prepare = true``: its "solve" is
the feedback (the latency), "prepare" the work after the voltages are out.

Without ``--model`` a model is collected and trained first with the workflow's
settings (not timed). The compiled rollout + cost kernels (numba) are loaded, or
compiled on the first run, before the loop; that time is printed separately.
``--no-kernels`` uses the numpy path (sets ``NMPC_NO_NUMBA=1``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _stats(x: np.ndarray) -> str:
    return f"median {np.median(x) * 1e3:8.3f} ms   p99 {np.percentile(x, 99) * 1e3:8.3f} ms   max {x.max() * 1e3:8.3f} ms"


def _load_kernels(wf: object) -> str:
    """Import numba and load (or compile) the kernels once, outside the timed loop."""
    from nmpc.controller import fastpred
    from nmpc.controller.cost import NmpcCost
    from nmpc.controller.geometry import Arm, Spheres

    t0 = time.perf_counter()
    if fastpred._kernels() is None:
        return "off (numpy path)"
    p = fastpred.NetParams(
        weights=(np.zeros((4, 10, 9)), np.zeros((4, 1, 10))),
        biases=(np.zeros((4, 10)), np.zeros((4, 1))),
        x_mean=np.zeros((4, 9)),
        x_std=np.ones((4, 9)),
        y_mean=np.zeros((4, 1)),
        y_std=np.ones((4, 1)),
        Ts=wf.Ts,  # type: ignore[attr-defined]
    )
    cfg = wf.controller  # type: ignore[attr-defined]
    fused = NmpcCost(cfg, Arm(), Spheres.from_config(list(wf.obstacles))).fused(  # type: ignore[attr-defined]
        fastpred.FastPredictor(p), cfg.Nc
    )
    fused(np.zeros(4), np.zeros(4), np.zeros((cfg.Np, 3)), np.zeros(4 * cfg.Nc), True)
    return f"numba, loaded/compiled in {time.perf_counter() - t0:.2f} s (not timed below)"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--workflow", default="paper")
    ap.add_argument("--model", type=Path)
    ap.add_argument("--scenario", default="nominal")
    ap.add_argument("--controller", default="neuro")
    ap.add_argument("--solver", choices=("sqp", "slsqp", "rti", "rti_prepare"))
    ap.add_argument(
        "--no-kernels", action="store_true", help="numpy path instead of the compiled kernels"
    )
    args = ap.parse_args()
    if args.no_kernels:
        os.environ["NMPC_NO_NUMBA"] = "1"

    from nmpc.controller.closed_loop import simulate
    from nmpc.data.runlog import read_run
    from nmpc.workflows import load_workflow, parse_workflow

    wf = load_workflow(args.workflow)
    if args.solver:
        data = wf.to_dict()
        data["controller"]["solver"] = "rti" if args.solver == "rti_prepare" else args.solver
        data["controller"]["rti_prepare"] = args.solver == "rti_prepare"
        wf = parse_workflow(data)
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None and args.controller in ("neuro", "frozen"):
            from nmpc.controller.train import train
            from nmpc.data.collect import collect

            print(f"collecting and training a {wf.name} model (not timed) ...", flush=True)
            ds = collect(wf, Path(tmp) / "ds.parquet", quiet=True)
            model = train(ds, wf, Path(tmp) / "model", quiet=True)
        print(f"kernels: {_load_kernels(wf)}", flush=True)
        t0 = time.perf_counter()
        run = simulate(
            wf, model, args.scenario, args.controller, Path(tmp) / "run.mcap", quiet=True
        )
        wall = time.perf_counter() - t0
        log = read_run(run)
    c = log.control
    total = c.solve_time_s + c.prepare_time_s + c.learn_time_s
    split = wf.controller.solver == "rti" and wf.controller.rti_prepare
    print(
        f"workflow {wf.name}, scenario {args.scenario}, controller {args.controller}, "
        f"solver {wf.controller.solver}{' (split)' if split else ''}, Np {wf.controller.Np}, "
        f"Nc {wf.controller.Nc}, Ts {wf.Ts} s, {c.t.size} control steps"
    )
    print(f"  solve         {_stats(c.solve_time_s)}   iterations mean {np.mean(c.iterations):.1f}")
    if split:
        print(f"  prepare       {_stats(c.prepare_time_s)}")
    print(f"  online update {_stats(c.learn_time_s)}")
    print(f"  whole step    {_stats(total)}")
    print(
        f"  steps under Ts: {np.mean(total < wf.Ts) * 100:.1f} %   (median step / Ts = {np.median(total) / wf.Ts:.2e})"
    )
    sim_time = log.state.t[-1]
    print(
        f"  whole run: {wall:.2f} s wall for {sim_time:.1f} s simulated ({sim_time / wall:.1f}x real time)"
    )


if __name__ == "__main__":
    main()
