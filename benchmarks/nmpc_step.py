"""One NMPC control step (solve) for the paper configuration: dedicated SQP vs
scipy SLSQP on the same problems, with a random-weight MLP predictor
(FastPredictor, paper architecture 9-10-1). Prints median/p99 [ms] and the ratio.

    python benchmarks/nmpc_step.py [--steps 60]
"""

from __future__ import annotations

import argparse

import numpy as np

from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow


def _random_predictor(Ts: float, rng: np.random.Generator) -> FastPredictor:
    p = NetParams(
        weights=(rng.normal(0, 0.5, (4, 10, 9)), rng.normal(0, 0.3, (4, 1, 10))),
        biases=(rng.normal(0, 0.1, (4, 10)), np.zeros((4, 1))),
        x_mean=np.zeros((4, 9)), x_std=np.r_[10.0, [1.0] * 8] * np.ones((4, 9)),
        y_mean=np.zeros((4, 1)), y_std=np.full((4, 1), 0.05), Ts=Ts,
    )
    return FastPredictor(p)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    args = ap.parse_args()
    wf = builtin_workflow("paper")
    rng = np.random.default_rng(0)
    pred = _random_predictor(wf.Ts, rng)
    path = PolylinePath.from_config(wf.path)
    q = np.radians(wf.simulate.q0_deg)
    states = [(k * wf.Ts, q + rng.normal(0, 0.03, 4), rng.normal(0, 0.05, 4)) for k in range(args.steps)]
    out = {}
    for solver in ("sqp", "slsqp"):
        cfg = wf.controller.model_copy(update={"solver": solver})
        ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
        times, costs, its = [], [], []
        for t, qk, dqk in states:
            r = ctrl.step(t, qk, dqk)
            times.append(r.solve_time_s)
            costs.append(r.cost)
            its.append(r.iterations)
        out[solver] = np.array(times), np.array(costs)
        print(f"{solver:6s} median {1e3 * np.median(times):7.2f} ms  p99 {1e3 * np.percentile(times, 99):7.2f} ms  "
              f"mean iterations {np.mean(its):5.1f}  fallbacks {ctrl.fallbacks}")
    ratio = np.median(out["slsqp"][0]) / np.median(out["sqp"][0])
    print(f"median speed-up SQP vs SLSQP: {ratio:.2f}x; median cost SQP/SLSQP: "
          f"{np.median(out['sqp'][1]) / np.median(out['slsqp'][1]):.4f}")


if __name__ == "__main__":
    main()
