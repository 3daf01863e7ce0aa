"""The oracle NMPC's control step (true-plant FMU rollouts, finite-difference Jacobians):
derivatives w.r.t. the held decision vector (``OraclePredictor.rollout_jac_held``, one
perturbation per block of u) against the per-step Jacobian mapped to u (``rollout_jac``).
Both steer the same plant from the same states (fast workflow, Ts = 0.1 s, Np = 10, Nc = 2,
start posture, reference from t = 0); prints the median step time of each, their ratio,
the plant steps per control step, and the largest difference of the first voltages.

    python benchmarks/oracle_step.py [--workflow fast] [--steps 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nmpc.controller.closed_loop import start_posture
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.predictors import OraclePredictor
from nmpc.plant_fmu.build import ensure_fmu
from nmpc.plant_fmu.plant import Plant
from nmpc.workflows.schema import builtin_workflow


class _FullJacobian:
    """The oracle with its held-input Jacobian hidden: the NMPC maps the per-step one."""

    def __init__(self, oracle: OraclePredictor):
        self.Ts = oracle.Ts
        self.rollout = oracle.rollout
        self.rollout_jac = oracle.rollout_jac


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workflow", default="fast")
    ap.add_argument("--steps", type=int, default=8)
    args = ap.parse_args()
    wf = builtin_workflow(args.workflow)
    fmu = ensure_fmu()
    path = PolylinePath.from_config(wf.path)
    params = wf.plant.fmu_parameters()
    plant = Plant(fmu, params=params, solver_step=wf.plant.solver_step)
    q0 = start_posture(wf)
    cfg = wf.controller.model_copy(
        update={"q_min_deg": wf.joint_limits_deg()[0], "q_max_deg": wf.joint_limits_deg()[1]}
    )
    out = {}
    for name in ("held", "full"):
        oracle = OraclePredictor(
            fmu, wf.Ts, params=params, solver_step=wf.plant.solver_step, V_max=cfg.V_max
        )
        pred = oracle if name == "held" else _FullJacobian(oracle)
        ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)  # type: ignore[arg-type]
        m = plant.reset(q0, np.zeros(4))
        times, V0 = [], []
        n0 = oracle.rollouts
        for k in range(args.steps):
            oracle.sync(plant)
            t0 = time.perf_counter()
            r = ctrl.step(k * wf.Ts, m.q, m.dq)
            times.append(time.perf_counter() - t0)
            V0.append(r.V)
            m = plant.step(r.V, wf.Ts)
        out[name] = np.median(times), (oracle.rollouts - n0) / args.steps, np.array(V0)
        oracle.close()
        print(
            f"{name}: median step {1e3 * out[name][0]:8.1f} ms, "
            f"{out[name][1]:6.0f} plant steps per control step"
        )
    plant.close()
    print(
        f"full/held step time: {out['full'][0] / out['held'][0]:.2f}x; "
        f"largest |V difference| over the run: {np.abs(out['full'][2] - out['held'][2]).max():.2e} V"
    )


if __name__ == "__main__":
    main()
