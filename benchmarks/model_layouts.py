"""Offline accuracy of the input layouts: {paper, all_voltages} x {predict q, predict q and dq}.

Run: ``python benchmarks/model_layouts.py [--workflow fast] [--episodes 16] [--steps 500]
[--epochs 60] [--data DIR]``. Collects two small datasets with the workflow's plant and
excitation (nominal, and with the 20 kg tip payload on in every episode), trains the four
model variants on each (the workflow's ``[train]``, fewer epochs) and prints, per joint, the
RMSE of q(k+1) (the same as that of the increment) one step ahead and ``Np`` steps ahead
(recursive rollout on the measured inputs), in degrees, on the held-out episodes. The
datasets are cached in ``--data`` (default: a temporary directory). Seeds are fixed, so the
table is reproducible.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from nmpc.controller.model import NeuralModel
from nmpc.controller.train import (
    evaluate,
    fit,
    fit_normalisation,
    load_transitions,
    split_by_episode,
)
from nmpc.data.collect import collect
from nmpc.workflows.schema import builtin_workflow

torch.set_num_threads(1)


def _dataset(wf, payload: float, data: Path, episodes: int, steps: int) -> Path:
    w = wf.model_copy(
        update={
            "plant": wf.plant.model_copy(update={"payload_mass": payload}),
            "collect": wf.collect.model_copy(
                update={"episodes": episodes, "steps_per_episode": steps, "random_payload": False}
            ),
        }
    )
    out = data / f"{wf.name}_payload{payload:g}_{episodes}x{steps}.parquet"
    if not out.exists():
        collect(w, out, seed=0, quiet=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workflow", default="fast")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--data", type=Path, default=None)
    a = ap.parse_args()
    wf = builtin_workflow(a.workflow)
    data = a.data or Path(tempfile.mkdtemp(prefix="nmpc-layouts-"))
    data.mkdir(parents=True, exist_ok=True)
    Np = wf.controller.Np
    print(
        f"workflow {wf.name}, Ts = {wf.Ts} s, {a.episodes} episodes x {a.steps} steps, "
        f"optimizer {wf.train.optimizer}, <= {a.epochs} epochs; RMSE of q(k+1) [deg] "
        f"on held-out episodes, joints 1-4"
    )
    print(f"| data | inputs | predict_velocity | 1-step J1..J4 | {Np}-step J1..J4 | train s |")
    print("|---|---|---|---|---|---|")
    for payload in (0.0, 20.0):
        path = _dataset(wf, payload, data, a.episodes, a.steps)
        tr, _, _ = load_transitions(path)
        m_tr, m_va = split_by_episode(tr, wf.train.val_fraction, wf.seed)
        tr_train, tr_val = tr.select(m_tr), tr.select(m_va)
        tcfg = wf.train.model_copy(update={"max_epochs": a.epochs})
        for inputs in ("paper", "all_voltages"):
            for vel in (False, True):
                mcfg = wf.model.model_copy(update={"inputs": inputs, "predict_velocity": vel})
                torch.manual_seed(0)
                model = NeuralModel(mcfg, wf.Ts, *fit_normalisation(tr_train, mcfg))
                t0 = time.perf_counter()
                fit(model, tr_train, tr_val, tcfg, seed=0)
                dt = time.perf_counter() - t0
                ev = evaluate(model.params(), tr_val, horizon=Np)
                one = np.degrees(ev["one_step_rmse"]["model"])
                many = np.degrees(ev[f"{Np}_step_rmse"]["model"])
                print(
                    f"| {payload:g} kg | {inputs} | {vel} | "
                    f"{' / '.join(f'{v:.3f}' for v in one)} | "
                    f"{' / '.join(f'{v:.2f}' for v in many)} | {dt:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
