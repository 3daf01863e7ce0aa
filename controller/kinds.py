"""The controller kinds (one table that the schema, the pipeline and the closed loop read)
and :class:`ControlStep`, the result every controller's ``step`` returns.

Each kind says what it needs and what it knows, so that no module keeps its own list:

========  ===========  ======  ===========  =================================================
kind      needs model  learns  knows plant  what it is
========  ===========  ======  ===========  =================================================
neuro     yes          yes     no           the paper's method: NMPC on the MLPs, online learning
frozen    yes          no      no           the same NMPC on the pretrained MLPs, no learning
oracle    no           no      yes          the same NMPC on the true plant (FMU rollouts)
oracle_late no         no      yes          the oracle, told of a parameter change one period late
jacobian  no           no      motors+kin.  classical pseudo-inverse with null-space avoidance
qpik      no           no      motors+kin.  QP differential IK with velocity-damper collision constraints
dompc     yes          no      no           the frozen NMPC's problem in do-mpc, solved by IPOPT
========  ===========  ======  ===========  =================================================

This module imports nothing heavy: :mod:`nmpc.workflows.schema` validates against it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nmpc import NmpcError

__all__ = ["ControllerKind", "KINDS", "CONTROLLERS", "controller_kind", "ControlStep"]


@dataclass(kw_only=True)
class ControlStep:
    """What the closed loop reads of one control step (NMPC and baselines alike).

    ``V`` (4,) [V] is applied now; ``cost`` is the controller's objective (NaN when none);
    ``status`` is ``"ok"``, ``"infeasible"`` or ``"fallback"``; ``solver_status`` says why
    (empty when nothing to say); ``fallback`` is set when a safe input replaced the
    controller's own; ``predicted_q`` (4,) [rad] is the one-step prediction of q(k+1),
    or None for a controller that predicts nothing; ``clearance_margin`` [m] is the extra
    clearance the controller asked of its predictions at this step (the NMPC's safety tube),
    ``joint_margin_deg`` [deg] the largest tightening of its joint-position bounds (the
    joint-limit tube), ``velocity_margin_deg_s`` [deg/s] the lowering of its velocity bound
    (the velocity tube). ``solve_time_s`` is the wall time from the measurement to ``V``;
    ``prepare_time_s`` the time spent after that, within the step, on the next step (the
    preparation phase of a split real-time iteration; 0 for the others).
    """

    V: np.ndarray
    cost: float
    status: str
    iterations: int
    solve_time_s: float
    solver_status: str = ""
    fallback: bool = False
    predicted_q: np.ndarray | None = None
    clearance_margin: float = 0.0
    joint_margin_deg: float = 0.0
    velocity_margin_deg_s: float = 0.0
    prepare_time_s: float = 0.0


@dataclass(frozen=True)
class ControllerKind:
    """What a controller kind needs and knows.

    ``needs_model``: reads a trained model directory; ``learns``: trains it online
    (the ``[online]`` section matters); ``knows_plant``: reads plant parameters (the
    oracle all of them, the Jacobian and QP-IK baselines the motor constants and kinematics);
    ``nmpc``: an NMPC (logs the NMPC cost and solver statistics).
    """

    name: str
    needs_model: bool
    learns: bool
    knows_plant: bool
    nmpc: bool
    description: str


KINDS: dict[str, ControllerKind] = {
    k.name: k
    for k in (
        ControllerKind("neuro", True, True, False, True, "NMPC on the MLPs with online learning"),
        ControllerKind("frozen", True, False, False, True, "NMPC on the pretrained MLPs"),
        ControllerKind("oracle", False, False, True, True, "NMPC on the true plant (FMU)"),
        ControllerKind(
            "oracle_late",
            False,
            False,
            True,
            True,
            "the oracle, told of a plant change one control period late",
        ),
        ControllerKind(
            "jacobian", False, False, True, False, "pseudo-inverse with null-space avoidance"
        ),
        ControllerKind(
            "qpik", False, False, True, False, "QP differential IK, hard collision constraints"
        ),
        ControllerKind(
            "dompc", True, False, False, True, "the same NMPC in do-mpc (IPOPT), frozen MLPs"
        ),
    )
}

CONTROLLERS: tuple[str, ...] = tuple(KINDS)
"""Names of every controller kind, in table order."""


def controller_kind(name: str) -> ControllerKind:
    """The kind ``name``; an :class:`~nmpc.NmpcError` naming the known ones otherwise."""
    try:
        return KINDS[name]
    except KeyError:
        raise NmpcError(f"unknown controller {name!r} (one of {', '.join(CONTROLLERS)})") from None
