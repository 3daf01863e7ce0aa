"""The workflow file: one validated TOML config for every stage.

A workflow (``workflows/*.toml``) holds the plant parameters, the collection
policy, the model and its training, the online learner, the NMPC, the path,
the obstacles, the scenarios, the report and the CI checks. Every section is a
frozen pydantic model with ``extra="forbid"``: an unknown key or an
out-of-range value is an error that names the key. Units are SI unless a field
name says otherwise (``*_deg``, ``*_deg_s``).

Field reference: ``workflows/README.md``.
"""

from __future__ import annotations

import hashlib
import json
import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import tomllib
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import to_jsonable_python

from nmpc import NmpcError
from nmpc.controller.kinds import CONTROLLERS
from nmpc.plant_fmu.build import variables as fmu_variables

__all__ = [
    "WorkflowError",
    "Workflow",
    "PlantConfig",
    "CollectConfig",
    "ModelConfig",
    "TrainConfig",
    "OnlineConfig",
    "ControllerConfig",
    "QpikConfig",
    "PathConfig",
    "Obstacle",
    "Event",
    "Scenario",
    "SimulateConfig",
    "ReportConfig",
    "ChecksConfig",
    "load_workflow",
    "parse_workflow",
    "builtin_workflow",
    "builtin_workflow_names",
    "section_hash",
    "resolve_seed",
    "MAX_SEED",
]


class WorkflowError(NmpcError):
    """The workflow file is missing, malformed or invalid."""


class _Section(BaseModel):
    # every float of every section must be finite: TOML's nan/inf are rejected here
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


MAX_SEED = 2**32 - 1
"""Largest seed (numpy, torch and the FMU all take it)."""
MAX_DATASET_ROWS = 2_000_000
"""Largest dataset ``[collect]`` may ask for (episodes x steps_per_episode)."""
DATASET_ROW_BYTES = 8 * 30
"""Bytes per dataset row in memory (30 int64/float64 columns)."""
MAX_STEPS = 100_000
"""Largest number of control steps of one scenario (duration_s / Ts)."""
MAX_SUBSTEPS = 10_000
"""Largest number of logged plant samples per control step (Ts x log_rate_hz)."""
MAX_CONTEXT = 8
MAX_HIDDEN_WIDTH = 1024
MAX_HIDDEN_LAYERS = 8
_Deg = Annotated[float, Field(ge=-360.0, le=360.0)]
_Deg4 = tuple[_Deg, _Deg, _Deg, _Deg]
_Volt = Annotated[float, Field(gt=0.0, le=1e3)]
_Volt4 = tuple[_Volt, _Volt, _Volt, _Volt]
_Coord = Annotated[float, Field(ge=-100.0, le=100.0)]
_Point = tuple[_Coord, _Coord, _Coord]


def _check_name(v: str, what: str) -> str:
    from nmpc.data.artefact import ArtefactError, safe_name

    try:
        return safe_name(v, what)
    except ArtefactError as err:
        raise ValueError(str(err)) from None


_FMU_PARAMS = {
    v.name: v
    for v in fmu_variables()
    if (v.causality == "parameter" and v.variability == "tunable") or v.name == "solver_step"
}
"""The FMU's parameters (``plant_fmu/model.h``): the one place of their defaults and units."""


def _fmu_field(name: str, **bounds: Any) -> Any:
    """A ``[plant]`` field whose default, unit and description come from the FMU's table."""
    v = _FMU_PARAMS[name]
    return Field(v.start, description=f"{v.description} [{v.unit}]", **bounds)


class PlantConfig(_Section):
    """Plant (FMU) parameters. Names, defaults (SPEC §1) and units are the FMU's variable
    table (``plant_fmu/model.h``); this class adds the admissible ranges."""

    payload_mass: float = _fmu_field("payload_mass", ge=0.0, le=100.0)
    m2: float = _fmu_field("m2", gt=0.0, le=1e4)
    m3: float = _fmu_field("m3", gt=0.0, le=1e4)
    m4: float = _fmu_field("m4", gt=0.0, le=1e4)
    l2: float = _fmu_field("l2", gt=0.0, le=10.0)
    l3: float = _fmu_field("l3", gt=0.0, le=10.0)
    l4: float = _fmu_field("l4", gt=0.0, le=10.0)
    I1: float = _fmu_field("I1", ge=0.0, le=1e4)
    Ra: float = _fmu_field("Ra", gt=0.0, le=1e4)
    KT: float = _fmu_field("KT", gt=0.0, le=1e3)
    KE: float = _fmu_field("KE", gt=0.0, le=1e3)
    Jm: float = _fmu_field("Jm", ge=0.0, le=10.0)
    Bm: float = _fmu_field("Bm", ge=0.0, le=1e3)
    r: float = _fmu_field("r", gt=0.0, le=1.0)
    Dv: float = _fmu_field("Dv", ge=0.0, le=1e4)
    Dd: float = _fmu_field("Dd", ge=0.0, le=1e4)
    friction_eps: float = _fmu_field("friction_eps", gt=0.0, le=1e3)
    V_max: float = _fmu_field("V_max", gt=0.0, le=1e3)
    g: float = _fmu_field("g", ge=0.0, le=100.0)
    solver_step: float = _fmu_field("solver_step", gt=0.0, le=0.01)

    def fmu_parameters(self) -> dict[str, float]:
        """All values as FMU parameter name -> value."""
        return dict(self.model_dump())


class CollectConfig(_Section):
    """Excitation for offline data collection (``nmpc collect``; design in ``nmpc.data.collect``).

    The collection's seed is the workflow's ``seed`` (or ``--seed``).
    """

    episodes: int = Field(40, ge=1, le=100_000, description="number of episodes [-]")
    steps_per_episode: int = Field(
        250, ge=2, le=1_000_000, description="sampling steps per episode [-]"
    )
    q_low_deg: _Deg4 = Field(
        (-60.0, -20.0, -160.0, -140.0), description="lower edge of the safe joint box [deg]"
    )
    q_high_deg: _Deg4 = Field(
        (60.0, 130.0, 10.0, 70.0), description="upper edge of the safe joint box [deg]"
    )
    edge_margin_deg: float = Field(
        10.0,
        ge=0.0,
        le=180.0,
        description="inner margin of the box: start postures and targets stay inside it [deg]",
    )
    dq_max_deg_s: float = Field(350.0, gt=0.0, le=1e5, description="supervisor speed limit [deg/s]")
    step_amplitude_V: float = Field(
        6.0,
        ge=0.0,
        le=1e3,
        description="amplitude of the pseudo-random voltage steps at full activity [V]",
    )
    amplitude_hold_steps: float = Field(
        12.0, ge=1.0, le=1e6, description="mean number of steps the activity level is held [steps]"
    )
    hold_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="probability that a random step keeps its last value [-]"
    )
    target_walk_deg: float = Field(
        8.0,
        ge=0.0,
        le=360.0,
        description="std of the per-step random walk of joint targets at full activity [deg]",
    )
    target_gain_V_per_rad: float = Field(
        3.0, ge=0.0, le=1e4, description="proportional gain towards the walking target [V/rad]"
    )
    target_integral_time_s: float = Field(
        0.0,
        ge=0.0,
        le=1e4,
        description=(
            "integral time of the pull (PI: the arm reaches its target under any load, "
            "not only where gravity lets it; 0: proportional only) [s]"
        ),
    )
    random_payload: bool = Field(False, description="draw a payload per episode")
    payload_max_kg: float = Field(20.0, ge=0.0, le=100.0, description="max random payload [kg]")
    payload_switches: int = Field(
        0,
        ge=0,
        le=1000,
        description="(ours) with random_payload: times per episode the payload is drawn anew "
        "at a random step, the episode carrying on (the data then hold the change transition "
        "itself, the collection's pull still set for the old load); the rows after each "
        "switch are an episode of their own, numbered after the collected ones [-]",
    )
    nominal_episodes: int = Field(
        0,
        ge=0,
        le=100_000,
        description="the last episodes use the plant as configured, without random payload or "
        "vary (a context model's reference plant) [-]",
    )
    vary: dict[str, tuple[float, float]] = Field(
        default_factory=dict,
        description=(
            "plant parameters scaled per episode by a factor drawn log-uniformly in "
            "[low, high] (ours), e.g. { Dv = [1, 3], 'KT+KE' = [0.6, 1] }: names joined "
            "by '+' share one factor"
        ),
    )

    @field_validator("vary")
    @classmethod
    def _vary(cls, v: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
        fixed = {"solver_step", "payload_mass", "V_max"}
        seen: set[str] = set()
        for key, (lo, hi) in v.items():
            for name in key.split("+"):
                if name not in PlantConfig.model_fields or name in fixed:
                    raise ValueError(
                        f"vary: {name!r} is not a plant parameter that can vary "
                        f"(payload: random_payload; fixed: {', '.join(sorted(fixed))})"
                    )
                if name in seen:
                    raise ValueError(f"vary: {name!r} appears twice")
                seen.add(name)
            if not (0.0 < lo <= hi <= 100.0):
                raise ValueError(f"vary.{key}: need 0 < low <= high <= 100, got [{lo}, {hi}]")
        return v

    @model_validator(mode="after")
    def _box(self) -> CollectConfig:
        rows = self.episodes * self.steps_per_episode
        if rows > MAX_DATASET_ROWS:
            raise ValueError(
                f"episodes * steps_per_episode = {rows} rows "
                f"(about {rows * DATASET_ROW_BYTES / 1e9:.1f} GB) exceeds the limit of "
                f"{MAX_DATASET_ROWS} rows"
            )
        for i, (lo, hi) in enumerate(zip(self.q_low_deg, self.q_high_deg, strict=True), start=1):
            if hi - lo <= 2.0 * self.edge_margin_deg:
                raise ValueError(
                    f"joint {i}: q_high_deg - q_low_deg must exceed 2 * edge_margin_deg"
                )
        return self


class ModelConfig(_Section):
    """Per-joint MLP prediction model (paper: 9 inputs, 10 tanh, 1 linear)."""

    hidden: tuple[int, ...] = Field((10,), description="hidden layer widths [-]")
    activation: Literal["tanh"] = "tanh"
    inputs: Literal["paper", "all_voltages"] = Field(
        "paper",
        description="net i sees [V_i, q, dq] (paper, 9) or [V1..V4, q, dq] (all_voltages, 12)",
    )
    predict_velocity: bool = Field(False, description="nets also predict dq(k+1)")
    increment_target: bool = Field(True, description="train on q(k+1) - q(k)")
    context: int = Field(
        0,
        ge=0,
        le=MAX_CONTEXT,
        description=(
            "latent context inputs per net, learned per training episode (ours; needs data "
            "across plant variations and optimizer 'lm'; 0: none)"
        ),
    )

    @field_validator("hidden")
    @classmethod
    def _positive(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if len(v) == 0 or any(w < 1 for w in v):
            raise ValueError("hidden widths must be a non-empty list of positive integers")
        if len(v) > MAX_HIDDEN_LAYERS:
            raise ValueError(f"at most {MAX_HIDDEN_LAYERS} hidden layers, got {len(v)}")
        if max(v) > MAX_HIDDEN_WIDTH:
            raise ValueError(f"hidden widths must be at most {MAX_HIDDEN_WIDTH}, got {max(v)}")
        return v


class TrainConfig(_Section):
    """Offline training (``nmpc train``); the seed is the workflow's ``seed`` (or ``--seed``)."""

    optimizer: Literal["lm", "adam", "lbfgs"] = "lm"
    max_epochs: int = Field(200, ge=1, le=100_000)
    patience: int = Field(15, ge=1, le=100_000, description="early-stopping patience [epochs]")
    val_fraction: float = Field(0.2, gt=0.0, lt=1.0, description="episodes held out [-]")
    learning_rate: float = Field(1e-2, gt=0.0, le=1e3, description="Adam/L-BFGS step size [-]")
    batch_size: int = Field(1024, ge=1, le=MAX_DATASET_ROWS, description="Adam mini-batch size [-]")
    restarts: int = Field(
        1,
        ge=1,
        le=100,
        description="trainings of a context model from different initial weights; per net "
        "the best on the validation episodes is kept (ours) [-]",
    )
    lm_mu: float = Field(
        1e-3, gt=0.0, le=1e10, description="initial Levenberg-Marquardt damping [-]"
    )
    lm_damping: Literal["trainlm", "delayed"] = Field(
        "trainlm",
        description="(ours) the 'lm' damping schedule: 'trainlm' divides mu by 10 after an "
        "accepted step and multiplies it by 10 after a rejected one (MATLAB trainlm); "
        "'delayed' divides by 3 and multiplies by 2 (Transtrum & Sethna's delayed "
        "gratification) [-]",
    )
    lm_float32: bool = Field(
        True,
        description="(ours) 'lm' computes the tables of the Gauss-Newton matrix J^T J and the "
        "trial steps' tanh in single precision (J^T e, the solve, the validation and the "
        "weights stay double) [-]",
    )
    lm_geodesic: bool = Field(
        False,
        description="(ours) 'lm' adds the geodesic acceleration to each step (Transtrum & "
        "Sethna 2012): a second-order correction from one extra forward pass [-]",
    )
    lm_geodesic_alpha: float = Field(
        0.75,
        gt=0.0,
        le=10.0,
        description="where the acceleration is larger than this fraction of the velocity "
        "(2|a|/|v|), the plain step is taken instead [-]",
    )
    plateau: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="(ours) also stop when the best validation loss fell by less than this "
        "fraction over the last 'patience' epochs (0: off) [-]",
    )
    context_shared: bool = Field(
        False,
        description="(ours) a context model's training episodes share one context for the "
        "four nets, fitted jointly (as the shared online filter uses it); off: one context "
        "per net and episode, the shared axis found afterwards [-]",
    )


class OnlineConfig(_Section):
    """Online learning during control (``neuro`` controller)."""

    enabled: bool = True
    learning_rate: float = Field(0.05, gt=0.0, le=1e3, description="gradient step size [-]")
    window: int = Field(
        40, ge=1, le=100_000, description="newest samples in the sliding window [-]"
    )
    steps_per_update: int = Field(
        3, ge=0, le=1000, description="gradient steps per control step [-]"
    )
    replay: int = Field(
        0, ge=0, le=100_000, description="offline samples mixed into each update [-]"
    )
    guard: bool = Field(True, description="reject an update that worsens the window loss")
    method: Literal["gd", "lm", "rls", "ekf", "context"] = Field(
        "gd",
        description="gradient descent, damped Gauss-Newton steps, recursive least squares on "
        "the output layer, a decoupled extended Kalman filter over all weights, or a Kalman "
        "filter over the latent context of a context model ([model] context)",
    )
    forgetting: float = Field(
        0.99, gt=0.0, le=1.0, description="forgetting factor lambda of 'rls' [-]"
    )
    covariance_init: float = Field(
        1.0, gt=0.0, description="initial (and reset) covariance of 'rls'/'ekf'/'context' [-]"
    )
    process_noise: float = Field(
        1e-4,
        ge=0.0,
        description="process noise Q per weight of 'ekf'/'context' (its forgetting) [-]",
    )
    measurement_noise: float = Field(
        1e-2, gt=0.0, description="measurement noise variance R of 'ekf'/'context' (normalised) [-]"
    )
    context_iterations: int = Field(
        1,
        ge=1,
        le=50,
        description="relinearisations of each 'context' step (iterated EKF; 1: plain EKF) [-]",
    )
    context_search: int = Field(
        0,
        ge=0,
        le=10_000,
        description="(ours) 'context' with a shared one-dimensional context: after a detected "
        "change, the context step linearises first at the best of this many grid points over "
        "±context_bound (MAP cost of the samples since the change); 0: off [-]",
    )
    context_search_updates: int = Field(
        1,
        ge=1,
        le=1000,
        description="(ours) with context_search: the updates from a detected change on that "
        "search, each over the samples since the change [-]",
    )
    context_search_threshold: float = Field(
        9.0,
        ge=0.0,
        description="(ours) with context_search: search only where the plain context step "
        "would end more than this above the grid's best MAP cost (chi-square units; 9: three "
        "standard deviations of one parameter; 0: always search) [-]",
    )
    context_change_gain: float = Field(
        1.0,
        ge=1.0,
        le=3.0,
        description="(ours) method 'context': on the sample that detects a change, the context "
        "moves this many times as far as the filter's step from where it was (over-relaxation: "
        "the first loaded sample under-reports a payload); 1: the filter's step [-]",
    )
    context_bound: float = Field(
        4.0,
        gt=0.0,
        le=1e3,
        description="bound on |z| of 'context' (training spread 1; 20 kg from 0 kg ~ 3.5) [-]",
    )
    context_shared: bool = Field(
        False,
        description="one 'context' shared by the four nets along the training plants' main "
        "axes (ours)",
    )
    context_residual: bool = Field(
        False,
        description="with 'context', also an 'rls' step on the output layer after the context "
        "step (for what the family of training plants does not describe) (ours)",
    )
    context_residual_terms: Literal["all", "bias"] = Field(
        "all",
        description="what that residual step moves: 'all' the output layer over the hidden "
        "features, a constant and the raw inputs; 'bias' only the output layer's constant, an "
        "offset that leaves the nets' response to the voltages as the context step made it (ours)",
    )
    residual_covariance_init: float = Field(
        0.05, gt=0.0, description="initial (and reset) covariance of that 'rls' step [-]"
    )
    damping: float = Field(
        1e-2, gt=0.0, le=1e10, description="Gauss-Newton damping per sample ('lm') [-]"
    )
    layers: Literal["all", "output", "bias"] = Field(
        "all", description="train every layer, only the linear output layer, or only its bias"
    )
    guard_tolerance: float = Field(
        0.0,
        ge=0.0,
        le=1e6,
        description="relative growth of the window loss the guard still accepts [-]",
    )
    change_factor: float = Field(
        10.0,
        ge=0.0,
        le=1e6,
        description="change detected when the newest one-step error exceeds this times the window's level (0: off) [-]",
    )
    change_min_deg: float = Field(
        2.0, ge=0.0, le=360.0, description="smallest one-step error that counts as a change [deg]"
    )
    change_boost_updates: int = Field(
        10, ge=0, le=1_000_000, description="updates with the change step rule after a change [-]"
    )
    change_method: Literal["gd", "lm"] = Field(
        "lm", description="step rule during the boost after a change"
    )
    change_layers: Literal["all", "output", "bias"] = Field(
        "output", description="layers trained during the boost"
    )
    change_learning_rate: float = Field(
        1.0, gt=0.0, le=1e3, description="step size during the boost [-]"
    )


class ControllerConfig(_Section):
    """NMPC (paper eq. 10-13)."""

    Np: int = Field(5, ge=1, le=100, description="prediction horizon [steps]")
    Nc: int = Field(1, ge=1, le=100, description="control horizon [steps]")
    Q: float = Field(1.0, ge=0.0, le=1e9, description="tracking weight [-]")
    R: float = Field(0.1, ge=0.0, le=1e9, description="obstacle weight [-]")
    DP_min: float = Field(0.0, ge=-1e3, le=1e3, description="tracking normalisation range min [m]")
    DP_max: float = Field(2.4, ge=-1e3, le=1e3, description="tracking normalisation range max [m]")
    DO_min: float = Field(0.0, ge=-1e3, le=1e3, description="obstacle normalisation range min [m]")
    DO_max: float = Field(1.2, ge=-1e3, le=1e3, description="obstacle normalisation range max [m]")
    smooth_delta: float = Field(1e-4, ge=0.0, le=1.0, description="smooth-norm delta in D_P [m]")
    softmin_sharpness: float = Field(
        200.0, gt=0.0, le=1e6, description="sharpness kappa of the smooth min in the D_O cost [1/m]"
    )
    link_radius: float = Field(0.025, ge=0.0, le=1.0, description="capsule radius of the links [m]")
    hard_clearance: bool = Field(True, description="enforce D_O >= min_clearance")
    min_clearance: float = Field(0.02, ge=0.0, le=1.0, description="hard clearance bound [m]")
    V_max: float = Field(24.0, gt=0.0, le=1e3, description="input bound eq. 12 [V]")
    q_min_deg: _Deg4 | None = Field(
        None,
        description="lower joint-position bound on the predictions (eq. 9) [deg]; None: unbounded",
    )
    q_max_deg: _Deg4 | None = Field(
        None,
        description="upper joint-position bound on the predictions (eq. 9) [deg]; None: unbounded",
    )
    dq_max_deg_s: float = Field(400.0, gt=0.0, le=1e5, description="velocity bound eq. 13 [deg/s]")
    tube_gain: float = Field(
        0.0,
        ge=0.0,
        le=1e3,
        description="safety tube: extra clearance per metre of the recent one-step prediction "
        "error of the link points (0: off) [-]",
    )
    tube_window: int = Field(
        10,
        ge=1,
        le=10_000,
        description="control steps over which the recent prediction error is the max [-]",
    )
    tube_max_m: float = Field(
        0.1, ge=0.0, le=1.0, description="largest extra clearance of the tube [m]"
    )
    V_box: _Volt4 | None = Field(
        None,
        description="(ours) per-joint voltage bounds |V_i| <= V_box_i, inside ±V_max: e.g. the "
        "range the prediction model was trained on, so the NMPC does not ask it for inputs it "
        "never saw (None: V_max for every joint) [V]",
    )
    joint_tube_gain: float = Field(
        0.0,
        ge=0.0,
        le=1e3,
        description="(ours) joint-limit tube: the joint-position bounds on the predictions are "
        "tightened, per joint, by this multiple of the joint's recent one-step prediction error "
        "(the max over tube_window steps); needs q_min_deg/q_max_deg or the collect box (0: off) [-]",
    )
    posture_weight: float = Field(
        0.0,
        ge=0.0,
        le=1e6,
        description="(ours) planned redundancy: weight W of W Σ_j |q_j - q_plan(t_k+j)|² in the "
        "cost, q_plan a collision-free inverse-kinematics branch along the path planned before "
        "the run from the start posture (0: off) [1/rad²]",
    )
    posture_margin_m: float = Field(
        0.03,
        ge=0.0,
        le=1.0,
        description="clearance above min_clearance that the planned branch keeps where it can "
        "(a soft bound; min_clearance is the hard one) [m]",
    )
    posture_samples: int = Field(
        121, ge=5, le=100_000, description="postures planned per lap of the path [-]"
    )
    velocity_tube_gain: float = Field(
        0.0,
        ge=0.0,
        le=100.0,
        description="(ours) velocity tube: the joint-velocity bound on the predictions (eq. 13) "
        "is lowered by this times the recent one-step velocity prediction error (the largest "
        "over the joints and tube_window steps), at most velocity_tube_max_deg_s (0: off) [-]",
    )
    velocity_tube_max_deg_s: float = Field(
        50.0, ge=0.0, le=400.0, description="largest lowering of the velocity bound [deg/s]"
    )
    joint_tube_max_deg: float = Field(
        5.0, ge=0.0, le=90.0, description="largest tightening of a joint bound by the tube [deg]"
    )
    solver: Literal["sqp", "slsqp", "rti"] = Field(
        "slsqp",
        description="scipy SLSQP, the dedicated SQP, or one real-time iteration of it per step "
        "(rti: one QP on the Gauss-Newton model, full step; max_iter and tol unused)",
    )
    sqp_hessian: Literal["gauss_newton", "exact"] = Field(
        "gauss_newton",
        description="(ours) solver = 'sqp' or 'rti': the QP's Hessian. 'gauss_newton': the "
        "Gauss-Newton one of the cost (sqp: plus a secant SR1 correction); 'exact': the exact "
        "Hessian of the cost, the nets' rollout curvature included (an adjoint pass; "
        "eigenvalues floored), where the prediction model is one-hidden-layer nets (others, "
        "and the oracle's plant model, keep the Gauss-Newton one)",
    )
    rti_hessian_floor: float = Field(
        1e-4,
        gt=0.0,
        lt=1.0,
        description="(ours) solver = 'rti': the QP Hessian's eigenvalues are raised to this "
        "fraction of its largest (damping of the flat, redundant directions)",
    )
    rti_prepare: bool = Field(
        False,
        description="(ours) solver = 'rti': split the iteration into its two phases (acados' "
        "SQP-RTI): after the input is applied, linearise at the model's prediction of the next "
        "state; when the measurement comes, correct that QP to first order for the measured "
        "state and solve it once (full step, no line search). Needs the compiled evaluation",
    )
    rti_relinearise_deg: float = Field(
        0.3,
        gt=0.0,
        le=180.0,
        description="(ours) rti_prepare: where a measured joint angle is farther than this from "
        "the prepared prediction (the model was wrong, or has just been updated after a "
        "surprise), the QP is prepared again at the measured state with the updated model "
        "before the feedback [deg]",
    )
    max_iter: int = Field(50, ge=1, le=10_000)
    tol: float = Field(1e-8, gt=0.0, le=1.0)
    restart_cost_ratio: float = Field(
        0.0,
        ge=0.0,
        le=1e6,
        description="(ours) where the warm-started optimum's cost rose by more than "
        "(this - 1) times the magnitude of the previous step's (this multiple of it, for "
        "positive costs), solve again from the velocity-damping input and keep the "
        "better feasible optimum (a jump of the cost marks a changed problem whose warm "
        "start may sit in a worse basin; 0: off; sqp and slsqp) [-]",
    )

    @model_validator(mode="after")
    def _ranges(self) -> ControllerConfig:
        if self.Nc > self.Np:
            raise ValueError("Nc must not exceed Np")
        if self.DP_max <= self.DP_min:
            raise ValueError("DP_max must exceed DP_min")
        if self.DO_max <= self.DO_min:
            raise ValueError("DO_max must exceed DO_min")
        if (self.q_min_deg is None) != (self.q_max_deg is None):
            raise ValueError("q_min_deg and q_max_deg must be given together")
        if (
            self.q_min_deg is not None
            and self.q_max_deg is not None
            and any(lo >= hi for lo, hi in zip(self.q_min_deg, self.q_max_deg, strict=True))
        ):
            raise ValueError("q_min_deg must be below q_max_deg for every joint")
        return self


class QpikConfig(_Section):
    """The QP differential-IK controller (``--controller qpik``,
    :mod:`nmpc.controller.qpik`); it also reads ``[controller]`` ``min_clearance``,
    ``link_radius``, ``dq_max_deg_s``, ``V_max`` and the joint limits."""

    position_gain: float = Field(
        1.0,
        gt=0.0,
        le=1.0,
        description="fraction of the end-effector error removed per control period [-]",
    )
    max_correction_m: float = Field(
        0.1, gt=0.0, le=10.0, description="cap on the position correction per period [m]"
    )
    posture_weight: float = Field(
        1e-3,
        ge=0.0,
        le=1e3,
        description="weight of the posture task in the null space of the end-effector task "
        "[m^2/rad^2]",
    )
    posture_gain: float = Field(
        1.0, ge=0.0, le=1e3, description="posture task: joint speed per rad of offset [1/s]"
    )
    damping: float = Field(
        1e-6, gt=0.0, le=1.0, description="Tikhonov weight on the joint velocities [m^2/rad^2]"
    )
    influence_band_m: float = Field(
        0.12,
        gt=0.0,
        le=10.0,
        description="a link/obstacle pair is constrained below the influence distance "
        "d_i = d_s + this [m]",
    )
    safety_margin_m: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="the damper's security distance d_s is min_clearance plus this [m]",
    )
    damper_speed: float = Field(
        0.1,
        gt=0.0,
        le=100.0,
        description="velocity damper gain xi: largest approach speed, at d_i [m/s]",
    )
    joint_margin_deg: float = Field(
        1.0,
        ge=0.0,
        le=10.0,
        description="the QP keeps the joints this far inside the joint limits (room for the "
        "servo's overshoot) [deg]",
    )
    inner_rate_hz: float = Field(
        20.0,
        ge=0.0,
        le=1000.0,
        description="rate of the inner loop of QP + velocity-integration sub-steps, "
        "ceil(Ts * inner_rate_hz) per control period, at most 100 (0: one QP per period) [Hz]",
    )
    solver: Literal["daqp", "proxqp"] = Field("daqp", description="QP solver (via qpsolvers)")
    backend: Literal["pink", "qpsolvers"] = Field(
        "pink",
        description="pink: Pinocchio/coal model and pin-pink's QP; qpsolvers: the QP on the "
        "project's own kinematics",
    )


class PathConfig(_Section):
    """Reference path: a polyline through waypoints, traversed at constant speed."""

    waypoints: tuple[_Point, ...] = Field(
        ((0.5, -0.3, 0.5), (0.5, 0.3, 0.5), (0.5, 0.3, 0.1), (0.5, -0.3, 0.1)),
        description="polyline corners [m]",
    )
    closed: bool = Field(True, description="return to the first waypoint")
    lap_time_s: float = Field(25.0, gt=0.0, le=1e6, description="time for one lap [s]")

    @field_validator("waypoints")
    @classmethod
    def _two(cls, v: tuple) -> tuple:
        if len(v) < 2:
            raise ValueError("a path needs at least two waypoints")
        if len(v) > 1000:
            raise ValueError(f"a path has at most 1000 waypoints, got {len(v)}")
        return v


class Obstacle(_Section):
    center: _Point = Field(description="sphere centre [m]")
    radius: float = Field(gt=0.0, le=100.0, description="sphere radius [m]")


class Event(_Section):
    """A change of plant parameters at time ``t`` (e.g. the 20 kg payload)."""

    t: float = Field(ge=0.0, le=1e6, description="event time [s]")
    set: dict[str, float] = Field(description="FMU parameter name -> new value")

    @field_validator("set")
    @classmethod
    def _known(cls, v: dict[str, float]) -> dict[str, float]:
        known = set(PlantConfig.model_fields) - {"solver_step"}
        for k, val in v.items():
            if k not in known:
                raise ValueError(
                    f"unknown plant parameter {k!r} (tunable: {', '.join(sorted(known))})"
                )
            if not math.isfinite(val):
                raise ValueError(f"value of {k!r} must be finite")
        try:  # the same ranges as under [plant]
            PlantConfig.model_validate(v)
        except ValidationError as err:
            first = err.errors()[0]
            raise ValueError(f"{first['loc'][0]}: {first['msg']}") from None
        return v


class Scenario(_Section):
    duration_s: float = Field(50.0, gt=0.0, le=1e6, description="simulated time [s]")
    events: tuple[Event, ...] = Field((), max_length=1000)
    description: str = Field("", max_length=10_000)


class SimulateConfig(_Section):
    """Closed-loop co-simulation (``nmpc simulate``)."""

    log_rate_hz: float = Field(50.0, gt=0.0, le=10_000.0, description="plant logging rate [Hz]")
    q0_deg: _Deg4 | None = Field(
        None, description="start posture [deg]; None: inverse kinematics onto the first waypoint"
    )
    scenarios: tuple[str, ...] = Field(
        ("nominal",), max_length=100, description="run by the pipeline"
    )
    controllers: tuple[str, ...] = Field(
        ("neuro", "frozen", "oracle"), max_length=100, description="run by the pipeline"
    )
    warmup_s: float = Field(2.0, ge=0.0, le=1e6, description="excluded from error metrics [s]")

    @field_validator("controllers")
    @classmethod
    def _ctrl(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for c in v:
            if c not in CONTROLLERS:
                raise ValueError(f"unknown controller {c!r} (one of {', '.join(CONTROLLERS)})")
        return v


class ReportConfig(_Section):
    formats: tuple[Literal["html", "png", "svg", "pdf"], ...] = ("html", "png")
    dpi: int = Field(120, ge=30, le=600)


class ChecksConfig(_Section):
    """Quality gates of ``nmpc pipeline``; ``None`` disables a check."""

    max_rms_error_m: float | None = Field(None, gt=0.0)
    max_error_m: float | None = Field(None, gt=0.0)
    min_clearance_m: float | None = None
    max_collisions: int | None = Field(0, ge=0)
    max_violations: int | None = Field(0, ge=0)
    max_step_time_p99_s: float | None = Field(None, gt=0.0)
    scenarios: tuple[str, ...] | None = Field(
        None,
        max_length=100,
        description="the scenarios the limits above gate (None: every simulated scenario)",
    )
    min_learning_gain: dict[str, float] = Field(
        default_factory=dict,
        max_length=100,
        description="scenario -> least frozen / neuro RMS tracking error: online learning "
        "must beat the same nets frozen by this factor there",
    )

    @field_validator("min_learning_gain")
    @classmethod
    def _gains_positive(cls, v: dict[str, float]) -> dict[str, float]:
        bad = [k for k, g in v.items() if not (math.isfinite(g) and g > 0.0)]
        if bad:
            raise ValueError(f"min_learning_gain must be positive and finite ({', '.join(bad)})")
        return v


class Workflow(_Section):
    """A whole workflow file."""

    name: str = Field("workflow", description="names the default output files")
    description: str = Field("", max_length=10_000)
    seed: int = Field(0, ge=0, le=MAX_SEED, description="default seed of every stage")
    Ts: float = Field(0.5, gt=0.0, le=10.0, description="sampling time [s]")
    plant: PlantConfig = PlantConfig()
    collect: CollectConfig = CollectConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    online: OnlineConfig = OnlineConfig()
    controller: ControllerConfig = ControllerConfig()
    qpik: QpikConfig = QpikConfig()
    path: PathConfig = PathConfig()
    obstacles: tuple[Obstacle, ...] = Field((), max_length=100)
    scenarios: dict[str, Scenario] = Field(
        default_factory=lambda: {"nominal": Scenario()}, max_length=100
    )
    simulate: SimulateConfig = SimulateConfig()
    report: ReportConfig = ReportConfig()
    checks: ChecksConfig = ChecksConfig()

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return _check_name(v, "name")

    @field_validator("scenarios")
    @classmethod
    def _scenario_names(cls, v: dict[str, Scenario]) -> dict[str, Scenario]:
        for k in v:
            _check_name(k, "scenario name")
        return v

    @model_validator(mode="before")
    @classmethod
    def _defaults_from_plant(cls, data: Any) -> Any:
        """``[controller] V_max`` defaults to the plant's saturation ``[plant] V_max``."""
        if isinstance(data, dict):
            plant, ctrl = data.get("plant"), data.get("controller")
            if isinstance(plant, dict) and "V_max" in plant:
                if ctrl is None:
                    data = {**data, "controller": {"V_max": plant["V_max"]}}
                elif isinstance(ctrl, dict) and "V_max" not in ctrl:
                    data = {**data, "controller": {**ctrl, "V_max": plant["V_max"]}}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Workflow:
        if self.controller.V_max > self.plant.V_max:
            raise ValueError(
                f"controller.V_max = {self.controller.V_max:g} V exceeds the plant's "
                f"saturation plant.V_max = {self.plant.V_max:g} V"
            )
        if self.plant.solver_step > self.Ts:
            raise ValueError("plant.solver_step must not exceed Ts")
        if self.model.context and self.train.optimizer != "lm":
            raise ValueError(
                f"model.context = {self.model.context} needs train.optimizer = 'lm' "
                f"(got {self.train.optimizer!r})"
            )
        if self.online.method == "context" and not self.model.context:
            raise ValueError("online.method = 'context' needs a context model (model.context > 0)")
        sub = self.Ts * self.simulate.log_rate_hz
        if sub > MAX_SUBSTEPS:
            raise ValueError(
                f"simulate.log_rate_hz * Ts = {sub:g} logged samples per step exceeds "
                f"the limit of {MAX_SUBSTEPS}"
            )
        for name, sc in self.scenarios.items():
            if sc.duration_s / self.Ts > MAX_STEPS:
                raise ValueError(
                    f"scenarios.{name}.duration_s / Ts = {sc.duration_s / self.Ts:g} steps "
                    f"exceeds the limit of {MAX_STEPS}"
                )
        for s in (*(self.checks.scenarios or ()), *self.checks.min_learning_gain):
            if s not in self.scenarios:
                raise ValueError(
                    f"checks: unknown scenario {s!r} (defined: {sorted(self.scenarios)})"
                )
        for s in self.simulate.scenarios:
            if s not in self.scenarios:
                raise ValueError(
                    f"simulate.scenarios names {s!r}, which is not under [scenarios] "
                    f"(defined: {', '.join(self.scenarios) or 'none'})"
                )
        return self

    def joint_limits_deg(
        self,
    ) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float]]:
        """The joint-position limits every controller honours (paper eq. 9) and the metrics
        count excursions beyond [deg]: ``[controller] q_min_deg / q_max_deg`` when set,
        otherwise the ``[collect]`` box (the region the arm is exercised in)."""
        c = self.controller
        if c.q_min_deg is not None and c.q_max_deg is not None:
            return c.q_min_deg, c.q_max_deg
        return self.collect.q_low_deg, self.collect.q_high_deg

    def scenario(self, name: str) -> Scenario:
        """The scenario ``name``; a :class:`WorkflowError` naming the known ones otherwise."""
        if name not in self.scenarios:
            raise WorkflowError(
                f"unknown scenario {name!r} (this workflow has: {', '.join(self.scenarios)})"
            )
        return self.scenarios[name]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of the resolved workflow (every default filled in)."""
        return json.loads(self.model_dump_json())

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))


def resolve_seed(workflow: Workflow, seed: Any = None) -> int:
    """``seed`` (the workflow's when None) as an int in [0, MAX_SEED]; a one-line error otherwise."""
    import numpy as np

    s = workflow.seed if seed is None else seed
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s <= MAX_SEED:
        raise WorkflowError(f"seed must be an integer in [0, {MAX_SEED}], got {s!r}")
    return int(s)


def section_hash(*parts: Any) -> str:
    """sha256 of a canonical JSON encoding of config sections / input hashes."""
    blob = json.dumps(to_jsonable_python(list(parts)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _format_error(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = ".".join(str(x) for x in first["loc"]) or "(top level)"
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    more = f" (+{err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{source}: {loc}: {msg}{more}"


def parse_workflow(data: dict[str, Any], source: str = "workflow") -> Workflow:
    """Validate a dict (parsed TOML) into a :class:`Workflow`."""
    try:
        return Workflow.model_validate(data)
    except ValidationError as err:
        raise WorkflowError(_format_error(err, source)) from None


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge TOML tables: tables merge key by key, everything else replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_toml(path: Path | Any, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise WorkflowError(f"{source}: malformed TOML: {err}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise WorkflowError(f"{source}: cannot read: {err}") from None


def _resolve_raw(
    data: dict[str, Any], here: Path | None, source: str, depth: int = 0
) -> dict[str, Any]:
    """Apply ``extends = "NAME_OR_PATH"``: the named workflow (built-in name, or a path
    relative to the extending file) is loaded first and this file's keys override it."""
    base_ref = data.pop("extends", None)
    if base_ref is None:
        return data
    if not isinstance(base_ref, str):
        raise WorkflowError(f"{source}: extends: must be a workflow name or path")
    if depth > 8:
        raise WorkflowError(f"{source}: extends: chain too deep (a cycle?)")
    if "\0" in base_ref:
        raise WorkflowError(f"{source}: extends: must not contain a NUL character")
    candidate = (here / base_ref) if here is not None else Path(base_ref)
    if here is not None and candidate.is_file():
        base = _read_toml(candidate, str(candidate))
        base = _resolve_raw(base, candidate.parent, str(candidate), depth + 1)
    else:
        # a built-in name: only the files actually shipped, never a path built from the value
        if base_ref not in builtin_workflow_names():
            raise WorkflowError(
                f"{source}: extends: no workflow {base_ref!r} "
                f"(built-in: {', '.join(builtin_workflow_names())})"
            )
        f = resources.files("nmpc.workflows").joinpath(f"{base_ref}.toml")
        base = _resolve_raw(_read_toml(f, f"workflows/{base_ref}.toml"), None, base_ref, depth + 1)
    return _merge(base, data)


def load_workflow(path: str | Path) -> Workflow:
    """Read and validate a workflow TOML file.

    ``path`` may also be the name of a built-in workflow (``paper``, ``fast``, ``smoke``).
    A file may start from another workflow with ``extends = "paper"`` (or a relative
    path) and override only what differs.
    """
    if "\0" in str(path):
        raise WorkflowError("workflow path must not contain a NUL character")
    p = Path(path)
    if not p.is_file() and str(path) in builtin_workflow_names():
        return builtin_workflow(str(path))
    if not p.is_file():
        raise WorkflowError(f"workflow file not found: {p}")
    data = _resolve_raw(_read_toml(p, str(p)), p.parent, str(p))
    return parse_workflow(data, source=str(p))


def builtin_sweep_names() -> list[str]:
    """Names of the sweeps shipped with the package (``workflows/sweeps/NAME.toml``)."""
    root = resources.files("nmpc.workflows").joinpath("sweeps")
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


def builtin_workflow_names() -> list[str]:
    root = resources.files("nmpc.workflows")
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".toml"))


def builtin_workflow(name: str = "paper") -> Workflow:
    """A workflow shipped with the package (``workflows/NAME.toml``)."""
    if name not in builtin_workflow_names():
        raise WorkflowError(
            f"no built-in workflow {name!r} (available: {', '.join(builtin_workflow_names())})"
        )
    f = resources.files("nmpc.workflows").joinpath(f"{name}.toml")
    source = f"workflows/{name}.toml"
    return parse_workflow(_resolve_raw(_read_toml(f, source), None, source), source=source)
