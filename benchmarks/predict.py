"""Median time of one Np=5 rollout with Jacobians and of one online update, vs torch autograd.

Run: ``python benchmarks/predict.py``. Prints microseconds and the speed-up
over the torch equivalent measured in the same run (random weights, paper
architecture; timing does not depend on the weight values).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from nmpc.controller.learner import OnlineLearner
from nmpc.controller.model import NeuralModel
from nmpc.workflows.schema import ModelConfig, OnlineConfig

torch.set_num_threads(1)


def _median_us(fn, n: int = 2000) -> float:
    for _ in range(50):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e6)


def main() -> None:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    m = NeuralModel(ModelConfig(), 0.5)
    fp = m.predictor()
    q0, dq0, V = rng.normal(size=4), rng.normal(size=4), rng.uniform(-24, 24, (5, 4))
    t_np = _median_us(lambda: fp.rollout_jac(q0, dq0, V))
    x0 = torch.as_tensor(np.concatenate([q0, dq0]))
    Vt = torch.as_tensor(V)

    def f(Vv: torch.Tensor) -> torch.Tensor:
        q, dq = m.rollout(x0[None, :4], x0[None, 4:], Vv[None])
        return torch.cat([q[0], dq[0]], dim=1)

    t_torch = _median_us(lambda: torch.autograd.functional.jacobian(f, Vt), n=300)
    print(
        f"rollout_jac Np=5: numpy {t_np:.1f} us, torch autograd {t_torch:.1f} us, "
        f"ratio {t_torch / t_np:.1f}x (target <= 50 us)"
    )

    cfg = OnlineConfig()
    L = OnlineLearner(m, cfg)
    data = rng.normal(size=(5000, 4, 5)) * 0.3
    i = [0]

    def upd() -> None:
        d = data[i[0] % 5000]
        i[0] += 1
        L.update(d[:, 0], d[:, 1], d[:, 2] * 20, d[:, 3], d[:, 4])

    t_upd = _median_us(upd, n=2000)
    # torch equivalent: the same number of gradient steps on the same window with torch autograd
    params = list(m.nets.parameters())
    xw = torch.as_tensor(rng.normal(size=(cfg.window, 4, 9)))
    tw = torch.as_tensor(rng.normal(size=(cfg.window, 4, 1)))

    def upd_torch() -> None:
        with torch.no_grad():
            l0 = ((m.forward_norm(xw) - tw) ** 2).mean()
        for _ in range(cfg.steps_per_update):
            loss = ((m.forward_norm(xw) - tw) ** 2).mean()
            grads = torch.autograd.grad(loss, params)
            with torch.no_grad():
                for p, g in zip(params, grads, strict=True):
                    p -= cfg.learning_rate * g
        with torch.no_grad():
            return bool(((m.forward_norm(xw) - tw) ** 2).mean() < l0)  # the guard's test

    t_upd_torch = _median_us(upd_torch, n=500)
    print(
        f"online update (window {cfg.window}, {cfg.steps_per_update} steps): numpy {t_upd:.1f} us, "
        f"torch autograd {t_upd_torch:.1f} us, ratio {t_upd_torch / t_upd:.1f}x (target <= 500 us)"
    )

    from nmpc.workflows import builtin_workflow

    paper = builtin_workflow("paper").online
    Lp = OnlineLearner(m, paper)

    def upd_paper() -> None:
        d = data[i[0] % 5000]
        i[0] += 1
        Lp.update(d[:, 0], d[:, 1], d[:, 2] * 20, d[:, 3], d[:, 4])

    t_paper = _median_us(upd_paper, n=2000)
    print(
        f"online update, paper.toml [online] (method {paper.method}, layers {paper.layers}, "
        f"window {paper.window}): {t_paper:.1f} us ({t_paper / t_upd:.2f} of the default; target <= 500 us)"
    )

    # the recursive rules, per layout and output count: one update of the four nets
    # (the window only serves change detection and the reported losses)
    for inputs in ("paper", "all_voltages"):
        for vel in (False, True):
            mc = NeuralModel(ModelConfig(inputs=inputs, predict_velocity=vel), 0.1)
            for method in ("rls", "ekf"):
                Lr = OnlineLearner(mc, OnlineConfig(method=method, window=20))

                def upd_rec(Lr: OnlineLearner = Lr) -> None:
                    d = data[i[0] % 5000]
                    i[0] += 1
                    Lr.update(d[:, 0], d[:, 1], d[:, 2] * 20, d[:, 3], d[:, 4])

                t_rec = _median_us(upd_rec, n=1000)
                print(
                    f"online update {method} ({inputs}, predict_velocity {vel}, "
                    f"{Lr.params.n_params} weights per net): {t_rec:.1f} us (target <= 300 us)"
                )
    # the context filter (k = 1), alone and with the RLS residual stage, and rls: the
    # compiled step (numba) against the numpy rules, in the same run
    from nmpc.controller import fastpred

    mctx = NeuralModel(ModelConfig(inputs="all_voltages", predict_velocity=True, context=1), 0.1)
    mrls = NeuralModel(ModelConfig(inputs="all_voltages", predict_velocity=True), 0.1)
    cases = [
        ("context, k = 1", mctx, OnlineConfig(method="context", window=20)),
        (
            "context, k = 1, + rls residual",
            mctx,
            OnlineConfig(method="context", window=20, context_residual=True),
        ),
        (
            "context shared by the nets, k = 1, + rls residual",
            replace(mctx.params(), context_map=np.ones((4, 1, 1))),
            OnlineConfig(method="context", window=20, context_residual=True, context_shared=True),
        ),
        ("rls", mrls, OnlineConfig(method="rls", window=20)),
    ]
    compiled = fastpred._kernels()
    for label, mc, oc in cases:
        times = {}
        for path in ("compiled", "numpy"):
            if path == "compiled" and compiled is None:
                continue
            fastpred._KERNELS = compiled if path == "compiled" else None
            Lc = OnlineLearner(mc, oc)

            def upd_ctx(Lc: OnlineLearner = Lc) -> None:
                d = data[i[0] % 5000]
                i[0] += 1
                Lc.update(d[:, 0], d[:, 1], d[:, 2] * 20, d[:, 3], d[:, 4])

            times[path] = _median_us(upd_ctx, n=1000)
        fastpred._KERNELS = compiled if compiled is not None else False
        ratio = (
            f", numpy {times['numpy']:.1f} us ({times['numpy'] / times['compiled']:.1f}x)"
            if "compiled" in times
            else " (numba missing: numpy only)"
        )
        print(
            f"online update {label} (all_voltages, predict_velocity): "
            f"{times.get('compiled', times['numpy']):.1f} us{ratio} (target <= 300 us)"
        )
    # the rollout with the linear term of the rls rule (kernel path when numba is there)
    L12 = OnlineLearner(
        NeuralModel(ModelConfig(inputs="all_voltages"), 0.1), OnlineConfig(method="rls")
    )
    fp12 = L12.predictor
    t12 = _median_us(lambda: fp12.rollout_jac(q0, dq0, V))
    print(
        f"rollout_jac Np=5, all_voltages + rls linear term: {t12:.1f} us (paper layout {t_np:.1f} us)"
    )


if __name__ == "__main__":
    main()
