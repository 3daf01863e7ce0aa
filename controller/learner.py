"""Online learning of the prediction nets during control (the ``neuro`` controller).

Each :meth:`OnlineLearner.update` adds the newest measured transition to a
sliding window of the last ``[online] window`` samples and takes
``steps_per_update`` steps on the mean squared normalised one-step error of that
window (optionally mixed with ``replay`` samples drawn from the offline
dataset). Everything runs in numpy on the stacked weights
(:class:`~nmpc.controller.fastpred.NetParams`), no torch.

Step rules (``[online] method``):

* ``gd`` — gradient descent, step ``learning_rate`` on the normalised loss;
* ``lm`` — damped Gauss-Newton (Levenberg-Marquardt with a fixed damping):
  ``(J^T J + damping * N * I) d = -J^T e`` scaled by ``learning_rate``.

Divergence guard (``[online] guard``): per net, an update whose window loss is
worse than before (or not finite) is halved up to twice and otherwise rejected,
so the weights never become NaN and never make the window fit worse.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from nmpc import NmpcError
from nmpc.controller.fastpred import N_JOINTS, FastPredictor, NetParams
from nmpc.data.types import Transitions
from nmpc.workflows.schema import OnlineConfig

__all__ = ["OnlineLearner"]


class OnlineLearner:
    """Sliding-window online training of the four nets.

    Parameters
    ----------
    model
        A :class:`~nmpc.controller.model.NeuralModel` or its :class:`NetParams`
        (not modified; the learner works on a copy).
    cfg
        The ``[online]`` section.
    replay
        Offline transitions to mix into each update (``cfg.replay`` per update).
    seed
        Seed of the replay draws.

    Attributes
    ----------
    predictor : FastPredictor
        Always reflects the latest weights.
    """

    def __init__(self, model: Any, cfg: OnlineConfig, replay: Transitions | None = None, seed: int = 0) -> None:
        p = model if isinstance(model, NetParams) else model.params()
        self.cfg = cfg
        self._p0 = p
        self._p = p
        self.predictor = FastPredictor(p)
        self._rng = np.random.default_rng(seed)
        W = cfg.window
        self._x = np.zeros((N_JOINTS, W, 9))
        self._t = np.zeros((N_JOINTS, W, p.n_out))
        self._n = 0
        self._pos = 0
        self._replay: tuple[np.ndarray, np.ndarray] | None = None
        if replay is not None and cfg.replay > 0 and len(replay) > 0:
            self._replay = (p.inputs(replay.q, replay.dq, replay.V),
                            p.targets(replay.q, replay.dq, replay.q_next, replay.dq_next))
        self.n_updates = 0
        self.n_rejected = 0
        P = p.flat().shape[1]
        n_last = p.weights[-1].shape[1] * p.weights[-1].shape[2] + p.biases[-1].shape[1]
        # trainable columns of NetParams.flat(): everything, or the output layer (the last block)
        self._cols = np.arange(P) if getattr(cfg, "layers", "all") == "all" else np.arange(P - n_last, P)

    @property
    def params(self) -> NetParams:
        """The current weights."""
        return self._p

    def reset(self) -> None:
        """Back to the offline weights with an empty window."""
        self._p = self._p0
        self.predictor.set_params(self._p0)
        self._n = self._pos = 0
        self.n_updates = self.n_rejected = 0

    def window_loss(self) -> np.ndarray:
        """Mean squared normalised one-step error per net (4,) on the window."""
        x, t = self._window()
        return ((self._p.forward(x) - t) ** 2).mean(axis=(1, 2))

    def _window(self) -> tuple[np.ndarray, np.ndarray]:
        n = self._n
        return self._x[:, :n], self._t[:, :n]

    def _add(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray) -> None:
        p = self._p
        x = p.inputs(q, dq, V)[:, 0]
        t = p.targets(q, dq, q_next, dq_next)[:, 0]
        if not (np.isfinite(x).all() and np.isfinite(t).all()):
            raise NmpcError("online learner: a measurement has non-finite values")
        self._x[:, self._pos] = x
        self._t[:, self._pos] = t
        self._pos = (self._pos + 1) % self.cfg.window
        self._n = min(self._n + 1, self.cfg.window)

    def update(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray, q_next: np.ndarray,
               dq_next: np.ndarray) -> dict[str, Any]:
        """Add one measured transition (q, dq, V -> q_next, dq_next; (4,) each, SI) and train.

        Returns ``{"accepted", "loss_before", "loss_after", "time_s"}``: the window
        losses (mean over nets, normalised units) before and after, and whether
        any net's update was kept.
        """
        t0 = time.perf_counter()
        self._add(q, dq, V, q_next, dq_next)
        xw, tw = self._window()
        p_old = self._p
        loss0 = ((p_old.forward(xw) - tw) ** 2).mean(axis=(1, 2))
        cfg = self.cfg
        if not cfg.enabled or cfg.steps_per_update == 0:
            lb = float(loss0.mean())
            return {"accepted": False, "loss_before": lb, "loss_after": lb, "time_s": time.perf_counter() - t0}
        x, t = xw, tw
        if self._replay is not None:
            idx = self._rng.integers(0, self._replay[0].shape[1], size=cfg.replay)
            x = np.concatenate([xw, self._replay[0][:, idx]], axis=1)
            t = np.concatenate([tw, self._replay[1][:, idx]], axis=1)
        theta0 = p_old.flat()
        theta = theta0
        p = p_old
        P = theta.shape[1]
        for _ in range(cfg.steps_per_update):
            cols = self._cols
            step = np.zeros_like(theta)
            if cfg.method == "lm":
                y, J = p.jacobian(x)
                n = J.shape[1] * J.shape[2]
                J = J.reshape(N_JOINTS, n, P)[:, :, cols]
                g = np.einsum("inp,in->ip", J, (y - t).reshape(N_JOINTS, n))
                A = J.transpose(0, 2, 1) @ J
                A[:, np.arange(cols.size), np.arange(cols.size)] += cfg.damping * n
                step[:, cols] = -cfg.learning_rate * np.linalg.solve(A, g[..., None])[..., 0]
            else:
                step[:, cols] = -cfg.learning_rate * p.loss_grad(x, t)[1][:, cols]
            theta = theta + step
            p = p.with_flat(theta)
        loss1 = ((p.forward(xw) - tw) ** 2).mean(axis=(1, 2))
        if cfg.guard:
            bad = ~np.isfinite(loss1) | (loss1 > loss0)
            for _ in range(2):
                if not bad.any():
                    break
                theta = np.where(bad[:, None], 0.5 * (theta + theta0), theta)
                p = p_old.with_flat(theta)
                loss1 = ((p.forward(xw) - tw) ** 2).mean(axis=(1, 2))
                bad = ~np.isfinite(loss1) | (loss1 > loss0)
            if bad.any():
                theta = np.where(bad[:, None], theta0, theta)
                loss1 = np.where(bad, loss0, loss1)
                p = p_old.with_flat(theta)
            accepted = bool((~bad).any())
        else:
            if not np.isfinite(theta).all():      # never emit NaN, even unguarded
                theta, p, loss1 = theta0, p_old, loss0
            accepted = bool(np.isfinite(loss1).all())
        self.n_updates += 1
        if not accepted:
            self.n_rejected += 1
        else:
            self._p = p
            self.predictor.set_params(p)
        return {"accepted": accepted, "loss_before": float(loss0.mean()),
                "loss_after": float(loss1.mean()), "time_s": time.perf_counter() - t0}
