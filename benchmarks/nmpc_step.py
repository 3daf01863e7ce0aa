"""One NMPC control step (solve): dedicated SQP vs scipy SLSQP on the same problems,
with a random-weight MLP predictor (FastPredictor, paper architecture 9-10-1), for
Np in {5, 10} x Nc in {1, 2} (paper workflow otherwise). Prints, per solver, the
median/p99 solve time [ms] and mean iterations, then the SLSQP/SQP time ratios and the
cost agreement (states where SQP's cost is within 1e-6 relative of SLSQP's, lower, higher).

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
    path = PolylinePath.from_config(wf.path)
    q = np.radians(wf.simulate.q0_deg)
    for Np, Nc in [(5, 1), (5, 2), (10, 1), (10, 2)]:
        rng = np.random.default_rng(0)
        pred = _random_predictor(wf.Ts, rng)
        states = [(k * wf.Ts, q + rng.normal(0, 0.03, 4), rng.normal(0, 0.05, 4)) for k in range(args.steps)]
        out = {}
        for solver in ("sqp", "slsqp"):
            cfg = wf.controller.model_copy(update={"solver": solver, "Np": Np, "Nc": Nc})
            ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
            times, costs, its = [], [], []
            for t, qk, dqk in states:
                r = ctrl.step(t, qk, dqk)
                times.append(r.solve_time_s)
                costs.append(r.cost)
                its.append(r.iterations)
            out[solver] = np.array(times), np.array(costs)
            print(f"Np={Np:2d} Nc={Nc} {solver:6s} median {1e3 * np.median(times):7.2f} ms  "
                  f"p99 {1e3 * np.percentile(times, 99):7.2f} ms  mean iterations {np.mean(its):5.1f}  "
                  f"fallbacks {ctrl.fallbacks}")
        (ta, fa), (tb, fb) = out["sqp"], out["slsqp"]
        d = (fa - fb) / (np.abs(fb) + 1e-3)
        print(f"Np={Np:2d} Nc={Nc} SLSQP/SQP time: median {np.median(tb) / np.median(ta):.2f}x, "
              f"p99 {np.percentile(tb, 99) / np.percentile(ta, 99):.2f}x; cost: same {int(np.sum(np.abs(d) <= 1e-6))}, "
              f"SQP lower {int(np.sum(d < -1e-6))}, SQP higher {int(np.sum(d > 1e-6))} of {len(d)}")


if __name__ == "__main__":
    main()
