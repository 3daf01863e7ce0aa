"""The prediction model without torch: initial weights and the model artefact.

``nmpc train`` with the Levenberg-Marquardt trainers (numpy) needs torch for nothing
but these two, and importing torch takes longer than training the paper's nets takes. So:

* :func:`initial_params` — the initial weights :class:`~nmpc.controller.model.NeuralModel`
  gets after ``torch.manual_seed(seed)``, bit for bit: each ``nn.Linear`` (in construction
  order: net 1 layer 1 weight, its bias, layer 2 …, then net 2 …) is drawn from torch's
  CPU generator, a 32-bit Mersenne Twister seeded with ``seed`` (numpy's ``MT19937`` with
  the legacy integer seeding gives the same 32-bit stream), two draws per float64 (the
  first the high half), its low 53 bits scaled to [0, 1) and then to ``[-bound, bound)``:
  ``bound = sqrt(3) * sqrt(2 / (1 + 5)) / sqrt(fan_in)`` for the weights (kaiming-uniform
  with ``a = sqrt(5)``), ``1 / sqrt(fan_in)`` for the biases. ``tests/test_numpy_model.py``
  checks it against torch for every architecture the schema allows; trained models stay the
  same bits with or without torch in the process.
* :func:`save_params` — the model directory of :func:`~nmpc.controller.model.save_model`
  (same ``model.json`` and the same ``weights.safetensors`` bytes) written from a
  :class:`~nmpc.controller.fastpred.NetParams`.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from nmpc import NmpcError, __version__
from nmpc.controller.fastpred import INPUT_LAYOUTS, N_JOINTS, NetParams, input_layout
from nmpc.data.artefact import atomic_dir
from nmpc.workflows.schema import ModelConfig, Workflow

__all__ = [
    "MODEL_FORMAT",
    "ModelError",
    "architecture",
    "check_compatible",
    "initial_params",
    "load_params",
    "read_model_meta",
    "save_params",
    "state_dict",
    "stored_params",
]

MODEL_FORMAT = 1
WEIGHTS = "weights.safetensors"
META = "model.json"


class ModelError(NmpcError):
    """A model artefact that is missing, malformed or does not fit the workflow."""


def finite_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name} (JSON has no NaN or Infinity)")


def check_stats(name: str, arr: np.ndarray, positive: bool) -> None:
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"normalisation.{name} has non-finite values")
    if positive and not np.all(arr > 0.0):
        raise ModelError(f"normalisation.{name} must be > 0 everywhere (a zero scale cannot run)")


def architecture(cfg: ModelConfig, Ts: float) -> dict[str, Any]:
    """The architecture entries of ``model.json``."""
    return {
        "n_joints": N_JOINTS,
        "input_layout": list(input_layout(cfg.inputs)),
        "inputs": cfg.inputs,
        "hidden": list(cfg.hidden),
        "activation": cfg.activation,
        "predict_velocity": cfg.predict_velocity,
        "increment_target": cfg.increment_target,
        "context": cfg.context,
        "n_out": 2 if cfg.predict_velocity else 1,
        "Ts": float(Ts),
    }


def _torch_uniform(bits: np.random.MT19937, n: int, bound: float) -> np.ndarray:
    """``n`` float64 draws of torch's CPU ``uniform_(-bound, bound)`` from the 32-bit stream:
    ``x * (to - from) + from`` with ``x = k / 2**53``, rounded once (torch's kernel fuses the
    multiply-add). Computed exactly in integers, then rounded to the nearest double (Python's
    integer division is correctly rounded)."""
    raw = bits.random_raw(2 * n).astype(np.uint64)
    k = ((raw[0::2] << np.uint64(32)) | raw[1::2]) & np.uint64((1 << 53) - 1)
    nw, dw = (bound - -bound).as_integer_ratio()  # to - from, dw a power of two
    nc, dc = (-bound).as_integer_ratio()
    den = max(dw << 53, dc)  # both powers of two
    fw, fc = den // (dw << 53), den // dc
    return np.array([(int(v) * nw * fw + nc * fc) / den for v in k], dtype=np.float64)


def initial_params(
    cfg: ModelConfig,
    Ts: float,
    x_mean: np.ndarray,
    x_std: np.ndarray,
    y_mean: np.ndarray,
    y_std: np.ndarray,
    seed: int,
) -> NetParams:
    """The four nets' initial weights of ``NeuralModel(cfg, Ts, ...)`` built after
    ``torch.manual_seed(seed)`` (module docstring), with the given normalisation."""
    if not (isinstance(seed, (int, np.integer)) and 0 <= int(seed) < 2**64):
        raise ModelError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    if not (np.isfinite(Ts) and 0.0 < Ts <= 10.0):
        raise ModelError(f"Ts must be in (0, 10] s, got {Ts!r}")
    n_in = len(input_layout(cfg.inputs))
    n_out = 2 if cfg.predict_velocity else 1
    sizes = [n_in, *cfg.hidden, n_out]
    bits = np.random.MT19937()
    # init_genrand: the stream of torch's mt19937(seed), which keeps the seed's low 32 bits
    bits._legacy_seeding(int(seed) & 0xFFFFFFFF)
    ws: list[list[np.ndarray]] = [[] for _ in sizes[1:]]
    bs: list[list[np.ndarray]] = [[] for _ in sizes[1:]]
    for _ in range(N_JOINTS):
        for li, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            gain = math.sqrt(2.0 / (1 + math.sqrt(5.0) ** 2))
            bound_w = math.sqrt(3.0) * (gain / math.sqrt(fan_in))
            ws[li].append(_torch_uniform(bits, fan_out * fan_in, bound_w).reshape(fan_out, fan_in))
            bs[li].append(_torch_uniform(bits, fan_out, 1.0 / math.sqrt(fan_in)))
    k = int(cfg.context)
    stats = []
    for name, a, shape in (
        ("x_mean", x_mean, (N_JOINTS, n_in)),
        ("x_std", x_std, (N_JOINTS, n_in)),
        ("y_mean", y_mean, (N_JOINTS, n_out)),
        ("y_std", y_std, (N_JOINTS, n_out)),
    ):
        arr = np.array(a, dtype=np.float64)
        if arr.shape != shape:
            raise ModelError(f"normalisation statistics: expected shape {shape}, got {arr.shape}")
        check_stats(name, arr, name.endswith("std"))
        stats.append(arr)
    return NetParams(
        weights=tuple(np.stack(w) for w in ws),
        biases=tuple(np.stack(b) for b in bs),
        x_mean=stats[0],
        x_std=stats[1],
        y_mean=stats[2],
        y_std=stats[3],
        Ts=float(Ts),
        increment=cfg.increment_target,
        predict_velocity=cfg.predict_velocity,
        layout=cfg.inputs,
        context_weights=np.zeros((N_JOINTS, cfg.hidden[0], k)) if k else None,
        context_map=np.broadcast_to(np.eye(k), (N_JOINTS, k, k)).copy() if k else None,
        context=np.zeros((N_JOINTS, k)) if k else None,
    )


def stored_params(p: NetParams) -> NetParams:
    """``p`` as the artefact stores it (what ``NeuralModel.load_params(p)`` then
    ``params()`` gives): a context model at the context 0. No online linear term."""
    if p.linear is not None:
        raise ModelError("parameter set has a linear term, which the model artefact cannot hold")
    if p.context_weights is not None:
        return p.with_context(np.zeros((N_JOINTS, p.n_context)))
    return p


def state_dict(p: NetParams) -> dict[str, np.ndarray]:
    """The nets' weights under the keys of ``NeuralModel.state_dict()``."""
    p = stored_params(p)
    out: dict[str, np.ndarray] = {}
    if p.context_weights is not None:
        out["context_weights"] = np.ascontiguousarray(p.context_weights, dtype=np.float64)
        assert p.context_map is not None
        out["context_map"] = np.ascontiguousarray(p.context_map, dtype=np.float64)
    for i in range(N_JOINTS):
        for li, (w, b) in enumerate(zip(p.weights, p.biases, strict=True)):
            # nn.Sequential(Linear, Tanh, Linear, ...): the linear layers sit at 0, 2, 4, ...
            out[f"nets.{i}.layers.{2 * li}.weight"] = np.ascontiguousarray(w[i], dtype=np.float64)
            out[f"nets.{i}.layers.{2 * li}.bias"] = np.ascontiguousarray(b[i], dtype=np.float64)
    return out


def save_params(
    p: NetParams,
    cfg: ModelConfig,
    out: str | Path,
    meta: dict[str, Any] | None = None,
    force: bool = False,
    onnx: bool = False,
) -> Path:
    """Write the model artefact directory ``out`` for the nets ``p`` of architecture
    ``cfg`` atomically (:func:`nmpc.controller.model.save_model`'s format). ``meta``
    (JSON-able) is merged into ``model.json``. Refuses an existing ``out`` without
    ``force``; ``onnx`` also exports ``model.onnx`` (imports torch)."""
    from safetensors import SafetensorError
    from safetensors.numpy import save_file

    p = stored_params(p)
    doc: dict[str, Any] = {"format": MODEL_FORMAT, "version": __version__}
    doc.update(architecture(cfg, p.Ts))
    doc["normalisation"] = {
        "x_mean": p.x_mean.tolist(),
        "x_std": p.x_std.tolist(),
        "y_mean": p.y_mean.tolist(),
        "y_std": p.y_std.tolist(),
    }
    for k, v in (meta or {}).items():
        if k in doc:
            raise ModelError(f"model metadata key {k!r} is reserved")
        doc[k] = v
    if onnx:
        from nmpc.controller.model import _require_onnx

        _require_onnx()
    state = state_dict(p)
    for k, v in state.items():
        if not np.all(np.isfinite(v)):
            raise ModelError(f"refusing to save a model with non-finite weights ({k})")
    for k in ("x_mean", "x_std", "y_mean", "y_std"):
        check_stats(k, np.asarray(doc["normalisation"][k]), k.endswith("std"))
    text = json.dumps(finite_json(doc), indent=1, sort_keys=True, allow_nan=False)
    with atomic_dir(out, force=force) as tmp:
        try:
            save_file(state, str(tmp / WEIGHTS))
        except SafetensorError as err:  # the Rust writer's I/O errors (disk full, file too large)
            raise ModelError(
                f"cannot write {Path(out) / WEIGHTS}: {' '.join(str(err).split())[:200]}"
            ) from None
        (tmp / META).write_text(text, encoding="utf-8")
        if onnx:
            from nmpc.controller.model import NeuralModel, export_onnx

            model = NeuralModel(cfg, p.Ts, p.x_mean, p.x_std, p.y_mean, p.y_std)
            model.load_params(p)
            export_onnx(model, tmp / "model.onnx")
    return Path(out)


def read_model_meta(path: str | Path) -> dict[str, Any]:
    """``model.json`` of a model artefact directory, checked for format and layout."""
    p = Path(path)
    f = p / META
    if not p.is_dir() or not f.is_file():
        raise ModelError(f"not a model directory (no {META}): {p}")
    try:
        doc = json.loads(f.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (OSError, UnicodeDecodeError, ValueError) as err:  # JSONDecodeError is a ValueError
        raise ModelError(f"{f}: cannot read: {' '.join(str(err).split())[:200]}") from None
    if not isinstance(doc, dict):
        raise ModelError(f"{f}: must be a JSON object, got a {type(doc).__name__}")
    if doc.get("format") != MODEL_FORMAT:
        raise ModelError(
            f"{p}: model format {doc.get('format')!r} is not supported (this is {MODEL_FORMAT})"
        )
    if doc.get("n_joints") != N_JOINTS:
        raise ModelError(f"{p}: model is for {doc.get('n_joints')} joints, this arm has {N_JOINTS}")
    layout = doc.get("input_layout", list(INPUT_LAYOUTS["paper"]))
    names = {tuple(v): k for k, v in INPUT_LAYOUTS.items()}
    if (
        not isinstance(layout, list)
        or not all(isinstance(v, str) for v in layout)
        or tuple(layout) not in names
    ):
        known = "; ".join(f"{k}: {list(v)}" for k, v in INPUT_LAYOUTS.items())
        raise ModelError(f"{p}: model input layout {layout} is not one of: {known}")
    inputs = names[tuple(layout)]
    if doc.get("inputs", inputs) != inputs:
        raise ModelError(
            f"{p}: model inputs {doc.get('inputs')!r} contradict its input layout {layout}"
        )
    doc["input_layout"], doc["inputs"] = layout, inputs
    return doc


def check_compatible(arch: dict[str, Any], workflow: Workflow) -> None:
    """Raise :class:`ModelError` unless ``workflow``'s Ts and ``[model]`` match ``arch``."""
    if not np.isclose(arch["Ts"], workflow.Ts, rtol=1e-12, atol=0.0):
        raise ModelError(
            f"model was trained for Ts = {arch['Ts']} s, the workflow has Ts = {workflow.Ts} s"
        )
    m = workflow.model
    for key, want in (
        ("inputs", m.inputs),
        ("hidden", list(m.hidden)),
        ("activation", m.activation),
        ("predict_velocity", m.predict_velocity),
        ("increment_target", m.increment_target),
        ("context", m.context),
    ):
        if arch.get(key, 0 if key == "context" else None) != want:
            raise ModelError(
                f"model architecture differs from the workflow's [model]: "
                f"{key} = {arch[key]!r} in the model, {want!r} in the workflow"
            )


def load_params(
    path: str | Path, workflow: Workflow | None = None
) -> tuple[NetParams, ModelConfig]:
    """The nets of a model artefact directory and their architecture, without torch; with
    ``workflow``, also check they fit it. Every defect is one :class:`ModelError`."""
    from pydantic import ValidationError
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    doc = read_model_meta(path)
    try:
        hidden = doc["hidden"]
        if not isinstance(hidden, list):
            raise TypeError(f"hidden must be a list, got {type(hidden).__name__}")
        cfg = ModelConfig(
            inputs=doc["inputs"],
            hidden=tuple(hidden),
            activation=doc["activation"],
            predict_velocity=doc["predict_velocity"],
            increment_target=doc["increment_target"],
            context=doc.get("context", 0),
        )
        Ts = doc["Ts"]
        if isinstance(Ts, bool) or not isinstance(Ts, (int, float)):
            raise TypeError(f"Ts must be a number, got {Ts!r}")
        nrm = doc["normalisation"]
        xm, xs, ym, ys = (
            np.asarray(nrm[k], dtype=np.float64) for k in ("x_mean", "x_std", "y_mean", "y_std")
        )
        template = initial_params(cfg, float(Ts), xm, xs, ym, ys, seed=0)  # checks Ts, shapes
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(x) for x in first["loc"])
        raise ModelError(f"{path}: {META}: {loc}: {first['msg']}") from None
    except KeyError as err:
        raise ModelError(f"{path}: malformed {META}: missing key {err}") from None
    except (TypeError, ValueError) as err:
        raise ModelError(f"{path}: malformed {META}: {' '.join(str(err).split())[:200]}") from None
    want = state_dict(template)
    try:
        state = load_file(str(Path(path) / WEIGHTS))
        missing = sorted(set(want) - set(state))
        extra = sorted(set(state) - set(want))
        if missing or extra:
            raise ValueError(f"missing keys {missing}, unexpected keys {extra}")
        for k, v in want.items():
            if state[k].shape != v.shape:
                raise ValueError(f"{k}: shape {state[k].shape} in the file, {v.shape} expected")
    except (OSError, SafetensorError, ValueError) as err:
        raise ModelError(
            f"{path}: weights do not match the architecture in {META}: "
            f"{' '.join(str(err).split())[:200]}"
        ) from None
    for k, v in state.items():
        if not np.all(np.isfinite(v)):
            raise ModelError(f"{path}: weights have non-finite values ({k})")
    layers = range(len(template.weights))

    def stack(kind: str, li: int) -> np.ndarray:
        return np.stack(
            [
                np.asarray(state[f"nets.{i}.layers.{2 * li}.{kind}"], np.float64)
                for i in range(N_JOINTS)
            ]
        )

    p = replace(
        template,
        weights=tuple(stack("weight", li) for li in layers),
        biases=tuple(stack("bias", li) for li in layers),
    )
    if cfg.context:
        p = replace(
            p,
            context_weights=np.asarray(state["context_weights"], np.float64),
            context_map=np.asarray(state["context_map"], np.float64),
        )
    if workflow is not None:
        check_compatible(architecture(cfg, p.Ts), workflow)
    return p, cfg
