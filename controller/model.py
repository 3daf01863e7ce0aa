"""The neural prediction model: four per-joint MLPs (torch), a normalising wrapper, save/load.

Layers (STYLE §6): :class:`JointMLP` is a bare net on normalised data;
:class:`NeuralModel` owns the four nets, the input/output normalisation and the
increment targets, and works in physical units (rad, rad/s, V). The trainer is
:mod:`nmpc.controller.train`; the NMPC uses the numpy twin
:class:`nmpc.controller.fastpred.FastPredictor` (:meth:`NeuralModel.predictor`).

Model artefact (a directory, written atomically):

* ``weights.safetensors`` — the nets' state dict (float64), keys ``nets.<i>.layers.<l>.weight|bias``;
* ``model.json`` — ``format``, ``n_joints``, ``input_layout`` (the input names of
  ``[model] inputs``; a file without it is the paper's layout), ``inputs``, architecture
  (``hidden``, ``activation``, ``predict_velocity``, ``increment_target``), ``Ts``,
  normalisation statistics, and whatever the trainer adds (training config,
  seed, dataset sha256, package version, metrics);
* ``model.onnx`` (optional) — the four nets as one graph ``x (N, 4, n_in) -> y (N, 4, n_out)``
  (``n_in`` 9 for the paper layout, 12 for ``all_voltages``)
  on normalised data (the statistics are in ``model.json``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from nmpc.controller.fastpred import (
    N_INPUTS,
    N_JOINTS,
    FastPredictor,
    NetParams,
    input_layout,
)
from nmpc.controller.numpy_model import (
    MODEL_FORMAT,
    ModelError,
    load_params,
    read_model_meta,
    save_params,
)
from nmpc.controller.numpy_model import architecture as _architecture
from nmpc.controller.numpy_model import check_compatible as _check_compatible
from nmpc.controller.numpy_model import check_stats as _check_stats
from nmpc.workflows.schema import ModelConfig, Workflow

__all__ = [
    "MODEL_FORMAT",
    "ModelError",
    "JointMLP",
    "NeuralModel",
    "save_model",
    "load_model",
    "read_model_meta",
    "export_onnx",
]


class JointMLP(nn.Module):
    """A bare MLP on normalised data: ``n_in`` inputs -> tanh hidden layers -> linear ``n_out``."""

    def __init__(
        self, hidden: tuple[int, ...] = (10,), n_out: int = 1, n_in: int = N_INPUTS
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = n_in
        for h in hidden:
            layers += [nn.Linear(width, h, dtype=torch.float64), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, n_out, dtype=torch.float64))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class NeuralModel(nn.Module):
    """Four per-joint nets with normalisation, in physical units.

    Parameters
    ----------
    cfg : ModelConfig
        Architecture (``inputs``, ``hidden``, ``predict_velocity``, ``increment_target``).
    Ts : float
        Sampling time the model predicts over [s].
    x_mean, x_std : (4, n_in) arrays, optional
        Input statistics per net (default 0 / 1).
    y_mean, y_std : (4, n_out) arrays, optional
        Target statistics per net (default 0 / 1).
    """

    x_mean: torch.Tensor  # buffers, registered in __init__
    x_std: torch.Tensor
    y_mean: torch.Tensor
    y_std: torch.Tensor
    context_weights: torch.Tensor  # only with cfg.context
    context_map: torch.Tensor
    nets: nn.ModuleList

    def __init__(
        self,
        cfg: ModelConfig,
        Ts: float,
        x_mean: np.ndarray | None = None,
        x_std: np.ndarray | None = None,
        y_mean: np.ndarray | None = None,
        y_std: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.Ts = float(Ts)
        self.n_out = 2 if cfg.predict_velocity else 1
        self.layout = input_layout(cfg.inputs)
        self.n_in = len(self.layout)
        self.nets = nn.ModuleList(
            JointMLP(tuple(cfg.hidden), self.n_out, self.n_in) for _ in range(N_JOINTS)
        )
        no = self.n_out

        def stat(a: np.ndarray | None, shape: tuple[int, int], fill: float) -> torch.Tensor:
            arr = np.full(shape, fill) if a is None else np.asarray(a, dtype=np.float64)
            if arr.shape != shape:
                raise ModelError(
                    f"normalisation statistics: expected shape {shape}, got {arr.shape}"
                )
            return torch.as_tensor(arr.copy(), dtype=torch.float64)

        if not (np.isfinite(Ts) and 0.0 < Ts <= 10.0):
            raise ModelError(f"Ts must be in (0, 10] s, got {Ts!r}")
        for name, a in (("x_mean", x_mean), ("x_std", x_std), ("y_mean", y_mean), ("y_std", y_std)):
            if a is not None:
                _check_stats(name, np.asarray(a, dtype=np.float64), name.endswith("std"))

        ni = self.n_in
        self.register_buffer("x_mean", stat(x_mean, (N_JOINTS, ni), 0.0), persistent=False)
        self.register_buffer("x_std", stat(x_std, (N_JOINTS, ni), 1.0), persistent=False)
        self.register_buffer("y_mean", stat(y_mean, (N_JOINTS, no), 0.0), persistent=False)
        self.register_buffer("y_std", stat(y_std, (N_JOINTS, no), 1.0), persistent=False)
        if cfg.context:
            # U of the latent context inputs (NetParams.context_weights); the first-layer
            # biases of the nets are those of the context z = 0 (the training mean)
            self.register_buffer(
                "context_weights",
                torch.zeros((N_JOINTS, cfg.hidden[0], cfg.context), dtype=torch.float64),
            )
            k = cfg.context
            self.register_buffer(
                "context_map",
                torch.as_tensor(np.broadcast_to(np.eye(k), (N_JOINTS, k, k)).copy()),
            )

    # -- torch forward (physical units) ---------------------------------------
    def inputs(self, q: torch.Tensor, dq: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
        """Normalised inputs (N, 4, n_in) from physical (N, 4) tensors."""
        n = q.shape[0]
        volts = (
            V.unsqueeze(1).expand(n, N_JOINTS, 4)
            if self.cfg.inputs == "all_voltages"
            else V.unsqueeze(-1)
        )
        x = torch.cat(
            [
                volts,
                q.unsqueeze(1).expand(n, N_JOINTS, 4),
                dq.unsqueeze(1).expand(n, N_JOINTS, 4),
            ],
            dim=-1,
        )
        return (x - self.x_mean) / self.x_std

    def forward_norm(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised outputs (N, 4, n_out) for normalised inputs (N, 4, n_in)."""
        return torch.stack([net(x[:, i]) for i, net in enumerate(self.nets)], dim=1)

    def forward(
        self, q: torch.Tensor, dq: torch.Tensor, V: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: q [rad], dq [rad/s], V [V] (N, 4) -> q(k+1), dq(k+1) (N, 4)."""
        y = self.forward_norm(self.inputs(q, dq, V)) * self.y_std + self.y_mean
        inc = self.cfg.increment_target
        qn = y[..., 0] + (q if inc else 0.0)
        if self.cfg.predict_velocity:
            dqn = y[..., 1] + (dq if inc else 0.0)
        else:
            dqn = (qn - q) / self.Ts
        return qn, dqn

    def rollout(
        self, q0: torch.Tensor, dq0: torch.Tensor, V: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Recursive prediction: q0, dq0 (N, 4), V (N, Np, 4) -> q, dq (N, Np, 4)."""
        qs, dqs = [], []
        q, dq = q0, dq0
        for j in range(V.shape[1]):
            q, dq = self.forward(q, dq, V[:, j])
            qs.append(q)
            dqs.append(dq)
        return torch.stack(qs, dim=1), torch.stack(dqs, dim=1)

    # -- statistics and the numpy twin ----------------------------------------
    def set_normalisation(
        self, x_mean: np.ndarray, x_std: np.ndarray, y_mean: np.ndarray, y_std: np.ndarray
    ) -> None:
        """Replace the normalisation statistics (physical units)."""
        for name, val in (
            ("x_mean", x_mean),
            ("x_std", x_std),
            ("y_mean", y_mean),
            ("y_std", y_std),
        ):
            cur = getattr(self, name)
            arr = np.asarray(val, dtype=np.float64)
            if arr.shape != tuple(cur.shape):
                raise ModelError(f"{name}: expected shape {tuple(cur.shape)}, got {arr.shape}")
            cur.copy_(torch.as_tensor(arr))

    def params(self) -> NetParams:
        """The weights as stacked float64 numpy arrays (a copy)."""
        ws, bs = [], []
        linears = self._linears()
        for li in range(len(linears[0])):
            ws.append(
                np.stack([lin[li].weight.detach().cpu().numpy() for lin in linears]).astype(
                    np.float64
                )
            )
            bs.append(
                np.stack([lin[li].bias.detach().cpu().numpy() for lin in linears]).astype(
                    np.float64
                )
            )
        return NetParams(
            weights=tuple(ws),
            biases=tuple(bs),
            x_mean=self.x_mean.numpy().copy(),
            x_std=self.x_std.numpy().copy(),
            y_mean=self.y_mean.numpy().copy(),
            y_std=self.y_std.numpy().copy(),
            Ts=self.Ts,
            increment=self.cfg.increment_target,
            predict_velocity=self.cfg.predict_velocity,
            layout=self.cfg.inputs,
            context_weights=(self.context_weights.numpy().copy() if self.cfg.context else None),
            context_map=self.context_map.numpy().copy() if self.cfg.context else None,
            context=np.zeros((N_JOINTS, self.cfg.context)) if self.cfg.context else None,
        )

    def _linears(self) -> list[list[nn.Linear]]:
        """The ``nn.Linear`` layers of each joint's net, in order."""
        return [[m for m in net.layers if isinstance(m, nn.Linear)] for net in self.joint_nets()]

    def joint_nets(self) -> list[JointMLP]:
        """The four per-joint nets."""
        return [n for n in self.nets if isinstance(n, JointMLP)]

    def load_params(self, p: NetParams) -> None:
        """Copy stacked numpy weights (same architecture) into the nets.

        An online linear term (``p.linear``) has no place in the nets and is refused. A
        context model's biases are stored at the context 0 (``p`` is moved there first)."""
        if p.linear is not None:
            raise ModelError("parameter set has a linear term, which the torch nets cannot hold")
        if p.n_context != self.cfg.context:
            raise ModelError(
                f"parameter set has {p.n_context} context inputs, the model {self.cfg.context}"
            )
        if p.context_weights is not None:
            p = p.with_context(np.zeros((N_JOINTS, p.n_context)))
            with torch.no_grad():
                self.context_weights.copy_(torch.as_tensor(p.context_weights))
                if p.context_map is not None:
                    self.context_map.copy_(torch.as_tensor(p.context_map))
        if p.layout != self.cfg.inputs:
            raise ModelError(
                f"parameter set has inputs {p.layout!r}, the model {self.cfg.inputs!r}"
            )
        linears = self._linears()
        if len(p.weights) != len(linears[0]):
            raise ModelError("parameter set has a different number of layers")
        with torch.no_grad():
            for li, (w, b) in enumerate(zip(p.weights, p.biases, strict=True)):
                for i, lin in enumerate(linears):
                    lin[li].weight.copy_(torch.as_tensor(w[i]))
                    lin[li].bias.copy_(torch.as_tensor(b[i]))

    def predictor(self) -> FastPredictor:
        """The numpy fast path with the current weights."""
        return FastPredictor(self.params())

    # -- metadata --------------------------------------------------------------
    def architecture(self) -> dict[str, Any]:
        return _architecture(self.cfg, self.Ts)

    def check_compatible(self, workflow: Workflow) -> None:
        """Raise :class:`ModelError` unless ``workflow``'s Ts and ``[model]`` match this model."""
        _check_compatible(self.architecture(), workflow)


def save_model(
    model: NeuralModel,
    out: str | Path,
    meta: dict[str, Any] | None = None,
    force: bool = False,
    onnx: bool = False,
) -> Path:
    """Write the model artefact directory ``out`` atomically (see the module docstring).

    ``meta`` (JSON-able) is merged into ``model.json`` (training config, metrics, ...).
    Refuses an existing ``out`` without ``force``. The same files as
    :func:`nmpc.controller.numpy_model.save_params` of ``model.params()``, which it calls.
    """
    return save_params(model.params(), model.cfg, out, meta, force=force, onnx=onnx)


def load_model(path: str | Path, workflow: Workflow | None = None) -> NeuralModel:
    """Load a model artefact directory; with ``workflow``, also check it is compatible
    (:func:`nmpc.controller.numpy_model.load_params`, into the torch nets)."""
    p, cfg = load_params(path, workflow)
    model = NeuralModel(cfg, p.Ts, p.x_mean, p.x_std, p.y_mean, p.y_std)
    model.load_params(p)
    model.eval()
    return model


def _require_onnx() -> None:
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise ModelError(
            "ONNX export needs the optional 'onnx' package: pip install 'nmpc-arm[onnx]'"
        ) from None


class _OnnxNets(nn.Module):
    def __init__(self, model: NeuralModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model.forward_norm(x)


def export_onnx(model: NeuralModel, path: str | Path) -> Path:
    """Export the four nets (normalised data, ``x (N, 4, n_in) -> y (N, 4, n_out)``) as ONNX."""
    _require_onnx()
    x = torch.zeros((1, N_JOINTS, model.n_in), dtype=torch.float64)
    try:
        torch.onnx.export(
            _OnnxNets(model),
            (x,),
            str(path),
            input_names=["x"],
            output_names=["y"],
            dynamic_axes={"x": {0: "N"}, "y": {0: "N"}},
            dynamo=False,
        )
    except Exception as err:  # torch.onnx raises several unrelated types
        raise ModelError(f"ONNX export failed: {' '.join(str(err).split())[:200]}") from None
    return Path(path)
