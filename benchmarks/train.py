"""Offline training wall time on 20k samples and the resulting held-out RMSE per joint.

Run: ``python benchmarks/train.py [--optimizer lm|adam|lbfgs]``. Collects 80 x 250 = 20000
samples with ``workflows/paper.toml`` into a temporary directory, trains, prints the
training wall time and the one-step / 5-step RMSE per joint [deg] with the trivial baselines.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from nmpc.controller.model import read_model_meta
from nmpc.controller.train import train
from nmpc.data.collect import collect
from nmpc.workflows.schema import builtin_workflow

torch.set_num_threads(1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--optimizer", default="lm", choices=["lm", "adam", "lbfgs"])
    args = ap.parse_args()
    wf = builtin_workflow("paper")
    wf = wf.model_copy(
        update={
            "collect": wf.collect.model_copy(update={"episodes": 80, "steps_per_episode": 250}),
            "train": wf.train.model_copy(update={"optimizer": args.optimizer}),
        }
    )
    with tempfile.TemporaryDirectory() as tmp:
        ds = collect(wf, Path(tmp) / "d.parquet", quiet=True)
        t0 = time.perf_counter()
        out = train(ds, wf, Path(tmp) / "m", quiet=True)
        wall = time.perf_counter() - t0
        meta = read_model_meta(out)
    h = meta["history"]
    print(
        f"optimizer {args.optimizer}: {meta['dataset']['rows']} samples, train wall time {wall:.1f} s "
        f"(target <= 30 s), {h['epochs']} epochs"
    )
    for key in ("one_step_rmse", "5_step_rmse"):
        for name, v in meta["metrics"][key].items():
            print(f"  {key:14s} {name:8s} [deg] " + " ".join(f"{x:8.3f}" for x in np.degrees(v)))


if __name__ == "__main__":
    main()
