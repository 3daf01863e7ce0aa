"""Offline training of the prediction model (``nmpc train``).

Pipeline: read the dataset, drop rows with non-finite values (a warning gives
the count; the count is recorded in ``model.json``), split **by episode** into
training and validation sets (``[train] val_fraction``, seeded), fit the
normalisation statistics on the training rows, train the four nets, keep the
weights with the lowest validation loss (early stopping after ``patience``
epochs without improvement, or, with ``[train] plateau`` > 0, when the best
validation loss fell by less than that fraction over ``patience`` epochs) and
write the model artefact.

Optimisers (``[train] optimizer``):

* ``lm`` — Levenberg-Marquardt on each net separately (the nets are
  independent): damped Gauss-Newton step ``(J^T J + mu I) d = -J^T e`` with the exact
  per-sample parameter Jacobian ``J``, ``mu`` divided by 10 after an accepted step and
  multiplied by 10 after a rejected one (MATLAB ``trainlm``'s schedule). ``J^T J`` and
  ``J^T e`` come from :func:`nmpc.controller.gauss_newton.gn_system`, which sums them
  from the rows' product structure without forming ``J`` (one hidden layer; deeper nets
  form ``J`` by :meth:`nmpc.controller.fastpred.NetParams.jacobian`).
  Each trial step evaluates only the nets still trying, and the accepted trial's
  outputs and hidden activations are the next system's (no second forward pass).
  Options (ours): ``lm_float32`` (on by default) computes the pair tables and products of ``J^T J`` and
  the trial steps' tanh in single precision (numpy's single-precision tanh is vectorised;
  ``J^T e``, the solve, the validation loss and the weights stay double);
  ``lm_damping = "delayed"`` divides ``mu`` by 3 after an accepted step and multiplies
  it by 2 after a rejected one (Transtrum & Sethna's "delayed gratification",
  arXiv:1201.5885), fewer epochs to the same mean loss but not per net; ``lm_geodesic`` adds
  the geodesic acceleration ``a = -(J^T J + mu I)^-1 J^T r_vv`` (Transtrum &
  Sethna 2012), ``r_vv`` the residuals' second derivative along ``d`` by one extra
  forward pass, and takes ``d + a/2`` where ``2|a|/|d| <= lm_geodesic_alpha``
  (the plain ``d`` elsewhere);
* ``adam`` — torch Adam on mini-batches of ``batch_size``;
* ``lbfgs`` — torch L-BFGS, full batch, strong-Wolfe line search.

The loss is the mean squared error of the normalised targets.

Context models (``[model] context = k``, ours): each net gets ``k`` extra inputs
``z``, one free value per net and training episode, learned jointly with the
weights by ``lm`` (an auto-decoder: no episode label is read). On data collected
across plant variations (``[collect] random_payload``, ``vary``) the nets learn a
family of plants in which one plant is one ``z``; online, ``[online] method =
"context"`` estimates ``z`` from the measurements. ``z`` enters the first layer
through weights ``U`` (``NetParams.context_weights``). After training the
episodes' ``z`` are whitened per net (mean 0, identity covariance; ``b1`` and
``U`` absorb the transform), so ``z = 0`` is the average training plant and the
training plants have unit spread. The validation loss fits each held-out
episode's ``z`` (weights fixed, a few Gauss-Newton steps) before scoring it.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError, __version__
from nmpc.controller.fastpred import N_JOINTS, NetParams, mlp_forward
from nmpc.controller.gauss_newton import gn_system
from nmpc.controller.numpy_model import initial_params, save_params, stored_params
from nmpc.data.artefact import check_output
from nmpc.data.content import content_sha256
from nmpc.data.types import Transitions
from nmpc.workflows.schema import ModelConfig, TrainConfig, Workflow, resolve_seed, section_hash

if TYPE_CHECKING:  # torch is imported by the torch optimisers only (adam, lbfgs)
    import torch

    from nmpc.controller.model import NeuralModel

__all__ = [
    "TrainError",
    "load_transitions",
    "split_by_episode",
    "fit_normalisation",
    "fit",
    "evaluate",
    "train",
]

_MU_MAX = 1e10
_Z_INIT = 0.1  # spread of the initial episode contexts


class TrainError(NmpcError):
    """Training data that cannot be used, or a training request that cannot run."""


def load_transitions(path: str | Path) -> tuple[Transitions, str, int]:
    """Read a dataset; returns (finite rows, file sha256, number of dropped non-finite rows)."""
    from nmpc.data.dataset import columns_to_transitions, read_columns

    cols, _, sha = read_columns(path)
    n = len(cols["t"])
    if n == 0:
        raise TrainError(f"dataset {path} has no rows")
    good = np.ones(n, dtype=bool)
    for c, v in cols.items():
        if c not in ("episode", "k"):
            good &= np.isfinite(v)
    dropped = int((~good).sum())
    if dropped == n:
        raise TrainError(f"dataset {path}: all {dropped} rows have non-finite values")
    if dropped:
        warnings.warn(
            f"dataset {path}: dropped {dropped} of {n} rows with non-finite values",
            stacklevel=2,
        )
        cols = {c: v[good] for c, v in cols.items()}
    return columns_to_transitions(cols), sha, dropped


def joint_box(path: str | Path) -> dict[str, list[float]] | None:
    """The joint box ``{"low": [...], "high": [...]}`` [deg] the dataset was collected in
    (``[collect] q_low_deg / q_high_deg`` of its recorded workflow), or None if not recorded.
    The NMPC bounds its predictions to it by default (the nets extrapolate outside it)."""
    from nmpc.data.dataset import read_dataset_metadata

    col = (read_dataset_metadata(path).get("workflow") or {}).get("collect") or {}
    lo, hi = col.get("q_low_deg"), col.get("q_high_deg")
    if not (isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) == 4):
        return None
    return {"low": [float(v) for v in lo], "high": [float(v) for v in hi]}


def nominal_episodes(path: str | Path) -> np.ndarray | None:
    """The episodes collected on the plant as configured (``[collect] nominal_episodes`` of
    the dataset's recorded workflow: its last episodes), or None if there are none."""
    from nmpc.data.dataset import read_dataset_metadata

    col = (read_dataset_metadata(path).get("workflow") or {}).get("collect") or {}
    n, total = col.get("nominal_episodes", 0), col.get("episodes", 0)
    ok = all(isinstance(v, int) and not isinstance(v, bool) for v in (n, total))
    return np.arange(total - n, total) if ok and 0 < n <= total else None


def dataset_Ts(path: str | Path, tr: Transitions) -> tuple[float | None, float | None]:
    """(Ts recorded in the dataset's workflow metadata, Ts implied by its ``t = k Ts`` column)."""
    from nmpc.data.dataset import read_dataset_metadata

    wf = read_dataset_metadata(path).get("workflow")
    rec = wf.get("Ts") if isinstance(wf, dict) else None
    recorded = float(rec) if isinstance(rec, (int, float)) and not isinstance(rec, bool) else None
    k = tr.k > 0
    implied = float(np.median(tr.t[k] / tr.k[k])) if k.any() else None
    return recorded, implied


def check_dataset_fits(path: str | Path, tr: Transitions, workflow: Workflow) -> None:
    """Refuse a dataset sampled with another Ts than the workflow's (recorded or implied by
    its time column), or whose time column disagrees with its own record."""
    recorded, implied = dataset_Ts(path, tr)
    for what, ts in (("was collected with", recorded), ("has time steps of", implied)):
        if ts is not None and not np.isclose(ts, workflow.Ts, rtol=1e-6, atol=0.0):
            raise TrainError(
                f"dataset {path} {what} Ts = {ts:g} s, the workflow has Ts = {workflow.Ts:g} s; "
                "collect data with this workflow or train with the dataset's"
            )


def split_by_episode(
    tr: Transitions, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks (train, val): whole episodes, ``round(val_fraction * n)`` (at least 1) held out."""
    eps = np.unique(tr.episode)
    if eps.size < 2:
        raise TrainError(
            f"need at least 2 episodes to hold one out for validation, dataset has {eps.size}"
        )
    n_val = min(eps.size - 1, max(1, int(round(val_fraction * eps.size))))
    val_eps = np.random.default_rng(seed).permutation(eps)[:n_val]
    val = np.isin(tr.episode, val_eps)
    return ~val, val


def fit_normalisation(tr: Transitions, cfg: ModelConfig) -> tuple[np.ndarray, ...]:
    """(x_mean, x_std (4, n_in), y_mean, y_std (4, n_out)) from training rows, physical units
    (``n_in`` of the layout ``cfg.inputs``)."""

    def ms(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = a.std(axis=0)
        return a.mean(axis=0), np.where(s > 1e-12, s, 1.0)

    vm, vs = ms(tr.V)
    qm, qs = ms(tr.q)
    dm, ds = ms(tr.dq)
    if cfg.inputs == "all_voltages":
        x_mean = np.tile(np.concatenate([vm, qm, dm]), (N_JOINTS, 1))
        x_std = np.tile(np.concatenate([vs, qs, ds]), (N_JOINTS, 1))
    else:
        x_mean = np.stack([np.concatenate([[vm[i]], qm, dm]) for i in range(N_JOINTS)])
        x_std = np.stack([np.concatenate([[vs[i]], qs, ds]) for i in range(N_JOINTS)])
    cols = [tr.q_next - tr.q if cfg.increment_target else tr.q_next]
    if cfg.predict_velocity:
        cols.append(tr.dq_next - tr.dq if cfg.increment_target else tr.dq_next)
    stats = [ms(c) for c in cols]
    y_mean = np.stack([s[0] for s in stats], axis=1)
    y_std = np.stack([s[1] for s in stats], axis=1)
    return x_mean, x_std, y_mean, y_std


@dataclass
class _Data:
    x: np.ndarray  # (4, N, n_in) normalised inputs
    t: np.ndarray  # (4, N, O) normalised targets


def _data(p: NetParams, tr: Transitions) -> _Data:
    return _Data(p.inputs(tr.q, tr.dq, tr.V), p.targets(tr.q, tr.dq, tr.q_next, tr.dq_next))


def _mse(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mean squared error per net of outputs ``y`` against targets ``t`` (k, N, O): (k,)."""
    return ((y - t) ** 2).mean(axis=(1, 2))


def _net_loss(p: NetParams, d: _Data) -> np.ndarray:
    """Mean squared normalised error per net (4,)."""
    return _mse(p.forward(d.x), d.t)


class _Progress:
    """The epoch bar (stderr, only on a terminal and when not quiet: :mod:`nmpc.progress`)."""

    def __init__(self, total: int, quiet: bool) -> None:
        from nmpc.progress import StageBar

        self.bar = StageBar(
            "train",
            total,
            count="epoch {task.completed:.0f}/{task.total:.0f}",
            extra=("{task.fields[msg]}",),
            fields={"msg": ""},
            quiet=quiet,
        ).__enter__()

    def update(self, epoch: int, train_loss: float, val_loss: float) -> None:
        self.bar.update(epoch, msg=f"loss {train_loss:.3e} val {val_loss:.3e}")

    def close(self) -> None:
        self.bar.__exit__(None, None, None)


def fit(
    model: NeuralModel,
    tr_train: Transitions,
    tr_val: Transitions,
    cfg: TrainConfig,
    seed: int = 0,
    quiet: bool = True,
    reference_episodes: np.ndarray | None = None,
) -> dict[str, Any]:
    """Train ``model`` in place (its normalisation must already be set); returns the history
    (:func:`fit_params` on its weights)."""
    p, hist = fit_params(
        model.params(), model.cfg, tr_train, tr_val, cfg, seed, quiet, reference_episodes
    )
    model.load_params(p)
    return hist


def fit_params(
    p: NetParams,
    model_cfg: ModelConfig,
    tr_train: Transitions,
    tr_val: Transitions,
    cfg: TrainConfig,
    seed: int = 0,
    quiet: bool = True,
    reference_episodes: np.ndarray | None = None,
) -> tuple[NetParams, dict[str, Any]]:
    """Train the nets ``p`` (architecture ``model_cfg``; their normalisation must already be
    set) from their weights; returns the trained nets (as the model artefact stores them)
    and the history. The Levenberg-Marquardt trainers run on numpy; only ``adam`` and
    ``lbfgs`` import torch.

    ``reference_episodes``: for a context model, the episodes of the reference plant whose
    mean context becomes ``z = 0`` (None or none of them present: the mean of all).

    The weights of the epoch with the lowest validation loss are kept (per net
    for ``lm``, whose nets are trained independently). History keys:
    ``epochs``, ``best_epoch``, ``train_loss``, ``val_loss`` (lists), ``stopped_early``.
    """
    dtr, dva = _data(p, tr_train), _data(p, tr_val)
    prog = _Progress(cfg.max_epochs, quiet)
    try:
        if p.n_context:
            if cfg.optimizer != "lm":
                raise TrainError("a context model ([model] context > 0) trains with 'lm' only")
            out, hist = _fit_context_restarts(
                model_cfg, p, dtr, dva, tr_train, tr_val, cfg, prog, seed, reference_episodes
            )
        elif cfg.optimizer == "lm":
            out, hist = _fit_lm(p, dtr, dva, cfg, prog)
        else:
            import torch

            from nmpc.controller.model import NeuralModel

            model = NeuralModel(model_cfg, p.Ts, p.x_mean, p.x_std, p.y_mean, p.y_std)
            model.load_params(p)
            torch.manual_seed(seed)
            hist = _fit_torch(model, dtr, dva, cfg, prog, seed)
            out = model.params()
    finally:
        prog.close()
    return stored_params(out), hist


class _Epochs:
    """History and stopping rule of the Levenberg-Marquardt trainers: per epoch the mean
    training and validation losses (and the progress bar); stop after ``patience`` epochs
    without a better validation loss, when no net can take a step any more (every damping
    at ``_MU_MAX``), or on a ``plateau``."""

    def __init__(
        self, cfg: TrainConfig, prog: _Progress, train_loss: np.ndarray, val_loss: np.ndarray
    ) -> None:
        self.cfg, self.prog = cfg, prog
        self.hist: dict[str, Any] = {
            "train_loss": [float(train_loss.mean())],
            "val_loss": [float(val_loss.mean())],
        }
        self.best_hist = [float(val_loss.mean())]
        self.stale = 0

    def end(
        self,
        epoch: int,
        train_loss: np.ndarray,
        val_loss: np.ndarray,
        best_val: np.ndarray,
        better: bool,
        improved: np.ndarray,
        mu: np.ndarray,
    ) -> bool:
        """Record the epoch; whether training stops."""
        tl, vl = float(train_loss.mean()), float(val_loss.mean())
        self.hist["train_loss"].append(tl)
        self.hist["val_loss"].append(vl)
        self.prog.update(epoch, tl, vl)
        self.stale = 0 if better else self.stale + 1
        self.best_hist.append(float(best_val.mean()))
        stuck = not improved.any() and bool((mu >= _MU_MAX).all())
        return self.stale >= self.cfg.patience or stuck or _plateau(self.best_hist, self.cfg)

    def finish(self, epoch: int, best_epoch: list[int], best_val: np.ndarray) -> dict[str, Any]:
        """The history with the run's summary (``epochs``, ``best_epoch`` per net,
        ``stopped_early``, ``best_val_loss`` per net)."""
        self.hist.update(
            epochs=epoch,
            best_epoch=best_epoch,
            stopped_early=epoch < self.cfg.max_epochs,
            best_val_loss=best_val.tolist(),
        )
        return self.hist


def _fit_lm(
    p: NetParams, dtr: _Data, dva: _Data, cfg: TrainConfig, prog: _Progress
) -> tuple[NetParams, dict[str, Any]]:
    theta = p.flat()
    P = theta.shape[1]
    mu = np.full(N_JOINTS, cfg.lm_mu)
    # the outputs and hidden activations at the current weights (from the accepted trial,
    # for the next Gauss-Newton system; one hidden layer) and those of the last trials
    gram, single = _lm_precision(cfg)
    y_cur, h_cur = p.forward_flat(theta, dtr.x, None, single)
    y_try, h_try = y_cur.copy(), h_cur.copy()
    loss = _mse(y_cur, dtr.t)
    reuse = len(p.weights) == 2
    best_val = _net_loss(p, dva)
    best_theta = theta.copy()
    best_epoch = np.zeros(N_JOINTS, dtype=int)
    log = _Epochs(cfg, prog, loss, best_val)
    epoch = 0
    dt = np.float32 if cfg.lm_float32 else np.float64
    for epoch in range(1, cfg.max_epochs + 1):
        adjust = None
        if cfg.lm_geodesic or not reuse:  # the formed Jacobian
            y, J = p.jacobian(dtr.x)
            n = J.shape[1] * J.shape[2]
            J = J.reshape(N_JOINTS, n, P).astype(dt, copy=False)
            e = (y - dtr.t).reshape(N_JOINTS, n)
            Jt = J.transpose(0, 2, 1)
            JtJ = (Jt @ J).astype(np.float64)
            g = (Jt @ e.astype(dt)[..., None])[..., 0].astype(np.float64)
        else:
            gs = gn_system(p, dtr.x, dtr.t, forward=(y_cur, h_cur), gram_dtype=gram)
            JtJ, g = gs.JtJ, gs.g
        if cfg.lm_geodesic:

            def adjust(
                A: np.ndarray,
                step: np.ndarray,
                p: NetParams = p,
                theta: np.ndarray = theta,
                J: np.ndarray = J,
                e: np.ndarray = e,
            ) -> np.ndarray:
                acc, small = _geodesic(p, dtr, theta, J, e, A, step, cfg.lm_geodesic_alpha)
                return np.where(small[:, None], acc, step)

        def loss_of(th: np.ndarray, nets: np.ndarray, p: NetParams = p) -> np.ndarray:
            x = dtr.x if nets.size == N_JOINTS else dtr.x[nets]
            y_try[nets], h_try[nets] = p.forward_flat(th, x, nets, single)
            return _mse(y_try[nets], dtr.t[nets])

        theta, mu, loss, improved = _lm_iteration(
            theta, mu, loss, JtJ, g, loss_of, adjust, _lm_factors(cfg)
        )
        y_cur[improved], h_cur[improved] = y_try[improved], h_try[improved]
        p = p.with_flat(theta)
        vl = _net_loss(p, dva)
        better = vl < best_val
        best_val = np.where(better, vl, best_val)
        best_theta = np.where(better[:, None], theta, best_theta)
        best_epoch = np.where(better, epoch, best_epoch)
        if log.end(epoch, loss, vl, best_val, bool(better.any()), improved, mu):
            break
    return p.with_flat(best_theta), log.finish(epoch, best_epoch.tolist(), best_val)


def _lm_iteration(
    theta: np.ndarray,
    mu: np.ndarray,
    loss: np.ndarray,
    JtJ: np.ndarray,
    g: np.ndarray,
    loss_of: Callable[[np.ndarray, np.ndarray], np.ndarray],
    adjust: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    factors: tuple[float, float] = (10.0, 10.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One Levenberg-Marquardt iteration of each net (rows of ``theta`` (4, P)): the step
    ``-(J^T J + mu I)^-1 g`` (``adjust(A, step)`` may correct it), taken where it lowers
    the loss, with ``mu`` divided by ``factors[0]`` there and multiplied by ``factors[1]``
    (and the step retried) elsewhere, up to ``_MU_MAX``. ``loss_of(theta_k, nets)``: the losses (k,) of the nets
    ``nets`` (k indices) at their rows ``theta_k`` (k, P); only the nets still trying are
    evaluated. Returns theta, mu, loss and which nets improved (the last trial of each
    improved net is its accepted one)."""
    eye = np.eye(theta.shape[1])
    down, up = factors
    active = mu < _MU_MAX
    improved = np.zeros(N_JOINTS, dtype=bool)
    while active.any():
        A = JtJ + mu[:, None, None] * eye
        try:
            step = np.linalg.solve(A, -g[..., None])[..., 0]
            if adjust is not None:
                step = adjust(A, step)
        except np.linalg.LinAlgError:
            mu = np.where(active, mu * 10.0, mu)
            continue
        sel = active & ~improved
        nets = np.flatnonzero(sel)
        cand = np.where(sel[:, None], theta + step, theta)
        lc = np.full(N_JOINTS, np.inf)
        lc[nets] = loss_of(cand[nets], nets)
        ok = sel & np.isfinite(lc) & (lc < loss)
        theta = np.where(ok[:, None], cand, theta)
        loss = np.where(ok, lc, loss)
        mu = np.where(ok, np.maximum(mu / down, 1e-20), mu)
        improved |= ok
        bad = active & ~improved
        mu = np.where(bad, mu * up, mu)
        active = bad & (mu < _MU_MAX)
    return theta, mu, loss, improved


def _lm_factors(cfg: TrainConfig) -> tuple[float, float]:
    """``[train] lm_damping``: the damping's (divisor after an accepted step, factor after a
    rejected one)."""
    return (3.0, 2.0) if cfg.lm_damping == "delayed" else (10.0, 10.0)


def _lm_precision(cfg: TrainConfig) -> tuple[type, bool]:
    """``[train] lm_float32``: the dtype of the ``J^T J`` tables and whether the trial
    steps' tanh is single precision."""
    return (np.float32, True) if cfg.lm_float32 else (np.float64, False)


def _plateau(best_hist: list[float], cfg: TrainConfig) -> bool:
    """``[train] plateau``: the best validation loss fell by less than that fraction over
    the last ``patience`` epochs."""
    if cfg.plateau <= 0.0 or len(best_hist) <= cfg.patience:
        return False
    old, new = best_hist[-1 - cfg.patience], best_hist[-1]
    return bool(old - new < cfg.plateau * old)


def _geodesic(
    p: NetParams,
    d: _Data,
    theta: np.ndarray,
    J: np.ndarray,
    e: np.ndarray,
    A: np.ndarray,
    v: np.ndarray,
    alpha: float,
    h: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """The geodesic acceleration of a Levenberg-Marquardt step ``v`` (Transtrum & Sethna,
    arXiv:1201.5885, eq. 15-17): ``a = -A^-1 J^T r_vv`` with the residuals' second
    directional derivative ``r_vv ~ (2/h) ((r(theta + h v) - r(theta)) / h - J v)``.
    Returns the step ``v + a/2`` and, per net, whether ``2 |a| / |v| <= alpha`` (where it
    fails, the caller takes the plain ``v``: Transtrum & Sethna reject that step instead,
    which on these nets raised the damping so often that training slowed)."""
    n = e.shape[1]
    r_h = (p.with_flat(theta + h * v).forward(d.x) - d.t).reshape(N_JOINTS, n)
    Jv = (J @ v.astype(J.dtype)[..., None])[..., 0]
    r_vv = (2.0 / h) * ((r_h - e) / h - Jv)
    rhs = (J.transpose(0, 2, 1) @ r_vv.astype(J.dtype)[..., None])[..., 0].astype(np.float64)
    a = np.linalg.solve(A, -rhs[..., None])[..., 0]
    ratio = 2.0 * np.linalg.norm(a, axis=1) / np.maximum(np.linalg.norm(v, axis=1), 1e-300)
    keep = np.isfinite(ratio) & (ratio <= alpha)
    return v + 0.5 * a, keep


def _episode_index(tr: Transitions) -> tuple[np.ndarray, np.ndarray]:
    """(episode ids (E,), index of each row's episode in them (N,))."""
    eps, inv = np.unique(tr.episode, return_inverse=True)
    return eps, inv


def _with_z(x: np.ndarray, z: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """Inputs (4, N, n_in) with each row's context (4, E, k)[:, inv] appended."""
    return np.concatenate([x, z[:, inv, :]], axis=2)


def _ctx_sens(pa: NetParams, x: np.ndarray, n_in: int) -> tuple[np.ndarray, np.ndarray]:
    """Outputs (4, N, O) of an augmented net whose first layer takes [x, z] and their
    Jacobian w.r.t. the context inputs (4, N, O, k), by one backward pass to the first
    layer (:meth:`NetParams.context_jacobian`; the weight Jacobian is not formed)."""
    return replace(pa, context_weights=pa.weights[0][:, :, n_in:]).context_jacobian(x)


def fit_context(
    pa: NetParams,
    x: np.ndarray,
    t: np.ndarray,
    inv: np.ndarray,
    z: np.ndarray,
    n_in: int,
    steps: int = 4,
    prior: float = 1e-3,
) -> np.ndarray:
    """Per-episode contexts (4, E, k) of an augmented net with fixed weights: ``steps``
    damped Gauss-Newton steps from ``z`` on the rows of each episode (``inv``), each
    kept only where it lowers that episode's squared error (else halved, up to 4 times)."""
    k, E = z.shape[2], z.shape[1]

    def sse(zz: np.ndarray) -> np.ndarray:  # (4, E)
        r = ((pa.forward(_with_z(x, zz, inv)) - t) ** 2).sum(axis=2)
        return np.stack([np.bincount(inv, r[i], minlength=E) for i in range(N_JOINTS)])

    cur = sse(z)
    for _ in range(steps):
        y, Jz = _ctx_sens(pa, _with_z(x, z, inv), n_in)
        # per-episode sums: one indicator product (E, N) instead of a scatter
        onehot = (inv[None, :] == np.arange(E)[:, None]).astype(np.float64)
        A = np.einsum("en,inkl->iekl", onehot, np.einsum("inok,inol->inkl", Jz, Jz))
        g = np.einsum("en,ink->iek", onehot, np.einsum("inok,ino->ink", Jz, y - t))
        step = -np.linalg.solve(A + prior * np.eye(k), g[..., None])[..., 0]
        for _ in range(5):
            zc = z + step
            new = sse(zc)
            ok = new < cur
            z = np.where(ok[..., None], zc, z)
            cur = np.where(ok, new, cur)
            if ok.all():
                break
            step = np.where(ok[..., None], 0.0, 0.5 * step)
    return z


def _augmented_init(p: NetParams, k: int, rng: np.random.Generator) -> NetParams:
    """The nets ``p`` with ``k`` context inputs appended to the first layer, their weights
    drawn from N(0, 0.3²)."""
    w0 = np.concatenate(
        [p.weights[0], rng.normal(0.0, 0.3, (N_JOINTS, p.weights[0].shape[1], k))], axis=2
    )
    return replace(p, weights=(w0, *p.weights[1:]), context_weights=None, context=None)


def _fit_lm_context(
    p: NetParams,
    dtr: _Data,
    dva: _Data,
    tr_train: Transitions,
    tr_val: Transitions,
    cfg: TrainConfig,
    prog: _Progress,
    seed: int,
    reference_episodes: np.ndarray | None = None,
) -> tuple[NetParams, dict[str, Any], np.ndarray, np.ndarray, int]:
    """Levenberg-Marquardt over the weights and the training episodes' contexts (per net):
    (nets at the reference context, history, best validation loss per net, the episodes'
    whitened contexts (4, E, k), number of reference episodes)."""
    k = p.n_context
    n_in = p.weights[0].shape[2]
    rng = np.random.default_rng(seed)
    eps_tr, inv_tr = _episode_index(tr_train)
    eps_va, inv_va = _episode_index(tr_val)
    E = eps_tr.size
    pa = _augmented_init(p, k, rng)
    z = rng.normal(0.0, _Z_INIT, (N_JOINTS, E, k))
    z_va = np.zeros((N_JOINTS, eps_va.size, k))
    theta = pa.flat()
    P = theta.shape[1]
    mu = np.full(N_JOINTS, cfg.lm_mu)

    def val_loss(pp: NetParams, zz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zz = fit_context(pp, dva.x, dva.t, inv_va, zz, n_in)
        return _mse(pp.forward(_with_z(dva.x, zz, inv_va)), dva.t), zz

    gram, single = _lm_precision(cfg)
    # outputs and hidden activations at the current weights and contexts (as in _fit_lm)
    y_cur, h_cur = pa.forward_flat(theta, _with_z(dtr.x, z, inv_tr), None, single)
    y_try, h_try = y_cur.copy(), h_cur.copy()
    cur = _mse(y_cur, dtr.t)
    best_val, z_va = val_loss(pa, z_va)
    best = (theta.copy(), z.copy())
    best_epoch = np.zeros(N_JOINTS, dtype=int)
    log = _Epochs(cfg, prog, cur, best_val)
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        gs = gn_system(
            pa,
            _with_z(dtr.x, z, inv_tr),
            dtr.t,
            inv_tr,
            E,
            n_in,
            forward=(y_cur, h_cur),
            gram_dtype=gram,
        )
        assert gs.Jtz is not None and gs.Jzz is not None and gs.gz is not None
        JtJ = np.zeros((N_JOINTS, P + E * k, P + E * k))
        JtJ[:, :P, :P] = gs.JtJ
        JtJ[:, :P, P:] = gs.Jtz.reshape(N_JOINTS, P, E * k)
        JtJ[:, P:, :P] = JtJ[:, :P, P:].transpose(0, 2, 1)
        for e_ in range(E):
            sl = slice(P + e_ * k, P + (e_ + 1) * k)
            JtJ[:, sl, sl] = gs.Jzz[:, e_]
        g = np.concatenate([gs.g, gs.gz.reshape(N_JOINTS, E * k)], axis=1)

        def loss_of(  # [weights, contexts]
            tz: np.ndarray, nets: np.ndarray, pa: NetParams = pa
        ) -> np.ndarray:
            x = _with_z(dtr.x[nets], tz[:, P:].reshape(nets.size, E, k), inv_tr)
            y_try[nets], h_try[nets] = pa.forward_flat(tz[:, :P], x, nets, single)
            return _mse(y_try[nets], dtr.t[nets])

        tz = np.concatenate([theta, z.reshape(N_JOINTS, E * k)], axis=1)
        tz, mu, cur, improved = _lm_iteration(
            tz, mu, cur, JtJ, g, loss_of, factors=_lm_factors(cfg)
        )
        y_cur[improved], h_cur[improved] = y_try[improved], h_try[improved]
        theta, z = tz[:, :P], tz[:, P:].reshape(N_JOINTS, E, k)
        pa = pa.with_flat(theta)
        vl, z_va = val_loss(pa, z_va)
        better = vl < best_val
        best_val = np.where(better, vl, best_val)
        best = (
            np.where(better[:, None], theta, best[0]),
            np.where(better[:, None, None], z, best[1]),
        )
        best_epoch = np.where(better, epoch, best_epoch)
        if log.end(epoch, cur, vl, best_val, bool(better.any()), improved, mu):
            break
    pa = pa.with_flat(best[0])
    z_va = fit_context(pa, dva.x, dva.t, inv_va, z_va, n_in, steps=8)
    out, z_w, n_ref = _centre_whiten(p, pa, best[1], z_va, eps_tr, eps_va, reference_episodes)
    return out, log.finish(epoch, best_epoch.tolist(), best_val), best_val, z_w, n_ref


def _centre_whiten(
    p: NetParams,
    pa: NetParams,
    z: np.ndarray,
    z_va: np.ndarray,
    eps_tr: np.ndarray,
    eps_va: np.ndarray,
    reference_episodes: np.ndarray | None,
) -> tuple[NetParams, np.ndarray, int]:
    """The trained augmented nets ``pa`` (first layer over [x, z]) as a context model: the
    training episodes' contexts ``z`` (4, E, k) whitened per net, ``z = m + L w`` with
    ``L L^T = cov(z)`` and ``m`` the mean context of the reference episodes (held-out ones
    at their fitted context ``z_va``; none: the mean of all). Returns (nets at the
    reference context, whitened ``w`` (4, E, k), number of reference episodes)."""
    k = z.shape[2]
    n_in = pa.weights[0].shape[2] - k
    ref_tr = np.isin(eps_tr, reference_episodes) if reference_episodes is not None else None
    ref_va = np.isin(eps_va, reference_episodes) if reference_episodes is not None else None
    if ref_tr is not None and ref_va is not None and (ref_tr.any() or ref_va.any()):
        m = np.concatenate([z[:, ref_tr], z_va[:, ref_va]], axis=1).mean(axis=1)
        n_ref = int(ref_tr.sum() + ref_va.sum())
    else:
        m, n_ref = z.mean(axis=1), 0  # (4, k)
    L = np.stack(
        [
            np.linalg.cholesky(np.cov(z[i].T, ddof=0).reshape(k, k) + 1e-12 * np.eye(k))
            for i in range(N_JOINTS)
        ]
    )
    U = pa.weights[0][:, :, n_in:]
    b1 = pa.biases[0] + np.einsum("ihk,ik->ih", U, m)
    U_w = U @ L
    z_w = np.linalg.solve(L[:, None], (z - m[:, None, :])[..., None])[..., 0]
    out = replace(
        p,
        weights=(pa.weights[0][:, :, :n_in].copy(), *pa.weights[1:]),
        biases=(b1, *pa.biases[1:]),
        context_weights=U_w,
        context=np.zeros((N_JOINTS, k)),
    )
    return out, z_w, n_ref


def fit_shared_context(
    pa: NetParams,
    x: np.ndarray,
    t: np.ndarray,
    inv: np.ndarray,
    s: np.ndarray,
    A: np.ndarray,
    steps: int = 4,
    prior: float = 1e-3,
) -> np.ndarray:
    """Per-episode contexts ``s`` (E, k) shared by the four nets of an augmented net with
    fixed weights, net ``i`` at ``z_i = A[i] s`` (``A`` (4, k, k)): ``steps`` damped
    Gauss-Newton steps on the squared error of all four nets over each episode's rows,
    each kept only where it lowers that episode's error (else halved, up to 4 times)."""
    E, k = s.shape
    n_in = pa.weights[0].shape[2] - k
    onehot = (inv[None, :] == np.arange(E)[:, None]).astype(np.float64)

    def zof(ss: np.ndarray) -> np.ndarray:
        return np.einsum("ikl,el->iek", A, ss)

    def sse(ss: np.ndarray) -> np.ndarray:  # (E,)
        r = ((pa.forward(_with_z(x, zof(ss), inv)) - t) ** 2).sum(axis=(0, 2))
        return np.bincount(inv, r, minlength=E)

    cur = sse(s)
    for _ in range(steps):
        y, Jz = _ctx_sens(pa, _with_z(x, zof(s), inv), n_in)
        Js = np.einsum("inok,ikl->inol", Jz, A)  # d y_i / d s
        H = onehot @ np.einsum("inok,inol->nkl", Js, Js).reshape(len(inv), k * k)
        g = onehot @ np.einsum("inok,ino->nk", Js, y - t)
        step = -np.linalg.solve(H.reshape(E, k, k) + prior * np.eye(k), g[..., None])[..., 0]
        for _ in range(5):
            sc = s + step
            new = sse(sc)
            ok = new < cur
            s = np.where(ok[:, None], sc, s)
            cur = np.where(ok, new, cur)
            if ok.all():
                break
            step = np.where(ok[:, None], 0.0, 0.5 * step)
    return s


def _fit_lm_context_shared(
    p: NetParams,
    dtr: _Data,
    dva: _Data,
    tr_train: Transitions,
    tr_val: Transitions,
    cfg: TrainConfig,
    prog: _Progress,
    seed: int,
    reference_episodes: np.ndarray | None = None,
) -> tuple[NetParams, dict[str, Any], np.ndarray, np.ndarray, int]:
    """``[train] context_shared``: each training episode has one context for the four nets.
    Each epoch is a Levenberg-Marquardt iteration of every net's weights at the current
    contexts, then a Gauss-Newton step of the contexts over the four nets at the new
    weights (:func:`fit_shared_context`). The epoch with the lowest validation loss of the
    four nets together is kept (their weights belong to the same contexts). Returns what
    :func:`_fit_lm_context` returns (the whitened contexts equal for the four nets)."""
    k = p.n_context
    rng = np.random.default_rng(seed)
    eps_tr, inv_tr = _episode_index(tr_train)
    eps_va, inv_va = _episode_index(tr_val)
    pa = _augmented_init(p, k, rng)
    eye_k = np.broadcast_to(np.eye(k), (N_JOINTS, k, k))
    s = rng.normal(0.0, _Z_INIT, (eps_tr.size, k))
    s_va = np.zeros((eps_va.size, k))

    def zof(ss: np.ndarray) -> np.ndarray:
        return np.broadcast_to(ss, (N_JOINTS, *ss.shape))

    def loss(pp: NetParams, ss: np.ndarray, d: _Data = dtr, inv: np.ndarray = inv_tr) -> np.ndarray:
        return _mse(pp.forward(_with_z(d.x, zof(ss), inv)), d.t)

    def val_loss(pp: NetParams, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ss = fit_shared_context(pp, dva.x, dva.t, inv_va, ss, eye_k)
        return loss(pp, ss, dva, inv_va), ss

    gram, single = _lm_precision(cfg)

    def train_loss(pp: NetParams, ss: np.ndarray) -> np.ndarray:
        x = _with_z(dtr.x, zof(ss), inv_tr)
        return _mse(mlp_forward(pp.weights, pp.biases, pp.linear, x, single)[0], dtr.t)

    theta = pa.flat()
    mu = np.full(N_JOINTS, cfg.lm_mu)
    cur = train_loss(pa, s)
    best_val, s_va = val_loss(pa, s_va)
    best = (theta.copy(), s.copy(), s_va.copy())
    best_epoch = 0
    log = _Epochs(cfg, prog, cur, best_val)
    epoch = 0
    for epoch in range(1, cfg.max_epochs + 1):
        gs = gn_system(pa, _with_z(dtr.x, zof(s), inv_tr), dtr.t, gram_dtype=gram)

        def loss_of(
            th: np.ndarray, nets: np.ndarray, pa: NetParams = pa, s: np.ndarray = s
        ) -> np.ndarray:
            x = _with_z(dtr.x[nets], zof(s)[nets], inv_tr)
            y, _ = pa.forward_flat(th, x, nets, single)
            return _mse(y, dtr.t[nets])

        theta, mu, cur, improved = _lm_iteration(
            theta, mu, cur, gs.JtJ, gs.g, loss_of, factors=_lm_factors(cfg)
        )
        pa = pa.with_flat(theta)
        s = fit_shared_context(pa, dtr.x, dtr.t, inv_tr, s, eye_k, steps=1)
        cur = train_loss(pa, s)
        vl, s_va = val_loss(pa, s_va)
        better = bool(vl.sum() < best_val.sum())
        if better:
            best_val, best, best_epoch = vl, (theta.copy(), s.copy(), s_va.copy()), epoch
        if log.end(epoch, cur, vl, best_val, better, improved, mu):
            break
    pa = pa.with_flat(best[0])
    s_va = fit_shared_context(pa, dva.x, dva.t, inv_va, best[2], eye_k, steps=8)
    out, z_w, n_ref = _centre_whiten(
        p, pa, zof(best[1]), zof(s_va), eps_tr, eps_va, reference_episodes
    )
    return out, log.finish(epoch, [best_epoch] * N_JOINTS, best_val), best_val, z_w, n_ref


def _fit_context_restarts(
    model_cfg: ModelConfig,
    p: NetParams,
    dtr: _Data,
    dva: _Data,
    tr_train: Transitions,
    tr_val: Transitions,
    cfg: TrainConfig,
    prog: _Progress,
    seed: int,
    reference_episodes: np.ndarray | None = None,
) -> tuple[NetParams, dict[str, Any]]:
    """``cfg.restarts`` trainings of a context model from different initial weights and
    contexts; per net (the nets train independently) the one with the lowest validation
    loss is kept. Then the shared axes (``context_map``) of the kept nets' contexts."""
    best: tuple[NetParams, dict[str, Any], np.ndarray, np.ndarray, int] | None = None
    for r in range(cfg.restarts):
        if r:  # the initial weights of a NeuralModel built after torch.manual_seed(seed + r)
            p = initial_params(model_cfg, p.Ts, p.x_mean, p.x_std, p.y_mean, p.y_std, seed + r)
        fit_one = _fit_lm_context_shared if cfg.context_shared else _fit_lm_context
        got = fit_one(p, dtr, dva, tr_train, tr_val, cfg, prog, seed + r, reference_episodes)
        if best is None:
            best = got
            continue
        keep = got[2] < best[2]  # per net
        if cfg.context_shared:  # the four nets belong to their training's contexts
            keep = np.full(N_JOINTS, got[2].sum() < best[2].sum())
        o, n = best[0], got[0]

        def pick(a: np.ndarray, b: np.ndarray, keep: np.ndarray = keep) -> np.ndarray:
            return np.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)

        assert o.context_weights is not None and n.context_weights is not None
        merged = replace(
            o,
            weights=tuple(pick(x, y) for x, y in zip(o.weights, n.weights, strict=True)),
            biases=tuple(pick(x, y) for x, y in zip(o.biases, n.biases, strict=True)),
            context_weights=pick(o.context_weights, n.context_weights),
        )
        best = (merged, best[1], pick(best[2], got[2]), pick(best[3], got[3]), best[4])
        best[1].setdefault("restart_per_net", [0] * N_JOINTS)
        best[1]["restart_per_net"] = [
            r if kk else prev for kk, prev in zip(keep, best[1]["restart_per_net"], strict=True)
        ]
    assert best is not None
    out, hist, best_val, z_w, n_ref = best
    k = p.n_context
    E = z_w.shape[1]
    # the shared context: principal axes (through the reference, z = 0) of the episodes'
    # contexts of all four nets, scaled so that the shared context has unit spread
    Z = z_w.transpose(1, 0, 2).reshape(E, N_JOINTS * k)
    _, sv, Vt = np.linalg.svd(Z, full_matrices=False)
    A = (Vt[:k].T * (sv[:k] / np.sqrt(E))).reshape(N_JOINTS, k, k)
    trained = replace(out, context_map=A)
    eps_tr, _ = _episode_index(tr_train)
    hist.update(
        best_val_loss=best_val.tolist(),
        restarts=cfg.restarts,
        context={
            "episodes": eps_tr.tolist(),
            "z": z_w.transpose(1, 0, 2).tolist(),  # (E, 4, k), whitened
            "reference_episodes": n_ref,
            "shared_axes_explained": float((sv[:k] ** 2).sum() / (sv**2).sum()),
        },
    )
    return trained, hist


def _fit_torch(
    model: NeuralModel, dtr: _Data, dva: _Data, cfg: TrainConfig, prog: _Progress, seed: int
) -> dict[str, Any]:
    import torch

    xt = torch.as_tensor(dtr.x.transpose(1, 0, 2).copy())
    tt = torch.as_tensor(dtr.t.transpose(1, 0, 2).copy())
    xv = torch.as_tensor(dva.x.transpose(1, 0, 2).copy())
    tv = torch.as_tensor(dva.t.transpose(1, 0, 2).copy())
    params = list(model.nets.parameters())
    gen = torch.Generator().manual_seed(seed)

    def loss_on(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return ((model.forward_norm(x) - t) ** 2).mean()

    if cfg.optimizer == "adam":
        opt: torch.optim.Optimizer = torch.optim.Adam(params, lr=cfg.learning_rate)
    else:
        opt = torch.optim.LBFGS(
            params, lr=1.0, max_iter=20, history_size=20, line_search_fn="strong_wolfe"
        )
    best = float("inf")
    best_state = {k: v.clone() for k, v in model.nets.state_dict().items()}
    best_epoch, stale, epoch = 0, 0, 0
    hist: dict[str, Any] = {"train_loss": [], "val_loss": []}
    n = xt.shape[0]
    for epoch in range(1, cfg.max_epochs + 1):
        if cfg.optimizer == "adam":
            perm = torch.randperm(n, generator=gen)
            for s in range(0, n, cfg.batch_size):
                idx = perm[s : s + cfg.batch_size]
                opt.zero_grad()
                loss_on(xt[idx], tt[idx]).backward()
                opt.step()
        else:

            def closure() -> torch.Tensor:
                opt.zero_grad()
                lo = loss_on(xt, tt)
                lo.backward()
                return lo

            opt.step(closure)  # type: ignore[arg-type]  # LBFGS takes a closure returning the loss tensor
        with torch.no_grad():
            tl = float(loss_on(xt, tt))
            vl = float(loss_on(xv, tv))
        if not np.isfinite(tl):
            break
        hist["train_loss"].append(tl)
        hist["val_loss"].append(vl)
        prog.update(epoch, tl, vl)
        if vl < best:
            best, best_epoch, stale = vl, epoch, 0
            best_state = {k: v.clone() for k, v in model.nets.state_dict().items()}
        else:
            stale += 1
            if stale >= cfg.patience:
                break
    model.nets.load_state_dict(best_state)
    hist.update(
        epochs=epoch,
        best_epoch=best_epoch,
        stopped_early=epoch < cfg.max_epochs,
        best_val_loss=best,
    )
    return hist


def _rmse(err: np.ndarray) -> list[float]:
    return np.sqrt((err**2).mean(axis=0)).tolist()


def evaluate(p: NetParams, tr: Transitions, horizon: int = 5) -> dict[str, Any]:
    """Held-out metrics per joint [rad]: one-step and ``horizon``-step recursive RMSE of the
    model and of the baselines ``hold`` (q stays put) and ``velocity`` (q moves with the last dq)."""
    Ts = p.Ts
    qn, _ = p.predict(tr.q, tr.dq, tr.V)
    out: dict[str, Any] = {
        "n_samples": len(tr),
        "one_step_rmse": {
            "model": _rmse(qn - tr.q_next),
            "hold": _rmse(tr.q - tr.q_next),
            "velocity": _rmse(tr.q + Ts * tr.dq - tr.q_next),
        },
    }
    # starts s with rows s..s+horizon-1 consecutive steps of one episode
    n = len(tr)
    if n >= horizon:
        starts = np.arange(n - horizon + 1)
        ok = np.ones(starts.size, dtype=bool)
        for j in range(1, horizon):
            ok &= (tr.episode[starts + j] == tr.episode[starts]) & (
                tr.k[starts + j] == tr.k[starts] + j
            )
        starts = starts[ok]
    else:
        starts = np.zeros(0, dtype=int)
    if starts.size:
        q, dq = tr.q[starts], tr.dq[starts]
        for j in range(horizon):
            q, dq = p.predict(q, dq, tr.V[starts + j])
        target = tr.q_next[starts + horizon - 1]
        out[f"{horizon}_step_rmse"] = {
            "model": _rmse(q - target),
            "hold": _rmse(tr.q[starts] - target),
            "velocity": _rmse(tr.q[starts] + horizon * Ts * tr.dq[starts] - target),
        }
        out[f"{horizon}_step_windows"] = int(starts.size)
    return out


def evaluate_context(p: NetParams, tr: Transitions, horizon: int = 5) -> dict[str, Any]:
    """:func:`evaluate` for a context model: each held-out episode at its own context, fitted
    to the whole episode (weights fixed), RMSEs pooled over the episodes; also the metrics
    at the average training plant (``z = 0``) under ``"at_mean_context"``."""
    assert p.context_weights is not None
    n_in = p.weights[0].shape[2]
    pa = replace(
        p,
        weights=(np.concatenate([p.weights[0], p.context_weights], axis=2), *p.weights[1:]),
        context_weights=None,
        context=None,
    )
    eps, inv = _episode_index(tr)
    d = _data(p, tr)
    z = fit_context(pa, d.x, d.t, inv, np.zeros((N_JOINTS, eps.size, p.n_context)), n_in, steps=8)
    out: dict[str, Any] = {"n_samples": len(tr), **_at_contexts(p, tr, inv, z, horizon)}
    out["context_fitted_per_episode"] = z.transpose(1, 0, 2).tolist()
    if p.context_map is not None:
        A = p.context_map
        s = fit_shared_context(pa, d.x, d.t, inv, np.zeros((eps.size, A.shape[2])), A, steps=8)
        out["at_shared_context"] = _at_contexts(p, tr, inv, np.einsum("ikl,el->iek", A, s), horizon)
        out["at_shared_context"]["context_fitted_per_episode"] = s.tolist()
    out["at_mean_context"] = evaluate(p, tr, horizon)
    return out


def _at_contexts(
    p: NetParams, tr: Transitions, inv: np.ndarray, z: np.ndarray, horizon: int
) -> dict[str, Any]:
    """:func:`evaluate`'s metrics with episode ``e`` (rows ``inv == e``) at the context
    ``z[:, e]`` (z: (4, E, k)), pooled over the episodes."""
    parts = [
        evaluate(p.with_context(z[:, e]), tr.select(inv == e), horizon) for e in range(z.shape[1])
    ]

    def pool(key: str, sub: str) -> list[float]:
        num = sum(np.square(m[key][sub]) * m["n_samples"] for m in parts if key in m)
        den = sum(m["n_samples"] for m in parts if key in m)
        return np.sqrt(np.asarray(num) / den).tolist()

    out: dict[str, Any] = {}
    for key in ("one_step_rmse", f"{horizon}_step_rmse"):
        if any(key in m for m in parts):
            out[key] = {sub: pool(key, sub) for sub in ("model", "hold", "velocity")}
    out[f"{horizon}_step_windows"] = int(sum(m.get(f"{horizon}_step_windows", 0) for m in parts))
    return out


def train(
    dataset_path: str | Path,
    workflow: Workflow,
    out: str | Path,
    seed: int | None = None,
    force: bool = False,
    onnx: bool = False,
    quiet: bool = False,
) -> Path:
    """Train the model of ``workflow`` on ``dataset_path`` and write the artefact directory ``out``.

    ``seed`` defaults to the workflow's ``seed``. Returns ``out``. Raises :class:`NmpcError`
    for an unusable dataset or an existing ``out`` without ``force``.
    """
    check_output(out, force, kind="dir", inputs=[dataset_path])
    seed = resolve_seed(workflow, seed)
    t0 = time.perf_counter()
    tr, sha, dropped = load_transitions(dataset_path)
    check_dataset_fits(dataset_path, tr, workflow)
    box = joint_box(dataset_path)
    m_train, m_val = split_by_episode(tr, workflow.train.val_fraction, seed)
    tr_train, tr_val = tr.select(m_train), tr.select(m_val)
    if len(tr_train) < 2:
        raise TrainError(f"dataset {dataset_path}: only {len(tr_train)} training rows")
    # the initial weights of NeuralModel after torch.manual_seed(seed), without torch
    x_mean, x_std, y_mean, y_std = fit_normalisation(tr_train, workflow.model)
    p0 = initial_params(workflow.model, workflow.Ts, x_mean, x_std, y_mean, y_std, seed=seed)
    p, hist = fit_params(
        p0,
        workflow.model,
        tr_train,
        tr_val,
        workflow.train,
        seed=seed,
        quiet=quiet,
        reference_episodes=nominal_episodes(dataset_path),
    )
    metrics = evaluate_context(p, tr_val) if workflow.model.context else evaluate(p, tr_val)
    meta = {
        "train_config": workflow.train.model_dump(mode="json"),
        "workflow": workflow.to_dict(),
        "workflow_sha256": section_hash(workflow.model, workflow.train, workflow.Ts),
        "seed": seed,
        "package_version": __version__,
        "dataset": {
            "path": str(dataset_path),
            "sha256": sha,
            "content_sha256": content_sha256(dataset_path),
            "rows": len(tr) + dropped,
            "dropped_nonfinite_rows": dropped,
            "train_rows": len(tr_train),
            "val_rows": len(tr_val),
            "val_episodes": np.unique(tr_val.episode).tolist(),
        },
        "joint_box_deg": box,
        "history": hist,
        "metrics": metrics,
        "train_time_s": time.perf_counter() - t0,
    }
    return save_params(p, workflow.model, out, meta, force=force, onnx=onnx)
