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

``--gram`` times one Gauss-Newton system of the workflow's nets on the dataset's training
rows (at the initial weights; a context model with its training episodes' contexts):
:func:`nmpc.controller.gauss_newton.gn_system` against the formed Jacobian and its
products (the same sums), interleaved, one BLAS thread; prints the median of each, their
ratio and the largest relative difference.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from nmpc.controller.fastpred import NetParams
from nmpc.controller.gauss_newton import GNSystem, _explicit, gn_system
from nmpc.controller.model import NeuralModel, read_model_meta
from nmpc.controller.train import (
    _augmented_init,
    _data,
    _episode_index,
    _with_z,
    fit_normalisation,
    load_transitions,
    split_by_episode,
    train,
)
from nmpc.data.collect import collect
from nmpc.workflows.schema import Workflow, builtin_workflow, load_workflow

torch.set_num_threads(1)

VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("as configured", {}),
    ("trainlm", {"lm_damping": "trainlm", "lm_float32": False, "plateau": 0.0}),
    ("delayed", {"lm_damping": "delayed", "lm_float32": False, "plateau": 0.0}),
    ("lm_float32", {"lm_damping": "trainlm", "lm_float32": True, "plateau": 0.0}),
    ("delayed + float32", {"lm_damping": "delayed", "lm_float32": True, "plateau": 0.0}),
    (
        "delayed + float32 + plateau 1e-2",
        {"lm_damping": "delayed", "lm_float32": True, "plateau": 1e-2},
    ),
    ("lm_float32 + plateau 1e-2", {"lm_damping": "trainlm", "lm_float32": True, "plateau": 1e-2}),
    ("lm_geodesic", {"lm_damping": "trainlm", "lm_geodesic": True, "plateau": 0.0}),
]


def _run(wf: Workflow, ds: Path, out: Path) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    m = train(ds, wf, out, quiet=True)
    return time.perf_counter() - t0, read_model_meta(m)


def _print_rmse(meta: dict[str, Any]) -> None:
    for key in ("one_step_rmse", "5_step_rmse"):
        for name, v in meta["metrics"][key].items():
            print(f"  {key:14s} {name:8s} [deg] " + " ".join(f"{x:8.3f}" for x in np.degrees(v)))


def _gram(wf: Workflow, ds: Path, repeats: int = 7) -> None:
    tr, _, _ = load_transitions(ds)
    m_train, _ = split_by_episode(tr, wf.train.val_fraction, wf.seed)
    tr_train = tr.select(m_train)
    torch.manual_seed(wf.seed)
    p: NetParams = NeuralModel(wf.model, wf.Ts, *fit_normalisation(tr_train, wf.model)).params()
    d = _data(p, tr_train)
    x, args = d.x, {}
    if wf.model.context:
        k, rng = wf.model.context, np.random.default_rng(wf.seed)
        eps, inv = _episode_index(tr_train)
        p = _augmented_init(p, k, rng)
        x = _with_z(d.x, rng.normal(0.0, 0.1, (4, eps.size, k)), inv)
        args = {"episode": inv, "n_episodes": eps.size, "n_in": d.x.shape[2]}
    ways = {
        "structured (gn_system)": lambda: gn_system(p, x, d.t, **args),
        "formed Jacobian": lambda: _explicit(
            p, x, d.t, args.get("episode"), args.get("n_episodes", 0), args.get("n_in")
        ),
    }
    times: dict[str, list[float]] = {name: [] for name in ways}
    got: dict[str, GNSystem] = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(repeats):
            for name, f in ways.items():
                t0 = time.perf_counter()
                got[name] = f()
                times[name].append(time.perf_counter() - t0)
    a, b = got.values()
    diff = max(
        float(np.abs(getattr(a, f) - getattr(b, f)).max() / np.abs(getattr(b, f)).max())
        for f in ("JtJ", "g", "Jtz", "Jzz", "gz")
        if getattr(b, f) is not None
    )
    rows, P = x.shape[1], p.n_params
    print(
        f"{wf.name}: {rows} training rows x {p.n_out} outputs, {P} weights per net"
        + (f", {args['n_episodes']} episode contexts" if args else "")
    )
    med = {name: float(np.median(v)) for name, v in times.items()}
    for name, v in med.items():
        print(f"  {name:24s} {v * 1e3:9.1f} ms (median of {repeats})")
    print(
        f"  ratio structured / formed: {med['structured (gn_system)'] / med['formed Jacobian']:.2f}"
        f"; largest relative difference {diff:.1e}"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--optimizer", default="lm", choices=["lm", "adam", "lbfgs"])
    ap.add_argument("--workflow", default=None, help="workflow file or built-in name")
    ap.add_argument("--dataset", type=Path, default=None, help="an existing dataset")
    ap.add_argument("--variants", action="store_true", help="compare the lm variants")
    ap.add_argument(
        "--only",
        action="append",
        default=None,
        help="with --variants: only this variant (repeatable; the first row is the baseline)",
    )
    ap.add_argument("--gram", action="store_true", help="time one Gauss-Newton system")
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
        if args.gram:
            _gram(wf, Path(ds))
            return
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
            f"{'variant':36s} {'wall [s]':>9s} {'ratio':>6s} {'epochs':>6s}  one-step, then 5-step RMSE / first row, per joint"
        )
        base: tuple[float, np.ndarray, np.ndarray] | None = None
        chosen = [v for v in VARIANTS if args.only is None or v[0] in args.only]
        if not chosen:
            raise SystemExit(f"no such variant; known: {', '.join(v[0] for v in VARIANTS)}")
        for i, (name, upd) in enumerate(chosen):
            w = wf.model_copy(update={"train": wf.train.model_copy(update=upd)})
            wall, meta = _run(w, Path(ds), Path(tmp) / f"m{i}")
            rmse = np.asarray(meta["metrics"]["one_step_rmse"]["model"])
            r5 = np.asarray(meta["metrics"]["5_step_rmse"]["model"])
            if base is None:
                base = (wall, rmse, r5)
            rel = " ".join(f"{x:5.3f}" for x in rmse / base[1])
            rel5 = " ".join(f"{x:5.3f}" for x in r5 / base[2])
            print(
                f"{name:36s} {wall:9.1f} {wall / base[0]:6.2f} {meta['history']['epochs']:6d}  "
                f"{rel}   {rel5}"
            )


if __name__ == "__main__":
    main()
