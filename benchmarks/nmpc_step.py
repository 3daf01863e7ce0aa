"""One NMPC control step (solve): dedicated SQP, one real-time iteration of it (rti), the
same split into its preparation and feedback phases (rti_prepare) and
scipy SLSQP on the same problems,
with a random-weight MLP predictor (FastPredictor, paper architecture 9-10-1), for
Np in {5, 10} x Nc in {1, 2} (paper workflow otherwise). Prints, per solver, the
median/p99 solve time [ms] and mean iterations, then the SLSQP/SQP time ratios and the
cost agreement (states where SQP's cost is within 1e-6 relative of SLSQP's, lower, higher),
and how much above SLSQP's cost one real-time iteration ends (median, p90, relative).
First, the time of one evaluation (rollout + cost + constraints with all derivatives,
Np=5, Nc=1) on the compiled path and on the numpy path, and the kernels' load time.

rti_prepare rows: for each state the QP is prepared (``NMPC.prepare``) at a predicted
state off the measured one by a typical one-step prediction error (0.1 deg, 1 deg/s
standard deviation, within the relinearisation threshold), then the step runs its
feedback; "median" is the feedback (the latency, measurement to voltages), "prepare" the
preparation, "after" the rest of the step after the voltages (evaluation at the applied
input and the next preparation).

    python benchmarks/nmpc_step.py [--steps 60] [--no-kernels]
"""

from __future__ import annotations

import argparse
import os
import time
import timeit

import numpy as np

from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow


def _random_predictor(Ts: float, rng: np.random.Generator) -> FastPredictor:
    p = NetParams(
        weights=(rng.normal(0, 0.5, (4, 10, 9)), rng.normal(0, 0.3, (4, 1, 10))),
        biases=(rng.normal(0, 0.1, (4, 10)), np.zeros((4, 1))),
        x_mean=np.zeros((4, 9)),
        x_std=np.r_[10.0, [1.0] * 8] * np.ones((4, 9)),
        y_mean=np.zeros((4, 1)),
        y_std=np.full((4, 1), 0.05),
        Ts=Ts,
    )
    return FastPredictor(p)


def _evaluation_times(wf: object, path: PolylinePath, q: np.ndarray) -> None:
    pred = _random_predictor(wf.Ts, np.random.default_rng(0))  # type: ignore[attr-defined]
    t0 = time.perf_counter()
    ctrl = NMPC(wf.controller, path, wf.obstacles, pred, wf.Ts)  # type: ignore[attr-defined]
    load_s = time.perf_counter() - t0
    ref = np.asarray(path.reference(wf.Ts * np.arange(1, ctrl.Np + 1)))  # type: ignore[attr-defined]
    dq, u = np.zeros(4), np.ones(4 * ctrl.Nc)
    fused = ctrl.cost.fused(pred, ctrl.Nc)

    def numpy_path() -> None:
        qp, dqp, dQ, dD = pred.rollout_jac(q, dq, ctrl.expand(u))
        ctrl.cost.evaluate(qp, dqp, ref, ctrl._map_jac(dQ), ctrl._map_jac(dD))

    def best_us(fn, n: int) -> float:
        return min(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6

    if fused is None:
        print(
            f"evaluation (Np={ctrl.Np}, Nc={ctrl.Nc}, with derivatives): numpy {best_us(numpy_path, 300):.1f} us "
            f"(compiled path off)"
        )
        return
    print(
        f"kernels loaded/compiled in {load_s:.2f} s (with the controller; not in the times below)"
    )
    print(
        f"evaluation (Np={ctrl.Np}, Nc={ctrl.Nc}, with derivatives): compiled "
        f"{best_us(lambda: fused(q, dq, ref, u, True), 3000):.1f} us, numpy {best_us(numpy_path, 300):.1f} us; "
        f"without derivatives compiled {best_us(lambda: fused(q, dq, ref, u, False), 3000):.1f} us"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument(
        "--no-kernels", action="store_true", help="numpy path instead of the compiled kernels"
    )
    args = ap.parse_args()
    if args.no_kernels:
        os.environ["NMPC_NO_NUMBA"] = "1"
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    q = np.radians(wf.simulate.q0_deg)
    _evaluation_times(wf, path, q)
    for Np, Nc in [(5, 1), (5, 2), (10, 1), (10, 2)]:
        rng = np.random.default_rng(0)
        pred = _random_predictor(wf.Ts, rng)
        states = [
            (k * wf.Ts, q + rng.normal(0, 0.03, 4), rng.normal(0, 0.05, 4))
            for k in range(args.steps)
        ]
        out = {}
        noise = [
            (
                np.clip(rng.normal(0, np.radians(0.1), 4), -np.radians(0.25), np.radians(0.25)),
                rng.normal(0, np.radians(1.0), 4),
            )
            for _ in states
        ]
        for solver in ("sqp", "slsqp", "rti", "rti_prepare"):
            split = solver == "rti_prepare"
            upd = {"solver": "rti", "rti_prepare": True} if split else {"solver": solver}
            cfg = wf.controller.model_copy(update={**upd, "Np": Np, "Nc": Nc})
            ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
            times, costs, its, prep, after = [], [], [], [], []
            for (t, qk, dqk), (nq, ndq) in zip(states, noise, strict=True):
                if split:
                    t0 = time.perf_counter()
                    ctrl.prepare(t, qk + nq, dqk + ndq)
                    prep.append(time.perf_counter() - t0)
                r = ctrl.step(t, qk, dqk)
                times.append(r.solve_time_s)
                after.append(r.prepare_time_s)
                costs.append(r.cost)
                its.append(r.iterations)
            out[solver] = np.array(times), np.array(costs)
            extra = (
                f"  prepare {1e3 * np.median(prep):5.3f} ms  after {1e3 * np.median(after):5.3f} ms"
                f"  relinearised {ctrl.relinearisations}"
                if split
                else ""
            )
            print(
                f"Np={Np:2d} Nc={Nc} {solver:11s} median {1e3 * np.median(times):7.3f} ms  "
                f"p99 {1e3 * np.percentile(times, 99):7.3f} ms  mean iterations {np.mean(its):5.1f}  "
                f"fallbacks {ctrl.fallbacks}{extra}"
            )
        (ta, fa), (tb, fb) = out["sqp"], out["slsqp"]
        d = (fa - fb) / (np.abs(fb) + 1e-3)
        print(
            f"Np={Np:2d} Nc={Nc} SLSQP/SQP time: median {np.median(tb) / np.median(ta):.2f}x, "
            f"p99 {np.percentile(tb, 99) / np.percentile(ta, 99):.2f}x; cost: same {int(np.sum(np.abs(d) <= 1e-6))}, "
            f"SQP lower {int(np.sum(d < -1e-6))}, SQP higher {int(np.sum(d > 1e-6))} of {len(d)}"
        )
        for name in ("rti", "rti_prepare"):
            tr, fr = out[name]
            dr = (fr - fb) / (np.abs(fb) + 1e-3)
            print(
                f"Np={Np:2d} Nc={Nc} SLSQP/{name} time: median {np.median(tb) / np.median(tr):.2f}x, "
                f"p99 {np.percentile(tb, 99) / np.percentile(tr, 99):.2f}x; its cost above SLSQP's: "
                f"median {np.median(dr):.2e}, p90 {np.percentile(dr, 90):.2e}"
            )


if __name__ == "__main__":
    main()
