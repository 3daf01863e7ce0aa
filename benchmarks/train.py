"""Offline training wall time and the resulting held-out RMSE per joint.

Run: ``python benchmarks/train.py [--optimizer lm|adam|lbfgs]``. Collects 80 x 250 = 20000
samples with ``workflows/paper.toml`` into a temporary directory, trains, prints the
training wall time and the one-step / 5-step RMSE per joint [deg] with the trivial baselines.

``--workflow W --dataset D.parquet`` trains on an existing dataset instead (e.g. the
paper workflow's 10k samples from ``nmpc collect paper``). ``--variants`` trains the
same data once per ``lm`` variant, in one process, one after the other: the workflow's
``[train]`` as it is, then with ``lm_float32``, ``lm_geodesic``, both, and both with
``plateau``; it prints each one's wall time and held-out one-step RMSE as ratios to the
first row (one BLAS thread for every row).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nmpc.controller.model import read_model_meta
from nmpc.controller.train import train
from nmpc.data.collect import collect
from nmpc.workflows.schema import Workflow, builtin_workflow, load_workflow

torch.set_num_threads(1)

VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("as configured", {}),
    ("lm_float32", {"lm_float32": True}),
    ("lm_geodesic", {"lm_geodesic": True}),
    ("float32 + geodesic", {"lm_float32": True, "lm_geodesic": True}),
    (
        "float32 + geodesic + plateau 1e-2",
        {"lm_float32": True, "lm_geodesic": True, "plateau": 1e-2},
    ),
]


def _run(wf: Workflow, ds: Path, out: Path) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    m = train(ds, wf, out, quiet=True)
    return time.perf_counter() - t0, read_model_meta(m)


def _print_rmse(meta: dict[str, Any]) -> None:
    for key in ("one_step_rmse", "5_step_rmse"):
        for name, v in meta["metrics"][key].items():
            print(f"  {key:14s} {name:8s} [deg] " + " ".join(f"{x:8.3f}" for x in np.degrees(v)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--optimizer", default="lm", choices=["lm", "adam", "lbfgs"])
    ap.add_argument("--workflow", default=None, help="workflow file or built-in name")
    ap.add_argument("--dataset", type=Path, default=None, help="an existing dataset")
    ap.add_argument("--variants", action="store_true", help="compare the lm variants")
    args = ap.parse_args()
    wf = builtin_workflow("paper")
    if args.workflow:
        wf = load_workflow(args.workflow)
    if args.dataset is None:
        wf = wf.model_copy(
            update={
                "collect": wf.collect.model_copy(update={"episodes": 80, "steps_per_episode": 250})
            }
        )
    wf = wf.model_copy(update={"train": wf.train.model_copy(update={"optimizer": args.optimizer})})
    with tempfile.TemporaryDirectory() as tmp:
        ds = args.dataset if args.dataset else collect(wf, Path(tmp) / "d.parquet", quiet=True)
        if not args.variants:
            wall, meta = _run(wf, Path(ds), Path(tmp) / "m")
            h = meta["history"]
            print(
                f"optimizer {args.optimizer}: {meta['dataset']['rows']} samples, train wall time "
                f"{wall:.1f} s, {h['epochs']} epochs"
            )
            _print_rmse(meta)
            return
        print(f"{wf.name}, {Path(ds).name}; ratios to the first row")
        print(
            f"{'variant':36s} {'wall [s]':>9s} {'ratio':>6s} {'epochs':>6s}  one-step RMSE / first row, per joint"
        )
        base: tuple[float, np.ndarray] | None = None
        for i, (name, upd) in enumerate(VARIANTS):
            w = wf.model_copy(update={"train": wf.train.model_copy(update=upd)})
            wall, meta = _run(w, Path(ds), Path(tmp) / f"m{i}")
            rmse = np.asarray(meta["metrics"]["one_step_rmse"]["model"])
            if base is None:
                base = (wall, rmse)
            rel = " ".join(f"{x:5.3f}" for x in rmse / base[1])
            print(
                f"{name:36s} {wall:9.1f} {wall / base[0]:6.2f} {meta['history']['epochs']:6d}  {rel}"
            )


if __name__ == "__main__":
    main()
