"""Float64 numpy inference for the four per-joint nets: the NMPC's hot path.

The four nets are stacked along a leading joint axis (``(4, out, in)`` weight
arrays), so one step of all four is a handful of array operations; the
normalisation is folded into the first and last layers. :class:`FastPredictor`
implements the ``Predictor`` protocol of ``docs/architecture.md``: a recursive
``Np``-step rollout and its exact Jacobians with respect to the input sequence
``V`` (and, on request, the initial state), by forward-mode propagation.

:class:`NetParams` is the same set of weights in normalised units, with the
batched per-sample parameter Jacobian that the Levenberg-Marquardt trainer and
the online learner use.

Input layouts of net ``i`` (0-based joint index, :data:`INPUT_LAYOUTS`):
``"paper"`` ``[V_i, q1..q4, dq1..dq4]`` (9 values: the net sees its own joint's
voltage only) and ``"all_voltages"`` ``[V1..V4, q1..q4, dq1..dq4]`` (12 values:
with a heavy payload the joints couple and ``q_i(k+1)`` depends on every
voltage). V in volts, q in rad, dq in rad/s. Output: ``q_i(k+1)`` [rad]
(or its increment ``q_i(k+1) - q_i(k)`` when ``increment``), followed by
``dq_i(k+1)`` [rad/s] (or its increment) when ``predict_velocity``.

An optional linear term (``NetParams.linear``, normalised units) adds
``c_i x`` to the outputs of net ``i``: the raw-regressor part of the recursive
least-squares rule of :mod:`nmpc.controller.learner`. It is folded into the
fast path (numpy and compiled) like the first layer.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from types import ModuleType

import numpy as np

from nmpc import NmpcError

__all__ = [
    "N_JOINTS",
    "N_INPUTS",
    "INPUT_LAYOUT",
    "INPUT_LAYOUTS",
    "input_layout",
    "NetParams",
    "FastPredictor",
]

_KERNELS: ModuleType | None | bool = False  # False: not looked up yet


def _kernels() -> ModuleType | None:
    """The compiled kernels (:mod:`nmpc.controller._kernels`), imported on first use; None
    when numba is not installed or ``NMPC_NO_NUMBA`` is set (non-empty, not ``0``)."""
    global _KERNELS
    if _KERNELS is False:
        flag = os.environ.get("NMPC_NO_NUMBA", "")
        if flag and flag != "0":
            _KERNELS = None
        else:
            try:
                from nmpc.controller import _kernels

                _KERNELS = _kernels
            except ImportError:
                _KERNELS = None
    return _KERNELS if isinstance(_KERNELS, ModuleType) else None


N_JOINTS = 4


def mlp_forward(
    weights: tuple[np.ndarray, ...] | list[np.ndarray],
    biases: tuple[np.ndarray, ...] | list[np.ndarray],
    linear: np.ndarray | None,
    x: np.ndarray,
    single_tanh: bool = False,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Stacked tanh MLPs: layer weights (k, out_l, in_l), biases (k, out_l), an optional
    linear map of the inputs (k, n_out, n_in) added to the outputs, inputs ``x`` (k, N,
    n_in). Returns the outputs (k, N, n_out) and the inputs of every layer [x, tanh(...),
    ...]. ``single_tanh``: tanh in single precision (numpy's is vectorised there, about 3x
    faster; relative error about 1e-7), the rest in double."""
    acts = [x]
    a = x
    last = len(weights) - 1
    for li, (w, b) in enumerate(zip(weights, biases, strict=True)):
        a = a @ w.transpose(0, 2, 1)
        a += b[:, None, :]
        if li < last:
            if single_tanh:
                a32 = a.astype(np.float32)
                a[...] = np.tanh(a32, out=a32)
            else:
                np.tanh(a, out=a)
            acts.append(a)
    if linear is not None:
        a = a + x @ linear.transpose(0, 2, 1)
    return a, acts


_STATE = ("q1", "q2", "q3", "q4", "dq1", "dq2", "dq3", "dq4")
INPUT_LAYOUTS: dict[str, tuple[str, ...]] = {
    "paper": ("V_i", *_STATE),
    "all_voltages": ("V1", "V2", "V3", "V4", *_STATE),
}
"""Inputs of net ``i`` in order, per ``[model] inputs``; ``V_i`` is the voltage of that
net's own joint."""
INPUT_LAYOUT = INPUT_LAYOUTS["paper"]
"""The paper's layout (the default)."""
N_INPUTS = len(INPUT_LAYOUT)
"""Inputs per net in the paper's layout."""


def input_layout(name: str) -> tuple[str, ...]:
    """The input names of the layout ``name`` (``"paper"`` or ``"all_voltages"``)."""
    try:
        return INPUT_LAYOUTS[name]
    except KeyError:
        raise NmpcError(
            f"unknown input layout {name!r} (known: {', '.join(INPUT_LAYOUTS)})"
        ) from None


def _n_volt(inputs: str) -> int:
    return 4 if inputs == "all_voltages" else 1


def _fold_u(w: np.ndarray, inputs: str, d_scale: float) -> np.ndarray:
    """Physical-input weights (4, R, n_in) of the layout ``inputs`` -> (4, R, 12) over
    ``u[:12] = [q, d, V]`` (``dq = d * d_scale``): joint ``i``'s own voltage column for
    the paper layout, all four for ``all_voltages``."""
    nv = _n_volt(inputs)
    out = np.zeros((w.shape[0], w.shape[1], 12))
    out[:, :, 0:4] = w[:, :, nv : nv + 4]
    out[:, :, 4:8] = w[:, :, nv + 4 : nv + 8] * d_scale
    if nv == 4:
        out[:, :, 8:12] = w[:, :, 0:4]
    else:
        for i in range(w.shape[0]):
            out[i, :, 8 + i] = w[i, :, 0]
    return out


@dataclass(frozen=True)
class NetParams:
    """The four nets' weights, stacked, in normalised units, plus normalisation.

    Attributes
    ----------
    weights : tuple of (4, out_l, in_l) arrays
        Layer weights; the last layer is linear, the others are followed by tanh.
    biases : tuple of (4, out_l) arrays
    x_mean, x_std : (4, n_in) arrays
        Input normalisation of each net (physical units of the layout ``inputs``).
    y_mean, y_std : (4, n_out) arrays
        Target normalisation (rad for q, rad/s for dq).
    Ts : float
        Sampling time [s].
    increment : bool
        Targets are increments ``s(k+1) - s(k)``.
    predict_velocity : bool
        Each net has a second output ``dq_i(k+1)``.
    layout : str
        Input layout (``[model] inputs``), a key of :data:`INPUT_LAYOUTS`.
    linear : (4, n_out, n_in) array or None
        Extra linear map of the normalised inputs added to the normalised outputs
        (not part of :meth:`flat`; None: no such term).
    context_weights : (4, width_1, k) array or None
        Weights ``U`` of the ``k`` latent context inputs of a context model
        (``[model] context``) into the first layer; None: no context.
    context_map : (4, k, k) array or None
        The training plants' main directions in the contexts of the four nets:
        ``z_i = context_map[i] s`` for a context ``s`` (k,) shared by the nets (the
        principal axes of the training episodes' contexts, scaled to unit spread of ``s``).
    context : (4, k) array or None
        The current context ``z`` of each net. It is already folded into the first-layer
        biases (``biases[0] = b1 + U z``), so every consumer of the weights sees the net
        at this context; :meth:`with_context` moves it.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray
    Ts: float
    increment: bool = True
    predict_velocity: bool = False
    layout: str = "paper"
    linear: np.ndarray | None = None
    context_weights: np.ndarray | None = None
    context_map: np.ndarray | None = None
    context: np.ndarray | None = None

    @property
    def n_context(self) -> int:
        """Latent context dimensions per net (0: not a context model)."""
        return 0 if self.context_weights is None else int(self.context_weights.shape[2])

    def with_context(self, z: np.ndarray) -> NetParams:
        """A copy at the context ``z`` (4, k): the first-layer biases move by ``U (z - z_now)``."""
        U = self.context_weights
        if U is None:
            raise NmpcError("these nets have no context inputs ([model] context = 0)")
        z = np.asarray(z, dtype=np.float64).reshape(N_JOINTS, U.shape[2])
        z_now = self.context if self.context is not None else np.zeros_like(z)
        b1 = self.biases[0] + np.einsum("ihk,ik->ih", U, z - z_now)
        return replace(self, biases=(b1, *self.biases[1:]), context=z.copy())

    def context_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (4, N, n_out) and their Jacobian (4, N, n_out, k) w.r.t. the context."""
        U = self.context_weights
        if U is None:
            raise NmpcError("these nets have no context inputs ([model] context = 0)")
        y, acts = self._forward_acts(x)
        no = y.shape[2]
        # d y / d (first-layer pre-activation), back through the layers: (4, N, O, width_1)
        delta = np.broadcast_to(np.eye(no), (N_JOINTS, y.shape[1], no, no))
        for li in range(len(self.weights) - 1, 0, -1):
            delta = (delta @ self.weights[li][:, None]) * (1.0 - acts[li] ** 2)[:, :, None, :]
        return y, delta @ U[:, None]

    @property
    def n_out(self) -> int:
        return 2 if self.predict_velocity else 1

    @property
    def n_in(self) -> int:
        """Inputs per net."""
        return len(input_layout(self.layout))

    @property
    def n_params(self) -> int:
        """Parameters per net."""
        return int(
            sum(
                w.shape[1] * w.shape[2] + b.shape[1]
                for w, b in zip(self.weights, self.biases, strict=True)
            )
        )

    # -- parameter vector ------------------------------------------------------
    def flat(self) -> np.ndarray:
        """(4, P) parameters per net: ``[W1, b1, W2, b2, ...]`` row-major (torch order)."""
        parts = []
        for w, b in zip(self.weights, self.biases, strict=True):
            parts += [w.reshape(N_JOINTS, -1), b]
        return np.concatenate(parts, axis=1)

    def with_flat(self, theta: np.ndarray) -> NetParams:
        """A copy with the parameters ``theta`` (4, P)."""
        theta = np.asarray(theta, dtype=np.float64)
        ws, bs, o = [], [], 0
        for w, b in zip(self.weights, self.biases, strict=True):
            n = w.shape[1] * w.shape[2]
            ws.append(theta[:, o : o + n].reshape(w.shape).copy())
            o += n
            bs.append(theta[:, o : o + b.shape[1]].copy())
            o += b.shape[1]
        return replace(self, weights=tuple(ws), biases=tuple(bs))

    # -- data in normalised units ---------------------------------------------
    def inputs(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Normalised inputs (4, N, n_in) from physical (N, 4) arrays."""
        q, dq, V = (np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (q, dq, V))
        n = q.shape[0]
        nv = _n_volt(self.layout)
        x = np.empty((N_JOINTS, n, nv + 8))
        if nv == 4:
            x[:, :, 0:4] = V[None]
        else:
            x[:, :, 0] = V.T
        x[:, :, nv : nv + 4] = q[None]
        x[:, :, nv + 4 : nv + 8] = dq[None]
        return (x - self.x_mean[:, None, :]) / self.x_std[:, None, :]

    def raw_targets(
        self, q: np.ndarray, dq: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray
    ) -> np.ndarray:
        """Physical targets (4, N, n_out) for samples (N, 4)."""
        q, dq, q_next, dq_next = (
            np.atleast_2d(np.asarray(a, dtype=np.float64)) for a in (q, dq, q_next, dq_next)
        )
        cols = [q_next - q if self.increment else q_next]
        if self.predict_velocity:
            cols.append(dq_next - dq if self.increment else dq_next)
        return np.stack(cols, axis=-1).transpose(1, 0, 2)

    def targets(
        self, q: np.ndarray, dq: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray
    ) -> np.ndarray:
        """Normalised targets (4, N, n_out)."""
        t = self.raw_targets(q, dq, q_next, dq_next)
        return (t - self.y_mean[:, None, :]) / self.y_std[:, None, :]

    def sample(
        self, q: np.ndarray, dq: np.ndarray, V: np.ndarray, q_next: np.ndarray, dq_next: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`inputs` and :meth:`targets` of one transition ((4,) arrays, SI): the
        normalised inputs (4, n_in) and targets (4, n_out), with a few array operations
        (the online learner's per-step path)."""
        q, dq, V, q_next, dq_next = (
            np.asarray(a, dtype=np.float64).reshape(N_JOINTS) for a in (q, dq, V, q_next, dq_next)
        )
        nv = _n_volt(self.layout)
        x = np.empty((N_JOINTS, nv + 8))
        x[:, nv : nv + 4] = q
        x[:, nv + 4 :] = dq
        if nv == 4:
            x[:, :4] = V
        else:
            x[:, 0] = V
        y = np.empty((N_JOINTS, self.n_out))
        y[:, 0] = q_next - q if self.increment else q_next
        if self.predict_velocity:
            y[:, 1] = dq_next - dq if self.increment else dq_next
        return (x - self.x_mean) / self.x_std, (y - self.y_mean) / self.y_std

    def forward(self, x: np.ndarray) -> np.ndarray:
        """Normalised outputs (4, N, n_out) for normalised inputs ``x`` (4, N, n_in)."""
        return self._forward_acts(x)[0]

    def _forward_acts(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Outputs (4, N, n_out) and the inputs of every layer [x, tanh(...), ...]."""
        return mlp_forward(self.weights, self.biases, self.linear, x)

    def forward_flat(
        self,
        theta: np.ndarray,
        x: np.ndarray,
        nets: np.ndarray | None = None,
        single_tanh: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (k, N, n_out) and last hidden activations (k, N, width) of the nets
        ``nets`` (k indices; None: all four) with the parameters ``theta`` (k, P) (the order
        of :meth:`flat`) on their normalised inputs ``x`` (k, N, n_in), without building
        a copy of the four nets (the Levenberg-Marquardt trials of a few nets);
        ``single_tanh`` as in :func:`mlp_forward`."""
        idx = np.arange(N_JOINTS) if nets is None else np.asarray(nets)
        ws, bs, o = [], [], 0
        for w, b in zip(self.weights, self.biases, strict=True):
            n = w.shape[1] * w.shape[2]
            ws.append(theta[:, o : o + n].reshape(idx.size, *w.shape[1:]))
            o += n
            bs.append(theta[:, o : o + b.shape[1]])
            o += b.shape[1]
        lin = None if self.linear is None else self.linear[idx]
        y, acts = mlp_forward(ws, bs, lin, x, single_tanh)
        return y, acts[-1]

    def features(self, x: np.ndarray) -> np.ndarray:
        """Inputs (4, N, width) of the linear output layer (the last hidden activations)."""
        return self._forward_acts(x)[1][-1]

    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (4, N, n_out) and their exact Jacobian (4, N, n_out, P) w.r.t. :meth:`flat`."""
        y, acts = self._forward_acts(x)
        last = len(self.weights) - 1
        nj, n, no = y.shape
        blocks: list[np.ndarray] = []
        # delta: d y[o] / d (pre-activation of the current layer), (4, N, O, width)
        delta = np.broadcast_to(np.eye(no), (nj, n, no, no))
        for li in range(last, -1, -1):
            a_in = acts[li]
            gw = delta[..., :, None] * a_in[:, :, None, None, :]
            blocks.append(delta.copy())
            blocks.append(gw.reshape(nj, n, no, -1))
            if li > 0:
                delta = (delta @ self.weights[li][:, None]) * (1.0 - acts[li] ** 2)[:, :, None, :]
        return y, np.concatenate(blocks[::-1], axis=-1)

    def loss_grad(self, x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-net mean squared error (4,) on (x, t) and its gradient (4, P) w.r.t. :meth:`flat` (backprop)."""
        a, acts = self._forward_acts(x)
        last = len(self.weights) - 1
        e = a - t
        n = e.shape[1] * e.shape[2]
        loss = (e * e).sum(axis=(1, 2)) / n
        delta = e * (2.0 / n)  # (4, N, out)
        blocks: list[np.ndarray] = []
        for li in range(last, -1, -1):
            blocks.append(delta.sum(axis=1))
            blocks.append((delta.transpose(0, 2, 1) @ acts[li]).reshape(N_JOINTS, -1))
            if li > 0:
                delta = (delta @ self.weights[li]) * (1.0 - acts[li] ** 2)
        return loss, np.concatenate(blocks[::-1], axis=1)

    def predict(
        self, q: np.ndarray, dq: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One step in physical units: (N, 4) -> q_next, dq_next (N, 4)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        dq = np.atleast_2d(np.asarray(dq, dtype=np.float64))
        y = self.forward(self.inputs(q, dq, V)) * self.y_std[:, None, :] + self.y_mean[:, None, :]
        qn = y[:, :, 0].T + (q if self.increment else 0.0)
        if self.predict_velocity:
            dqn = y[:, :, 1].T + (dq if self.increment else 0.0)
        else:
            dqn = (qn - q) / self.Ts
        return qn, dqn


_STATE_UPDATE: dict[tuple[bool, bool], tuple[np.ndarray, np.ndarray]] = {}


def _state_update(vel: bool, increment: bool) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the internal state update ``s' = A s + B y`` (shared: do not modify)."""
    key = (bool(vel), bool(increment))
    if key not in _STATE_UPDATE:
        I4, Z4 = np.eye(4), np.zeros((4, 4))
        if vel:
            A = np.eye(8) if increment else np.zeros((8, 8))
            B = np.eye(8)
        elif increment:
            A = np.block([[I4, Z4], [Z4, Z4]])
            B = np.vstack([I4, I4])
        else:
            A = np.block([[Z4, Z4], [-I4, Z4]])
            B = np.vstack([I4, I4])
        _STATE_UPDATE[key] = (np.ascontiguousarray(A), np.ascontiguousarray(B))
    return _STATE_UPDATE[key]


def _block_diag(w: np.ndarray) -> np.ndarray:
    """(4, o, i) stacked weights -> (4 o, 4 i) block-diagonal matrix."""
    nj, o, i = w.shape
    out = np.zeros((nj * o, nj * i))
    for j in range(nj):
        out[j * o : (j + 1) * o, j * i : (j + 1) * i] = w[j]
    return out


class FastPredictor:
    """Recursive multi-step prediction with exact Jacobians, numpy float64.

    Internally the state is ``s = [q, d]`` with ``d = q(k) - q(k-1)`` (the step
    increment, ``dq0 * Ts`` at the start) when the nets predict positions only,
    or ``d = dq`` when they also predict velocity. The first layer of all four
    nets acts on ``u = [s, V, 1]`` as one (4 H, 13) matrix.

    With one hidden layer (the default architecture) and numba installed,
    :meth:`rollout` and :meth:`rollout_jac` run a compiled kernel
    (:mod:`nmpc.controller._kernels`, same results to rounding); other
    architectures use the numpy code.

    Parameters
    ----------
    params : NetParams
        The weights; :meth:`set_params` swaps them (the online learner does).
    """

    _wa: np.ndarray  # first layer on u = [s, V, 1] and its transpose, set by set_params
    _waT: np.ndarray
    _w1_mean: np.ndarray  # first-layer weights (physical) times the input means, (4, H)
    _wo_c: np.ndarray | None  # output weights as the kernels take them (cached)

    def __init__(self, params: NetParams) -> None:
        self.set_params(params)

    @property
    def Ts(self) -> float:
        """Sampling time [s]."""
        return self._p.Ts

    @property
    def params(self) -> NetParams:
        return self._p

    @property
    def kernel_params(self) -> tuple | None:
        """Arguments of the compiled kernels for the current weights (one hidden layer),
        or None (other architectures: the numpy path)."""
        return self._kernel_params

    def set_params(self, p: NetParams) -> None:
        """Use new weights (folds the normalisation again; a few microseconds). The fold of
        the first layer is reused when its arrays and the normalisation are the same objects
        as before (the output-layer rules of the online learner change only the last layer),
        only its bias column is refolded when just the first-layer biases are new (the
        context filter's step), and the output layer's fold is reused when its arrays are the
        same objects (only its bias is refolded when just the output biases are new: the
        learner's bias rule)."""
        nj = N_JOINTS
        if p.x_mean.shape != (nj, p.n_in) or p.weights[0].shape[2] != p.n_in:
            raise NmpcError(
                f"weights do not fit the input layout {p.layout!r} ({p.n_in} inputs per net)"
            )
        prev = getattr(self, "_p", None)
        vel = p.predict_velocity
        d_scale = 1.0 if vel else 1.0 / p.Ts  # d -> dq
        same_w1 = (
            prev is not None
            and p.weights[0] is prev.weights[0]
            and p.x_mean is prev.x_mean
            and p.x_std is prev.x_std
            and (p.Ts, vel, p.layout) == (prev.Ts, prev.predict_velocity, prev.layout)
        )
        if same_w1 and prev is not None and p.biases[0] is prev.biases[0]:
            wa, waT = self._wa, self._waT
        elif same_w1:  # only the first-layer biases moved (the context filter's step)
            b1 = p.biases[0] - self._w1_mean
            wa = self._wa.copy()
            wa[:, 12] = b1.reshape(-1)
            waT = self._waT.copy()
            waT[12] = wa[:, 12]
        else:
            w1 = p.weights[0] / p.x_std[:, None, :]  # physical inputs
            self._w1_mean = np.einsum("ihk,ik->ih", w1, p.x_mean)
            b1 = p.biases[0] - self._w1_mean
            h = w1.shape[1]
            wa = np.zeros((nj * h, 13))
            wa[:, :12] = _fold_u(w1, p.layout, d_scale).reshape(nj * h, 12)
            wa[:, 12] = b1.reshape(-1)
            waT = np.ascontiguousarray(wa.T)
        same_out_weights = (  # the output layer but its biases
            same_w1
            and prev is not None
            and len(p.weights) == 2
            and p.weights[-1] is prev.weights[-1]
            and p.linear is prev.linear
            and p.y_mean is prev.y_mean
            and p.y_std is prev.y_std
        )
        same_out = same_out_weights and prev is not None and p.biases[-1] is prev.biases[-1]
        self._p = p
        self._wa, self._waT = wa, waT
        self._hidden = [
            (_block_diag(w), b.reshape(-1))
            for w, b in zip(p.weights[1:-1], p.biases[1:-1], strict=True)
        ]
        no = p.n_out
        if same_out:
            pass  # only the first layer moved (the context filter)
        elif same_out_weights:  # only the output biases moved (the learner's bias rule)
            bo = p.biases[-1] * p.y_std + p.y_mean
            self._bo = np.ascontiguousarray(bo.T.reshape(-1))
        else:
            self._wo_c = None
            self._wl = self._fold_out(p, d_scale)
        wl = self._wl
        # next internal state s' = A s + B y
        A, B = _state_update(vel, p.increment)
        self._A, self._B = A, B
        self._simple = (not vel) and p.increment
        # compact arguments of the compiled kernels (one hidden layer only): output row r
        # reads the hidden block of joint r % 4
        self._kernel_params = None
        if len(p.weights) == 2:
            if self._wo_c is None:
                wo = self._wo_stacked
                self._wo_c = np.ascontiguousarray(wo.transpose(1, 0, 2).reshape(no * nj, -1))
            wo_c = self._wo_c
            mode = np.array([int(self._simple), int(vel)], dtype=np.int64)
            self._kernel_params = (waT, wa, wo_c, self._bo, A, B, mode, float(p.Ts), wl)

    def _fold_out(self, p: NetParams, d_scale: float) -> np.ndarray:
        """The output layer in physical units (sets ``_wo``, ``_bo``, ``_wo_stacked``
        (4, O, H), ``_has_linear``); returns the linear term's weights (4 O, 13)."""
        nj = N_JOINTS
        wo = p.weights[-1] * p.y_std[:, :, None]  # (4, O, H)
        bo = p.biases[-1] * p.y_std + p.y_mean  # (4, O)
        no = p.n_out
        hl = wo.shape[2]
        # output rows ordered [q-part of joints 1..4, dq-part of joints 1..4]
        wo_bd = np.zeros((no, nj, nj, hl))
        ar = np.arange(nj)
        wo_bd[:, ar, ar, :] = wo.transpose(1, 0, 2)
        self._wo = wo_bd.reshape(no * nj, nj * hl)
        self._bo = np.ascontiguousarray(bo.T.reshape(-1))
        self._wo_stacked = wo
        # the linear term: y += wl u, rows ordered as the outputs
        wl = np.zeros((no * nj, 13))
        self._has_linear = p.linear is not None
        if p.linear is not None:
            if p.linear.shape != (nj, no, p.n_in):
                raise NmpcError(
                    f"linear term: expected shape {(nj, no, p.n_in)}, got {p.linear.shape}"
                )
            wl_p = p.linear * p.y_std[:, :, None] / p.x_std[:, None, :]  # physical inputs
            bl = -np.einsum("iok,ik->io", wl_p, p.x_mean)
            f = _fold_u(wl_p, p.layout, d_scale)  # (4, O, 12)
            wl[:, :12] = f.transpose(1, 0, 2).reshape(no * nj, 12)
            wl[:, 12] = bl.T.reshape(-1)
        return wl

    def _check(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        V = np.asarray(V, dtype=np.float64)
        if V.ndim != 2 or V.shape[1] != N_JOINTS or V.shape[0] < 1:
            raise NmpcError(f"V must have shape (Np, 4), got {V.shape}")
        q0 = np.asarray(q0, dtype=np.float64).reshape(N_JOINTS)
        dq0 = np.asarray(dq0, dtype=np.float64).reshape(N_JOINTS)
        s0 = np.empty(8)
        s0[:4] = q0
        s0[4:] = dq0 if self._p.predict_velocity else dq0 * self._p.Ts
        return s0, V

    def step(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step for a batch: q, dq, V (N, 4) -> q_next, dq_next (N, 4) [rad, rad/s]."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        dq = np.atleast_2d(np.asarray(dq, dtype=np.float64))
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        n = q.shape[0]
        d = dq if self._p.predict_velocity else dq * self._p.Ts
        u = np.concatenate([q, d, V, np.ones((n, 1))], axis=1)
        a = np.tanh(u @ self._wa.T)
        for w, b in self._hidden:
            a = np.tanh(a @ w.T + b)
        y = a @ self._wo.T + self._bo
        if self._has_linear:
            y = y + u @ self._wl.T
        s = np.concatenate([q, d], axis=1) @ self._A.T + y @ self._B.T
        qn = s[:, :4]
        dqn = s[:, 4:] if self._p.predict_velocity else s[:, 4:] / self._p.Ts
        return qn, dqn

    def rollout(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted q (Np, 4) [rad] and dq (Np, 4) [rad/s] at k+1..k+Np for inputs V (Np, 4) [V]."""
        s, V = self._check(q0, dq0, V)
        k = _kernels() if self._kernel_params is not None else None
        if k is not None:
            return self._rollout_kernel(k, q0, dq0, V, False)
        return self._rollout_numpy(s, V)

    def _rollout_kernel(
        self, k: ModuleType, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray, jac: bool
    ):
        assert self._kernel_params is not None
        waT, wa, wo, bo, A, B, mode, Ts, wl = self._kernel_params
        npred = V.shape[0]
        q, dq = np.empty((npred, 4)), np.empty((npred, 4))
        shape = (npred, 4, 4 * npred) if jac else (1, 4, 4 * npred)
        dq_du, ddq_du = np.empty(shape), np.empty(shape)
        work = np.empty(k.work_size(npred, npred, 0, wa.shape[0], wo.shape[0]))
        k.rollout(
            np.ascontiguousarray(q0, dtype=np.float64).reshape(4),
            np.ascontiguousarray(dq0, dtype=np.float64).reshape(4),
            np.ascontiguousarray(V).reshape(-1),
            waT,
            wa,
            wo,
            bo,
            wl,
            A,
            B,
            mode,
            npred,
            Ts,
            npred,
            jac,
            q,
            dq,
            dq_du,
            ddq_du,
            work,
        )
        if not jac:
            return q, dq
        return q, dq, dq_du.reshape(npred, 4, npred, 4), ddq_du.reshape(npred, 4, npred, 4)

    def _rollout_numpy(self, s: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        npred = V.shape[0]
        S = np.empty((npred, 8))
        u = np.empty(13)
        u[12] = 1.0
        wa, wo, bo, A, B = self._wa, self._wo, self._bo, self._A, self._B
        for j in range(npred):
            u[:8] = s
            u[8:12] = V[j]
            a = np.tanh(wa @ u)
            for w, b in self._hidden:
                a = np.tanh(w @ a + b)
            y = wo @ a + bo
            if self._has_linear:
                y = y + self._wl @ u
            if self._simple:
                s = s.copy()
                s[:4] += y
                s[4:] = y
            else:
                s = A @ s + B @ y
            S[j] = s
        return self._out(S)

    def rollout_curvature(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray, g_q: np.ndarray
    ) -> np.ndarray:
        """The rollout's own curvature, ``Σ_j Σ_r c_jr ∇²_V y_jr`` (4 Np, 4 Np) in the inputs
        ``V`` (Np, 4), for a cost whose gradient in the predicted postures is ``g_q`` (Np, 4)
        (``c_j = d cost / d y_j``, the adjoint of the state update; see
        :func:`nmpc.controller._kernels.exact_hessian`). One hidden layer only."""
        if self._hidden:
            raise NmpcError("the rollout curvature needs one-hidden-layer nets")
        s, V = self._check(q0, dq0, V)
        npred = V.shape[0]
        n = 4 * npred
        wa, wo, A, B = self._wa, self._wo, self._A, self._B
        wa12 = wa[:, :12]
        T = np.zeros((12, n))  # d [s_j, V_j] / d V
        u = np.empty(13)
        u[12] = 1.0
        steps = []
        for j in range(npred):
            u[:8] = s
            u[8:12] = V[j]
            a = np.tanh(wa @ u)
            T[8:12] = 0.0
            T[8:12, 4 * j : 4 * j + 4] = np.eye(4)
            Gy = wo @ ((1.0 - a * a)[:, None] * wa12)
            y = wo @ a + self._bo
            if self._has_linear:
                Gy = Gy + self._wl[:, :12]
                y = y + self._wl @ u
            steps.append((a, T.copy(), Gy[:, :8]))
            s = A @ s + B @ y
            T[0:8] = A @ T[0:8] + B @ (Gy @ T)
        H = np.zeros((n, n))
        mu = np.zeros(8)  # d cost / d s_(j+1), all later steps included
        for j in range(npred - 1, -1, -1):
            a, Tj, Gs = steps[j]
            mu[:4] += g_q[j]
            c = B.T @ mu
            w = (wo.T @ c) * (-2.0 * a * (1.0 - a * a))  # tanh''
            K = wa12.T @ (w[:, None] * wa12)
            H += Tj.T @ K @ Tj
            mu = A.T @ mu + Gs.T @ c
        return H

    def _out(self, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = S[:, :4].copy()
        dq = S[:, 4:] if self._p.predict_velocity else S[:, 4:] / self._p.Ts
        return q, dq

    def rollout_jac(self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray, with_state: bool = False):
        """Rollout and its exact Jacobians.

        Returns ``q, dq`` (Np, 4), ``dq_dV, ddq_dV`` (Np, 4, Np, 4) with
        ``dq_dV[j, i, l, m] = d q_i(k+j+1) / d V_m(k+l)`` [rad/V, rad/(s V)];
        with ``with_state`` also ``dq_dx0, ddq_dx0`` (Np, 4, 8), the derivatives
        w.r.t. the initial state ``x0 = [q0, dq0]``.
        """
        s, V = self._check(q0, dq0, V)
        if not with_state and self._kernel_params is not None:
            k = _kernels()
            if k is not None:
                return self._rollout_kernel(k, q0, dq0, V, True)
        return self._rollout_jac_numpy(s, V, with_state)

    def _rollout_jac_numpy(self, s: np.ndarray, V: np.ndarray, with_state: bool = False):
        npred = V.shape[0]
        ncol = 4 * npred + 8
        # T: rows 0:8 d s / d [V_flat, s0]; rows 8:12 d V_j / d [V_flat, s0]
        T = np.zeros((12, ncol))
        T[0:8, 4 * npred :] = np.eye(8)
        Sv = np.empty((npred, 8))
        Sj = np.empty((npred, 8, ncol))
        u = np.empty(13)
        u[12] = 1.0
        wa, wo, bo, A, B = self._wa, self._wo, self._bo, self._A, self._B
        wa12 = wa[:, :12]
        eye4 = np.eye(4)
        simple = self._simple
        for j in range(npred):
            u[:8] = s
            u[8:12] = V[j]
            a = np.tanh(wa @ u)
            G = (1.0 - a * a)[:, None] * wa12  # d a / d u[:12]
            for w, b in self._hidden:
                a = np.tanh(w @ a + b)
                G = (1.0 - a * a)[:, None] * (w @ G)
            y = bo + wo @ a
            Gy = wo @ G  # d y / d u[:12]
            if self._has_linear:
                y = y + self._wl @ u
                Gy = Gy + self._wl[:, :12]
            T[8:12, :] = 0.0
            T[8:12, 4 * j : 4 * j + 4] = eye4
            Dy = Gy @ T  # d y / d [V_flat, s0]
            if simple:
                s = s.copy()
                s[:4] += y
                s[4:] = y
                T[0:4] += Dy
                T[4:8] = Dy
            else:
                s = A @ s + B @ y
                T[0:8] = A @ T[0:8] + B @ Dy
            Sv[j] = s
            Sj[j] = T[0:8]
        q, dq = self._out(Sv)
        scale = 1.0 if self._p.predict_velocity else 1.0 / self._p.Ts
        JV = Sj[:, :, : 4 * npred].reshape(npred, 8, npred, 4)
        dq_dV = JV[:, :4].copy()
        ddq_dV = JV[:, 4:] * scale
        if not with_state:
            return q, dq, dq_dV, ddq_dV
        Jx = Sj[:, :, 4 * npred :].copy()  # w.r.t. internal s0 = [q0, d0]
        ds0 = 1.0 if self._p.predict_velocity else self._p.Ts  # d d0 / d dq0
        Jx[:, :, 4:] *= ds0
        return q, dq, dq_dV, ddq_dV, Jx[:, :4], Jx[:, 4:] * scale
