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
  ``(J^T J + damping * N * I) d = -J^T e`` scaled by ``learning_rate``;
* ``rls`` — recursive least squares with exponential forgetting on the output
  layer of each net, over the last hidden activations ``h`` augmented with the
  net's raw normalised inputs ``x`` (its voltage(s), q, dq) and 1. The
  regressor of net ``i`` is ``phi = [h, 1, x]`` and its outputs are
  ``y = theta phi`` with ``theta = [W_out, b_out, C]``; the block ``C`` starts
  at 0 and is the linear term ``NetParams.linear`` (added to the outputs,
  folded into the fast path). After a plant change the hidden features of the
  offline nets need not span the new behaviour; the raw regressors add an
  affine model of it. One step per measured sample ``(phi, t)``, with the
  forgetting factor ``lambda`` (``[online] forgetting``)::

      e     = t - theta phi
      k     = P phi / (lambda + phi^T P phi)
      theta = theta + e k^T
      P     = (P - k phi^T P) / lambda

  ``P`` (one per net, shared by its outputs) starts at ``covariance_init * I``;
  with ``lambda = 1`` the result is the least-squares fit with the prior
  ``|theta - theta0|^2 / covariance_init``, with ``lambda < 1`` the fit that
  weighs the sample ``j`` steps back by ``lambda^j`` (the prior by
  ``lambda^n``). Its trace is kept at most that of ``covariance_init * I``
  (without excitation ``P`` grows like ``lambda^-n``: "covariance wind-up").
* ``ekf`` — decoupled extended Kalman filter (Puskorius & Feldkamp): the
  weights ``w`` of each net (all layers, :meth:`NetParams.flat`) are the state
  of a random walk observed through the net. One step per sample, with the
  output Jacobian ``H = dy/dw`` at the sample, ``R = measurement_noise * I``
  and ``Q = process_noise * I``::

      S = H P H^T + R
      K = P H^T S^-1
      w = w + K (t - y)
      P = P - K H P + Q

  ``P`` (per net) starts at ``covariance_init * I``; the process noise keeps
  it from vanishing, so the filter keeps following (its forgetting). The
  trace bound of ``rls`` applies.

* ``context`` — a Kalman filter over the latent context ``z`` (4, k) of a context
  model (``[model] context = k``; see :mod:`nmpc.controller.train`): ``z`` of each
  net is the state of a random walk observed through the net with every weight
  fixed, ``H = dy/dz`` from the first-layer sensitivities (``dy/db1 U``). The step is
  the ``ekf`` step above on ``z`` instead of ``w`` (``Q = process_noise * I``,
  ``R = measurement_noise * I``, ``P`` starts at ``covariance_init * I``: 1 is the
  spread of the training plants, whose contexts are whitened; ``z = 0`` is the
  reference plant, where the controller starts). Each step keeps ``|z| <=
  context_bound`` (the nets extrapolate beyond the family they were trained on);
  ``context_iterations > 1`` relinearises the step (an iterated EKF). With
  ``context_shared`` the four nets share one context ``s`` (k,), ``z_i = M_i s``
  with ``M = NetParams.context_map`` (the main axes of the training plants'
  contexts): one filter observes all eight outputs, so a change that moves every
  net (a payload) is found from the whole arm at once (``context_iterations`` applies
  to it too: the innovation ``t - y(M s_j) - H_j (s_0 - s_j)`` relinearised at the
  latest ``s_j``, converging to the one-sample MAP estimate). A plant change then
  costs one small filter step per sample: the nets already know the family of
  plants they were trained across and only have to find where in it they are.
  ``context_search = G`` (ours; a shared one-dimensional context): in the
  ``context_search_updates`` updates from a detected change on, the first
  relinearisation point ``s_1`` is not the prior mean but the best of ``G`` grid
  points over ``±context_bound`` of the MAP cost of the samples since the change,
  ``Σ |t - y(M s)|² / R + (s - s_c)² / P_0`` (``s_c`` the context before the change):
  where the outputs' slope in ``s`` is small at ``s_c`` the plain step barely moves,
  while the family's whole range is searched here.
  ``context_change_gain = g`` (ours; a shared context, off at 1): after the update on the
  sample that detects a change (context step and residual), ``s = s_c + g (s - s_c)``,
  clipped to ``±context_bound``: an over-relaxed first step. The first sample after a
  payload is the arm starting to fall on the old plant's voltages, a transition the
  nets fit worse than those that follow, and its one-sample estimate stops short of
  what every later sample says (docs/scenario.md, "Over-relaxing the first step").
  ``context_residual`` follows the context step with a residual step on the output
  layer, reset to the offline one on a detected change: the ``rls`` step above
  (``context_residual_terms = "all"``), or (``"bias"``) recursive least squares on
  the output constant ``b`` alone, per net, shared by its outputs::

      k = P / (lambda + P)
      b = b + k (t - y)
      P = min((1 - k) P / lambda, residual_covariance_init)

  an offset that leaves the nets' response to the voltages as the context made it.

With numba installed and one-hidden-layer nets, the ``rls`` step and the per-net
``context`` step (with its residual) run as one compiled call
(:func:`nmpc.controller._kernels.recursive_update`: the same arithmetic, results equal
to rounding, ``tests/test_kernels.py``); ``NMPC_NO_NUMBA=1`` uses the numpy rules.

The recursive rules take one step per ``update`` on the newest sample
(``steps_per_update`` only switches them off at 0; ``learning_rate``,
``window`` and ``replay`` do not enter the step). A detected change (below)
resets their covariance to ``covariance_init * I``, which restarts the fit from
the current weights with the post-change samples weighted as fresh data. Their
guard is on non-finite values: a net whose new weights or covariance are not
finite (or whose covariance lost its positive diagonal) keeps its old weights
and restarts its covariance.

Divergence guard (``[online] guard``): per net, an update whose window loss is
worse than before (or not finite) is halved up to twice and otherwise rejected,
so the weights never become NaN and never make the window fit worse.
``guard_tolerance`` lets an update pass whose window loss grows by at most that
fraction (steps on a window mixed with replay trade a little window fit for the
replayed data).

Change detection (``[online] change_factor``): before training, the one-step
error of the newest sample (largest over the joints, in degrees) is compared
with the recent level (the largest per-joint RMS error of the other window
samples). A sample whose error exceeds both ``change_factor`` times that level
and ``change_min_deg`` marks a change of the plant (a payload step: tens of
degrees against a nominal level of about 0.1 deg). The window then forgets the
samples from before the change (it restarts from the newest one) and, for the
next ``change_boost_updates`` updates, the step rule is the one of
``change_method``/``change_layers`` (by default Gauss-Newton steps on the
output layer, a least-squares refit of the last layer to the post-change
samples). Replay is suspended during the boost, as the offline samples
describe the plant before the change. For ``rls`` and ``ekf`` a change resets
the covariance instead (the step rule stays).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from nmpc import NmpcError
from nmpc.controller.fastpred import N_JOINTS, FastPredictor, NetParams, _kernels
from nmpc.data.types import Transitions
from nmpc.workflows.schema import OnlineConfig

__all__ = ["OnlineLearner", "rls_step", "ekf_step"]


def rls_step(
    theta: np.ndarray, P: np.ndarray, phi: np.ndarray, t: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """One recursive-least-squares step with forgetting, batched over a leading axis.

    ``theta`` (B, O, m) maps the regressor ``phi`` (B, m) to ``O`` outputs, ``P`` (B, m, m)
    is the (shared) covariance, ``t`` (B, O) the measured targets, ``lam`` in (0, 1].
    Returns the new ``theta`` and ``P`` (see the module docstring).
    """
    Pphi = np.einsum("bij,bj->bi", P, phi)
    den = lam + np.einsum("bi,bi->b", phi, Pphi)
    k = Pphi / den[:, None]
    e = t - np.einsum("boi,bi->bo", theta, phi)
    theta = theta + e[:, :, None] * k[:, None, :]
    P = (P - k[:, :, None] * Pphi[:, None, :]) / lam
    return theta, 0.5 * (P + P.transpose(0, 2, 1))


def ekf_step(
    w: np.ndarray, P: np.ndarray, H: np.ndarray, e: np.ndarray, r: float, q: float
) -> tuple[np.ndarray, np.ndarray]:
    """One (decoupled) extended-Kalman-filter step, batched over a leading axis.

    ``w`` (B, n) weights, ``P`` (B, n, n) their (symmetric) covariance, ``H`` (B, O, n) the
    output Jacobian at the sample, ``e`` (B, O) the innovation ``t - y``, ``r`` the
    measurement noise variance, ``q`` the process noise per weight. Returns the new ``w``
    and ``P`` (new arrays; the inputs are not modified).
    """
    PHt = P @ H.transpose(0, 2, 1)  # (B, n, O)
    S = H @ PHt
    no = S.shape[1]
    S[:, range(no), range(no)] += r
    if no == 1:
        K = PHt / S[:, :, 0][:, None, :]
    else:
        K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)  # P H^T S^-1
    w = w + np.einsum("bno,bo->bn", K, e)
    KHP = K @ PHt.transpose(0, 2, 1)
    P = np.subtract(P, KHP, out=KHP)  # into the fresh product: far cheaper than a new array
    n = P.shape[1]
    P.reshape(P.shape[0], -1)[:, :: n + 1] += q
    return w, P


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

    def __init__(
        self, model: Any, cfg: OnlineConfig, replay: Transitions | None = None, seed: int = 0
    ) -> None:
        p = model if isinstance(model, NetParams) else model.params()
        self.cfg = cfg
        self._p0 = p
        self._p = p
        self.predictor = FastPredictor(p)
        self._rng = np.random.default_rng(seed)
        W = cfg.window
        self._x = np.zeros((N_JOINTS, W, p.n_in))
        self._t = np.zeros((N_JOINTS, W, p.n_out))
        self._n = 0
        self._pos = 0
        self._replay: tuple[np.ndarray, np.ndarray] | None = None
        if replay is not None and cfg.replay > 0 and len(replay) > 0:
            self._replay = (
                p.inputs(replay.q, replay.dq, replay.V),
                p.targets(replay.q, replay.dq, replay.q_next, replay.dq_next),
            )
        self.n_updates = 0
        self.n_rejected = 0
        self.n_changes = 0
        self._boost = 0
        P = p.flat().shape[1]
        n_last = p.weights[-1].shape[1] * p.weights[-1].shape[2] + p.biases[-1].shape[1]
        # trainable columns of NetParams.flat(): everything, or the output layer (the last block)
        self._cols_all = np.arange(P)
        self._cols_out = np.arange(P - n_last, P)
        self._cols_bias = np.arange(P - p.biases[-1].shape[1], P)
        self._Ps: dict[str, np.ndarray] = {}  # covariance of each recursive rule
        self._s = np.zeros(p.n_context)  # the shared context ([online] context_shared)
        self._s_lin: np.ndarray | None = None  # first linearisation point (context search)
        self._search_left = 0  # updates that still search (after a detected change)
        self._s_change = self._s.copy()  # the context before the change
        if cfg.context_search > 0 and cfg.method == "context":
            A = p.context_map
            if not cfg.context_shared or A is None or A.shape[2] != 1:
                raise NmpcError(
                    "[online] context_search needs a shared one-dimensional context "
                    "(context_shared = true, [model] context = 1)"
                )
        if cfg.method == "context" and not p.n_context:
            raise NmpcError(
                "[online] method = 'context' needs a context model ([model] context > 0); "
                "this model has none"
            )
        if "rls" in self._stages():
            if p.linear is None:
                self._p = self._p0 = p = replace(p, linear=np.zeros((N_JOINTS, p.n_out, p.n_in)))
                self.predictor.set_params(p)
            self._n_rls = p.weights[-1].shape[2] + 1 + p.n_in
        self._reset_cov()
        self._use_kernel = self._kernel_ok()
        self._kernel_args: tuple | None = None
        self._kernel_shared: tuple = (None, None)
        self._no_cov = np.zeros((N_JOINTS, 1, 1))
        self._warm_kernel()

    def _warm_kernel(self) -> None:
        """Load (or, the first time, compile) the compiled step now, not in the first
        update (a loaded kernel's first call takes ~40 ms): one step on a zero sample,
        with the covariances and the shared context restored afterwards."""
        if not self._use_kernel:
            return
        Ps = {k: v.copy() for k, v in self._Ps.items()}
        s = self._s.copy()
        try:  # the window's (still zero) first sample: the same array layout as an update's
            self._kernel_update(self._x[:, 0], self._t[:, 0])
        finally:
            for k, v in Ps.items():
                self._Ps[k][...] = v
            self._s[...] = s

    @property
    def params(self) -> NetParams:
        """The current weights."""
        return self._p

    def reset(self) -> None:
        """Back to the offline weights with an empty window."""
        self._s = np.zeros(self._p0.n_context)
        self._p = self._p0
        self.predictor.set_params(self._p0)
        self._n = self._pos = 0
        self.n_updates = self.n_rejected = self.n_changes = 0
        self._boost = 0
        self._search_left = 0
        self._reset_cov()

    def _reset_cov(self, nets: np.ndarray | None = None, stage: str | None = None) -> None:
        """(Re)start the covariance of the recursive rules (of ``stage``, or all), of all nets
        or of ``nets`` (bool (4,))."""
        if self.cfg.method not in ("rls", "ekf", "context"):
            return
        sizes = {
            "rls": getattr(self, "_n_rls", 0),
            "ekf": self._cols_all.size,
            "context": self._p0.n_context,
            "bias": 1,
        }
        for st in self._stages() if stage is None else (stage,):
            m = sizes[st]
            if st == "context" and self.cfg.context_shared:
                self._Ps[st] = self._stage_p0(st) * np.eye(m)[None]  # one filter for all nets
                continue
            P0 = np.broadcast_to(self._stage_p0(st) * np.eye(m), (N_JOINTS, m, m))
            if st not in self._Ps or nets is None:
                self._Ps[st] = P0.copy()
            else:
                self._Ps[st][nets] = P0[nets]

    @property
    def _P(self) -> np.ndarray | None:
        """The covariance of the (first) recursive rule, None for the others."""
        return self._Ps.get(self._stages()[0])

    def window_loss(self) -> np.ndarray:
        """Mean squared normalised one-step error per net (4,) on the window."""
        x, t = self._window()
        return ((self._p.forward(x) - t) ** 2).mean(axis=(1, 2))

    def _window(self) -> tuple[np.ndarray, np.ndarray]:
        n = self._n
        return self._x[:, :n], self._t[:, :n]

    def _add(
        self, q: np.ndarray, dq: np.ndarray, V: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray
    ) -> None:
        x, t = self._p.sample(q, dq, V, q_next, dq_next)
        if not (np.isfinite(x).all() and np.isfinite(t).all()):
            raise NmpcError("online learner: a measurement has non-finite values")
        self._x[:, self._pos] = x
        self._t[:, self._pos] = t
        self._pos = (self._pos + 1) % self.cfg.window
        self._n = min(self._n + 1, self.cfg.window)

    def update(
        self, q: np.ndarray, dq: np.ndarray, V: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray
    ) -> dict[str, Any]:
        """Add one measured transition (q, dq, V -> q_next, dq_next; (4,) each, SI) and train.

        Returns ``{"accepted", "loss_before", "loss_after", "time_s"}``: the window
        losses (mean over nets, normalised units) before and after, and whether
        any net's update was kept.
        """
        t0 = time.perf_counter()
        self._add(q, dq, V, q_next, dq_next)
        xw, tw = self._window()
        p_old = self._p
        r, loss0 = self._residuals(p_old, xw, tw)
        cfg = self.cfg
        change = self._detect_change(r)
        if change:
            r = r[:, [self._pos_newest]]
            self._restart_window()
            xw, tw = self._window()
            loss0 = (r**2).mean(axis=(1, 2))
        if not cfg.enabled or cfg.steps_per_update == 0:
            lb = float(loss0.mean())
            return {
                "accepted": False,
                "loss_before": lb,
                "loss_after": lb,
                "change": change,
                "time_s": time.perf_counter() - t0,
            }
        if cfg.method in ("rls", "ekf", "context"):
            if self._boost > 0:
                self._boost -= 1
            if change:
                self._reset_cov()
                if {"rls", "bias"} & set(self._stages()) and cfg.method == "context":
                    # the residual described the plant before the change: back to the
                    # offline output layer, at the current context
                    p0, p = self._p0, self._p
                    self._p = replace(
                        p,
                        weights=(*p.weights[:-1], p0.weights[-1]),
                        biases=(*p.biases[:-1], p0.biases[-1]),
                        linear=p0.linear,
                    )
            context_rule = cfg.method == "context"  # the search and gain are its steps
            if change and cfg.context_search > 0 and context_rule:
                self._search_left = cfg.context_search_updates
                self._s_change = self._s.copy()
            if self._search_left > 0:
                self._search_left -= 1
                self._s_lin = self._context_search()
            s_before = self._s.copy()  # the kernel updates it in place
            try:
                out = self._recursive_update(change, loss0, t0)
            finally:
                self._s_lin = None
            if change and cfg.context_change_gain != 1.0 and context_rule:
                self._over_relax(s_before)
            return out
        boost = self._boost > 0
        if boost:
            self._boost -= 1
        method = cfg.change_method if boost else cfg.method
        cols = self._columns(cfg.change_layers if boost else cfg.layers)
        lr = cfg.change_learning_rate if boost else cfg.learning_rate
        if method == "lm" and cols is self._cols_bias and (self._replay is None or boost):
            return self._bias_lm_update(p_old, r + tw, tw, lr, loss0, change, t0)
        x, t = xw, tw
        if self._replay is not None and not boost:
            idx = self._rng.integers(0, self._replay[0].shape[1], size=cfg.replay)
            x = np.concatenate([xw, self._replay[0][:, idx]], axis=1)
            t = np.concatenate([tw, self._replay[1][:, idx]], axis=1)
        theta0 = p_old.flat()
        theta = theta0
        p = p_old
        P = theta.shape[1]
        for _ in range(cfg.steps_per_update):
            step = np.zeros_like(theta)
            if method == "lm" and cols is self._cols_bias:
                # the output biases enter linearly with unit Jacobian: the damped
                # Gauss-Newton step is the mean residual of each output, shrunk
                y = p.forward(x)  # (4, N, n_out)
                n = y.shape[1] * y.shape[2]
                g = (y - t).sum(axis=1)  # (4, n_out)
                step[:, cols] = -lr * g / (y.shape[1] + cfg.damping * n)
            elif method == "lm":
                y, J = p.jacobian(x)
                n = J.shape[1] * J.shape[2]
                J = J.reshape(N_JOINTS, n, P)[:, :, cols]
                g = np.einsum("inp,in->ip", J, (y - t).reshape(N_JOINTS, n))
                A = J.transpose(0, 2, 1) @ J
                A[:, np.arange(cols.size), np.arange(cols.size)] += cfg.damping * n
                step[:, cols] = -lr * np.linalg.solve(A, g[..., None])[..., 0]
            else:
                step[:, cols] = -lr * p.loss_grad(x, t)[1][:, cols]
            theta = theta + step
            p = p.with_flat(theta)
        loss1 = ((p.forward(xw) - tw) ** 2).mean(axis=(1, 2))
        if cfg.guard:
            limit = loss0 * (1.0 + cfg.guard_tolerance)
            bad = ~np.isfinite(loss1) | (loss1 > limit)
            for _ in range(2):
                if not bad.any():
                    break
                theta = np.where(bad[:, None], 0.5 * (theta + theta0), theta)
                p = p_old.with_flat(theta)
                loss1 = ((p.forward(xw) - tw) ** 2).mean(axis=(1, 2))
                bad = ~np.isfinite(loss1) | (loss1 > limit)
            if bad.any():
                theta = np.where(bad[:, None], theta0, theta)
                loss1 = np.where(bad, loss0, loss1)
                p = p_old.with_flat(theta)
            accepted = bool((~bad).any())
        else:
            if not np.isfinite(theta).all():  # never emit NaN, even unguarded
                theta, p, loss1 = theta0, p_old, loss0
            accepted = bool(np.isfinite(loss1).all())
        self.n_updates += 1
        return self._finish(accepted, p, loss0, loss1, change, t0)

    def _bias_lm_update(
        self,
        p_old: NetParams,
        y0: np.ndarray,
        t: np.ndarray,
        lr: float,
        loss0: np.ndarray,
        change: bool,
        t0: float,
    ) -> dict[str, Any]:
        """The ``lm`` rule on the output biases, on the window alone, without forward
        passes: the biases enter the (normalised) outputs additively with unit Jacobian, so
        the predictions ``y0`` (4, N, n_out) at ``p_old`` move by the step itself. The same
        damped Gauss-Newton steps, divergence guard and result as the general loop of
        :meth:`update` (to rounding); only the output biases are new objects, so the
        predictor refolds only its output layer."""
        cfg = self.cfg
        N, no = y0.shape[1], y0.shape[2]
        n = N * no
        b0 = p_old.biases[-1]
        shift = np.zeros_like(b0)  # (4, n_out): the accumulated step
        for _ in range(cfg.steps_per_update):
            g = (y0 - t).sum(axis=1) + N * shift
            shift = shift - lr * g / (N + cfg.damping * n)

        def loss(sh: np.ndarray) -> np.ndarray:
            e = y0 - t + sh[:, None, :]
            return np.einsum("inj,inj->i", e, e) / n

        loss1 = loss(shift)
        if cfg.guard:
            limit = loss0 * (1.0 + cfg.guard_tolerance)
            bad = ~np.isfinite(loss1) | (loss1 > limit)
            for _ in range(2):
                if not bad.any():
                    break
                shift = np.where(bad[:, None], 0.5 * shift, shift)
                loss1 = loss(shift)
                bad = ~np.isfinite(loss1) | (loss1 > limit)
            if bad.any():
                shift = np.where(bad[:, None], 0.0, shift)
                loss1 = np.where(bad, loss0, loss1)
            accepted = bool((~bad).any())
        else:
            if not np.isfinite(shift).all():  # never emit NaN, even unguarded
                shift, loss1 = np.zeros_like(b0), loss0
            accepted = bool(np.isfinite(loss1).all())
        p = replace(p_old, biases=(*p_old.biases[:-1], b0 + shift))
        self.n_updates += 1
        return self._finish(accepted, p, loss0, loss1, change, t0)

    def _finish(
        self,
        accepted: bool,
        p: NetParams,
        loss0: np.ndarray,
        loss1: np.ndarray,
        change: bool,
        t0: float,
    ) -> dict[str, Any]:
        """Use ``p`` if the update is accepted (count it as rejected otherwise); the result
        dict of :meth:`update`."""
        if accepted:
            self._p = p
            self.predictor.set_params(p)
        else:
            self.n_rejected += 1
        return {
            "accepted": accepted,
            "loss_before": float(loss0.sum()) / loss0.size,
            "loss_after": float(loss1.sum()) / loss1.size,
            "change": change,
            "time_s": time.perf_counter() - t0,
        }

    def _stages(self) -> tuple[str, ...]:
        """The recursive rules applied per update, in order."""
        m = self.cfg.method
        if m == "context" and self.cfg.context_residual:
            return ("context", "bias" if self.cfg.context_residual_terms == "bias" else "rls")
        return (m,)

    def _stage_p0(self, stage: str) -> float:
        cfg = self.cfg
        if stage in ("rls", "bias") and cfg.method == "context":
            return cfg.residual_covariance_init
        return cfg.covariance_init

    @staticmethod
    def _residuals(p: NetParams, x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised residuals ``y(x) - t`` (4, n, n_out) and their mean square per net (4,)."""
        r = p.forward(x) - t
        return r, np.einsum("inj,inj->i", r, r) / (r.shape[1] * r.shape[2])

    def _kernel_ok(self) -> bool:
        """Whether the compiled step (:func:`nmpc.controller._kernels.recursive_update`,
        with :func:`~nmpc.controller._kernels.shared_context_update` for a shared context)
        does this rule: ``rls`` or a ``context`` filter (per net or shared, with or without
        the residual) on one-hidden-layer nets, numba installed."""
        p, cfg = self._p0, self.cfg
        return (
            _kernels() is not None
            and len(p.weights) == 2
            and p.n_out <= 2
            and cfg.method in ("rls", "context")
            and "bias" not in self._stages()
        )

    def _kernel_update(self, x: np.ndarray, t: np.ndarray) -> tuple[NetParams, np.ndarray]:
        """The stages of :meth:`_stages` in one compiled call (same arithmetic, to rounding)."""
        kern = _kernels()
        assert kern is not None
        cfg, p = self.cfg, self._p
        stages = self._stages()
        nj = N_JOINTS
        if self._kernel_args is None:  # what stays the same from one update to the next
            W1 = p.weights[0]
            U = p.context_weights
            if U is None:
                U = np.zeros(W1.shape[:2] + (1,))
            cst = [cfg.measurement_noise, cfg.process_noise, cfg.context_bound]
            cst += [cfg.context_iterations, cfg.forgetting]
            cst += [self._stage_p0("context"), self._stage_p0("rls")]
            shared = "context" in stages and cfg.context_shared
            flags = [int("context" in stages and not shared), int("rls" in stages), 0]
            no_lin = np.zeros((nj, p.n_out, p.n_in))  # read only: nets without a linear term
            cst_shared = np.array(cst[:3] + [self._stage_p0("context"), cfg.context_iterations])
            A = np.ascontiguousarray(p.context_map) if shared else None
            self._kernel_args = (U, np.array(cst), np.array(flags, np.int64), no_lin)
            self._kernel_shared = (A, cst_shared)
        U, cst, flags, no_lin = self._kernel_args
        A, cst_shared = self._kernel_shared
        W1, W2 = p.weights
        b1, b2 = p.biases[0].copy(), p.biases[1]
        z = p.context.copy() if p.context is not None else np.zeros((nj, U.shape[2]))
        lin = p.linear if p.linear is not None else no_lin
        if "rls" in stages:  # the output layer moves too (else the kernel only reads it)
            W2, b2, lin = W2.copy(), b2.copy(), lin.copy()
        flags[2] = int((self.n_updates + 1) % 16 == 0)  # symmetrise
        ok = np.ones((2, nj), dtype=bool)
        # the covariances are the learner's own arrays: updated in place
        Pz = self._Ps.get("context", self._no_cov)
        Pr = self._Ps.get("rls", self._no_cov)
        shared_ok = True
        if A is not None:  # the shared context first, then (flags) the rls residual
            s_lin = self._s if self._s_lin is None else self._s_lin
            shared_ok = kern.shared_context_update(
                x, t, W1, b1, U, A, W2, b2, lin, z, self._s, s_lin, Pz[0], cst_shared
            )
        kern.recursive_update(x, t, W1, b1, U, W2, b2, lin, z, Pz, Pr, cst, flags, ok)
        if A is not None:
            ok[0] = shared_ok  # recursive_update did not do the context step
        p = replace(
            p,
            weights=(W1, W2),
            biases=(b1, b2),
            linear=lin if "rls" in stages else p.linear,
            context=z if p.context is not None or A is not None else None,
        )
        ok_any = (ok[0] & ("context" in stages)) | (ok[1] & ("rls" in stages))
        return p, ok_any

    def _recursive_update(self, change: bool, loss0: np.ndarray, t0: float) -> dict[str, Any]:
        """One ``rls`` / ``ekf`` / ``context`` step on the newest sample (module docstring)."""
        i = self._pos_newest
        x, t = self._x[:, i], self._t[:, i]  # (4, n_in), (4, n_out)
        p = self._p
        ok_any = np.zeros(N_JOINTS, dtype=bool)
        if self._use_kernel:
            p, ok_any = self._kernel_update(x, t)
        else:
            for stage in self._stages():
                p, ok = self._stage(stage, p, x, t)
                ok_any |= ok
        self.n_updates += 1
        xw, tw = self._window()
        loss1 = self._residuals(p, xw, tw)[1]
        accepted = bool(ok_any.any())
        return self._finish(accepted, p, loss0, loss1 if accepted else loss0, change, t0)

    def _context_search(self) -> np.ndarray | None:
        """In the ``context_search_updates`` updates from a detected change on: the grid
        point of ``context_search`` values of the shared (one-dimensional) context over
        ``±context_bound`` with the least MAP cost of the samples since the change (the
        window restarts there), ``Σ |t - y(s)|² / R + (s - s_c)² / P0``, from the context
        ``s_c`` before the change and the filter's initial covariance ``P0``. The context
        step then linearises there first: the extended-Kalman step from the filter's prior,
        relinearised at a point the nets' whole family was searched for, so a posture where
        the local slope of the outputs in ``s`` is small does not hold the estimate near
        ``s_c``. With ``context_search_threshold`` > 0 the search is used only where the
        plain step (one extended-Kalman step at the prior mean) would end inconsistent with
        the samples: its cost more than the threshold (chi-square units: 9 is three
        standard deviations of one parameter) above the grid's best; else None (the plain
        step)."""
        cfg = self.cfg
        p = self._p
        A = p.context_map
        assert A is not None
        x, t = self._window()
        s0 = float(self._s_change[0])
        P = self._stage_p0("context")
        grid = np.linspace(-cfg.context_bound, cfg.context_bound, cfg.context_search)
        cost = np.empty(grid.size)
        for g, sg in enumerate(grid):
            e = t - p.with_context(A[:, :, 0] * sg).forward(x)
            cost[g] = float(np.sum(e * e)) / cfg.measurement_noise + (sg - s0) ** 2 / P
        if not np.isfinite(cost).any():
            return None
        best = int(np.nanargmin(cost))
        if cfg.context_search_threshold > 0.0:
            # keep the plain step where its result is consistent with the samples: its
            # cost within the threshold (chi-square units) of the grid's best
            s_plain = self._plain_context_step(p, A)
            e = t - p.with_context(A[:, :, 0] * s_plain).forward(x)
            c_plain = float(np.sum(e * e)) / cfg.measurement_noise + (s_plain - s0) ** 2 / P
            if not (c_plain - cost[best] > cfg.context_search_threshold):
                return None
        return np.array([grid[best]])

    def _over_relax(self, s_before: np.ndarray) -> None:
        """``context_change_gain`` on the sample that detected a change: the shared context
        moves ``gain`` times as far as the filter's step from ``s_before`` (clipped to
        ``context_bound``); the nets are refolded there, the rest of the update kept."""
        p = self._p
        A = p.context_map
        if A is None or not self.cfg.context_shared:
            return
        gain, bound = self.cfg.context_change_gain, self.cfg.context_bound
        self._s = np.clip(s_before + gain * (self._s - s_before), -bound, bound)
        self._p = p.with_context(np.einsum("ikl,l->ik", A, self._s))
        self.predictor.set_params(self._p)

    def _plain_context_step(self, p: NetParams, A: np.ndarray) -> float:
        """Where one plain extended-Kalman step of the shared one-dimensional context on
        the newest sample, linearised at the prior mean, would put it (clipped)."""
        cfg = self.cfg
        i = self._pos_newest
        y, H = p.context_jacobian(self._x[:, i : i + 1])
        h = np.einsum("iok,ik->io", H[:, 0], A[:, :, 0]).reshape(-1)  # d y / d s
        e = (self._t[:, i] - y[:, 0]).reshape(-1)
        P = float(self._Ps["context"][0, 0, 0])
        s_new = float(self._s[0]) + P * float(h @ e) / (cfg.measurement_noise + P * float(h @ h))
        return float(np.clip(s_new, -cfg.context_bound, cfg.context_bound))

    def _context_step(
        self, p: NetParams, z0: np.ndarray, P0: np.ndarray, x: np.ndarray, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The (iterated) extended-Kalman step on the context: ``context_iterations``
        Gauss-Newton relinearisations of the one-sample MAP problem (1: the plain EKF)."""
        cfg = self.cfg
        z = z0
        for _ in range(cfg.context_iterations):
            y, H = p.with_context(z).context_jacobian(x[:, None])
            H = H[:, 0]
            # innovation linearised at z: t - y(z) - H (z0 - z)
            e = t - y[:, 0] - np.einsum("iok,ik->io", H, z0 - z)
            z_new, P = ekf_step(z0, P0, H, e, cfg.measurement_noise, cfg.process_noise)
            if not np.isfinite(z_new).all():
                return z_new, P
            # the nets know the family only where they were trained: keep z near it
            z = np.clip(z_new, -cfg.context_bound, cfg.context_bound)
        return z, P

    def _shared_context_stage(
        self, p: NetParams, x: np.ndarray, t: np.ndarray
    ) -> tuple[NetParams, np.ndarray]:
        """The context step with one context ``s`` shared by the four nets
        (``z_i = context_map[i] s``), observed through all their outputs at once."""
        cfg = self.cfg
        A = p.context_map
        assert A is not None
        P_old = self._Ps["context"]
        s0 = self._s
        s_it = s0 if self._s_lin is None else self._s_lin
        for _ in range(cfg.context_iterations):  # Gauss-Newton relinearisations (1: the EKF)
            # p is the nets at s0: refold the biases only to relinearise elsewhere
            p_it = p if s_it is s0 else p.with_context(np.einsum("ikl,l->ik", A, s_it))
            y, H = p_it.context_jacobian(x[:, None])
            Hs = np.einsum("iok,ikl->iol", H[:, 0], A).reshape(1, -1, A.shape[2])
            # innovation linearised at s_it: t - y(s_it) - H (s0 - s_it)
            e = (t - y[:, 0]).reshape(1, -1) - Hs[0] @ (s0 - s_it)
            s_new, P = ekf_step(s0[None], P_old, Hs, e, cfg.measurement_noise, cfg.process_noise)
            if not np.isfinite(s_new).all():
                break
            s_it = np.clip(s_new[0], -cfg.context_bound, cfg.context_bound)
        tr_max = cfg.covariance_init * A.shape[2]
        if not (
            np.isfinite(s_new).all() and np.isfinite(P).all() and (np.diagonal(P[0]) > 0).all()
        ):
            self._reset_cov(stage="context")
            return p, np.zeros(N_JOINTS, dtype=bool)
        tr = float(np.trace(P[0]))
        if tr > tr_max:
            P *= tr_max / tr
        self._Ps["context"] = 0.5 * (P + P.transpose(0, 2, 1))
        self._s = np.clip(s_new[0], -cfg.context_bound, cfg.context_bound)
        return p.with_context(np.einsum("ikl,l->ik", A, self._s)), np.ones(N_JOINTS, dtype=bool)

    def _bias_stage(
        self, p: NetParams, x: np.ndarray, t: np.ndarray
    ) -> tuple[NetParams, np.ndarray]:
        """Recursive least squares on the output layer's constant alone (one regressor, 1):
        ``k = P / (λ + P)``, ``b += k (t - y)``, ``P = (1 - k) P / λ``, per net, shared by
        its outputs; ``P`` capped at its initial value (no wind-up)."""
        P_old = self._Ps["bias"]  # (4, 1, 1)
        lam = self.cfg.forgetting
        e = t - p.forward(x[:, None])[:, 0]  # (4, n_out)
        k = P_old[:, 0, 0] / (lam + P_old[:, 0, 0])
        b = p.biases[-1] + k[:, None] * e
        ok = np.isfinite(b).all(axis=1)
        b = np.where(ok[:, None], b, p.biases[-1])
        P = np.minimum((1.0 - k) * P_old[:, 0, 0] / lam, self._stage_p0("bias"))
        self._Ps["bias"] = np.where(ok, P, P_old[:, 0, 0])[:, None, None]
        return replace(p, biases=(*p.biases[:-1], b)), ok

    def _stage(
        self, stage: str, p_old: NetParams, x: np.ndarray, t: np.ndarray
    ) -> tuple[NetParams, np.ndarray]:
        """One step of the rule ``stage`` from ``p_old`` on the sample (x, t); updates that
        rule's covariance; returns the new weights and which nets took the step."""
        cfg = self.cfg
        P_old = self._Ps[stage]
        if stage == "context" and cfg.context_shared:
            return self._shared_context_stage(p_old, x, t)
        if stage == "bias":
            return self._bias_stage(p_old, x, t)
        if stage == "rls":
            h = p_old.features(x[:, None])[:, 0]  # (4, H)
            phi = np.concatenate([h, np.ones((N_JOINTS, 1)), x], axis=1)
            nh = h.shape[1]
            lin = p_old.linear
            assert lin is not None
            theta0 = np.concatenate([p_old.weights[-1], p_old.biases[-1][:, :, None], lin], axis=2)
            theta, P = rls_step(theta0, P_old, phi, t, cfg.forgetting)
            ok = np.isfinite(theta).all(axis=(1, 2))
        else:
            if stage == "context":
                z_now = p_old.context
                assert z_now is not None
                theta0 = z_now
                theta, P = self._context_step(p_old, z_now, P_old, x, t)
            else:
                y, H = p_old.jacobian(x[:, None])
                theta0 = p_old.flat()
                theta, P = ekf_step(
                    theta0, P_old, H[:, 0], t - y[:, 0], cfg.measurement_noise, cfg.process_noise
                )
            ok = np.isfinite(theta).all(axis=1)
        m = P.shape[1]
        diag = P.reshape(N_JOINTS, -1)[:, :: m + 1]
        ok &= (diag > 0.0).all(axis=1)
        if not np.isfinite(P.sum()):  # rare: find the nets at fault
            ok &= np.isfinite(P).all(axis=(1, 2))
        if not ok.all():
            theta = np.where(ok.reshape((-1,) + (1,) * (theta.ndim - 1)), theta, theta0)
            P = np.where(ok[:, None, None], P, P_old)
        # covariance wind-up: at most the trace of the initial covariance
        tr_max = self._stage_p0(stage) * m
        tr = diag.sum(axis=1)
        if (tr > tr_max).any():
            P *= np.minimum(1.0, tr_max / np.where(ok, tr, tr_max))[:, None, None]
        if (self.n_updates + 1) % 16 == 0:  # rounding makes P drift from symmetric
            P = 0.5 * (P + P.transpose(0, 2, 1))
        self._Ps[stage] = P
        if not ok.all():
            self._reset_cov(~ok, stage)
        if stage == "rls":
            ws = (*p_old.weights[:-1], theta[:, :, :nh].copy())
            bs = (*p_old.biases[:-1], theta[:, :, nh].copy())
            return replace(p_old, weights=ws, biases=bs, linear=theta[:, :, nh + 1 :].copy()), ok
        if stage == "context":
            return p_old.with_context(theta), ok
        return p_old.with_flat(theta), ok

    def _columns(self, layers: str) -> np.ndarray:
        """Trainable columns of :meth:`NetParams.flat` for an ``[online] layers`` value."""
        return {"all": self._cols_all, "output": self._cols_out, "bias": self._cols_bias}[layers]

    @property
    def _pos_newest(self) -> int:
        return (self._pos - 1) % self.cfg.window

    def _detect_change(self, r: np.ndarray) -> bool:
        """Whether the newest sample's one-step error jumps far above the window's level.

        ``r``: normalised residuals (4, n, n_out) of the window before the update.
        """
        cfg = self.cfg
        if cfg.change_factor <= 0.0 or self._n < 2 or self._boost > 0:
            return False
        err = np.abs(r[:, :, 0]) * self._p.y_std[:, :1]  # (4, n) |q(k+1) error| [rad]
        i = self._pos_newest
        e_new = float(err[:, i].max())
        ss = np.einsum("in,in->i", err, err) - err[:, i] ** 2  # the other samples
        level = math.sqrt(max(float(ss.max()), 0.0) / (err.shape[1] - 1))
        if e_new > max(cfg.change_factor * level, np.radians(cfg.change_min_deg)):
            self.n_changes += 1
            self._boost = cfg.change_boost_updates
            return True
        return False

    def _restart_window(self) -> None:
        """Forget every window sample except the newest."""
        i = self._pos_newest
        self._x[:, 0] = self._x[:, i]
        self._t[:, 0] = self._t[:, i]
        self._n = 1
        self._pos = 1 % self.cfg.window
