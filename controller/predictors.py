"""Prediction models for the NMPC: the :class:`Predictor` protocol, the oracle
(true plant, FMU state rollouts with finite-difference Jacobians) and a linear
toy with an exact closed form, for tests.

Shapes: ``q0``, ``dq0`` (4,) [rad, rad/s]; ``V`` (Np, 4) [V] applied at
k..k+Np-1, each held for ``Ts``; predictions at k+1..k+Np. Jacobians
``dq_dV[j, i, l, m] = d q_i(k+j+1) / d V_m(k+l)``, shape (Np, 4, Np, 4).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from nmpc import NmpcError

__all__ = ["Predictor", "LinearToyPredictor", "OraclePredictor"]


@runtime_checkable
class Predictor(Protocol):
    """What the NMPC needs from a prediction model."""

    @property
    def Ts(self) -> float:
        """Sampling time of the predictions [s]."""
        ...

    def rollout(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted q, dq (Np, 4) for inputs V (Np, 4)."""
        ...

    def rollout_jac(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """q, dq (Np, 4) and d q / d V, d dq / d V (Np, 4, Np, 4)."""
        ...


def _check_V(V: np.ndarray) -> np.ndarray:
    V = np.asarray(V, dtype=float)
    if V.ndim != 2 or V.shape[1] != 4 or V.shape[0] < 1:
        raise NmpcError(f"V must have shape (Np, 4), got {V.shape}")
    return V


class LinearToyPredictor:
    """Decoupled first-order servo per joint, discretised exactly (zero-order hold):

    ``ddq = (K V - dq) / tau`` with gain ``K`` [rad/(s V)] and time constant ``tau`` [s].
    Linear in V, so its Jacobians are exact and constant; it doubles as a toy plant
    (:meth:`step`) for closed-loop tests of the NMPC on an exactly known model.
    """

    def __init__(self, Ts: float, gain: float | np.ndarray = 0.29, tau: float | np.ndarray = 0.05):
        if not Ts > 0:
            raise NmpcError("Ts must be positive")
        self.Ts = float(Ts)
        self.gain = np.broadcast_to(np.asarray(gain, dtype=float), (4,)).copy()
        self.tau = np.broadcast_to(np.asarray(tau, dtype=float), (4,)).copy()
        e = np.exp(-self.Ts / self.tau)
        # x(k+1) = [q; dq] -> per joint: q+ = q + a dq + b V ; dq+ = e dq + c V
        self._a = self.tau * (1.0 - e)
        self._b = self.gain * (self.Ts - self.tau * (1.0 - e))
        self._e = e
        self._c = self.gain * (1.0 - e)

    def step(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sampling step: q, dq, V (4,) -> q(k+1), dq(k+1)."""
        q, dq, V = (np.asarray(x, dtype=float) for x in (q, dq, V))
        return q + self._a * dq + self._b * V, self._e * dq + self._c * V

    def rollout(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        V = _check_V(V)
        q, dq = np.asarray(q0, dtype=float).copy(), np.asarray(dq0, dtype=float).copy()
        Q, D = np.empty_like(V), np.empty_like(V)
        for j in range(V.shape[0]):
            q, dq = self.step(q, dq, V[j])
            Q[j], D[j] = q, dq
        return Q, D

    def rollout_jac(self, q0, dq0, V):
        V = _check_V(V)
        n = V.shape[0]
        Q, D = self.rollout(q0, dq0, V)
        dQ = np.zeros((n, 4, n, 4))
        dD = np.zeros((n, 4, n, 4))
        # response at step j (1-based j+1) to V(l): dq gets e^(j-l) c, q gets b + a c (1 + e + ... )
        for l in range(n):
            gq, gd = self._b.copy(), self._c.copy()
            for j in range(l, n):
                dQ[j, :, l, :] = np.diag(gq)
                dD[j, :, l, :] = np.diag(gd)
                gq = gq + self._a * gd
                gd = self._e * gd
        return Q, D, dQ, dD


class OraclePredictor:
    """The true plant as a predictor: rollouts of a dedicated FMU instance.

    The loop keeps it in step with the real plant by calling :meth:`sync` before each
    control step with the loop's ``Plant`` (its FMU state, parameters included, is
    copied through ``serialize_state``/``deserialize_state``) or with serialized
    state bytes. Without a sync, a rollout starts from ``reset(q0, dq0)`` with the
    construction parameters. Jacobians are one-sided finite differences of the
    voltages (step ``fd_step_V``, taken inwards at the saturation bounds), reusing
    the nominal states at each step so that perturbing V(k+l) costs Np - l steps.
    """

    def __init__(
        self,
        fmu_path: Any = None,
        Ts: float = 0.5,
        params: dict[str, float] | None = None,
        solver_step: float = 1e-3,
        fd_step_V: float = 1e-4,
        V_max: float = 24.0,
        plant: Any = None,
    ):
        if not Ts > 0:
            raise NmpcError("Ts must be positive")
        if plant is None:
            from nmpc.plant_fmu.plant import Plant

            plant = Plant(fmu_path, params=params, solver_step=solver_step)
        self.plant = plant
        self.Ts = float(Ts)
        self.fd_step_V = float(fd_step_V)
        self.V_max = float(V_max)
        self._state: Any = None
        self.rollouts = 0  # plant steps taken [-], for benchmarks

    def sync(self, source: Any, params: dict[str, float] | None = None) -> None:
        """Take the current state of ``source`` (a ``Plant`` or serialized state bytes);
        with ``params``, those parameter values instead of the source's."""
        data = (
            source
            if isinstance(source, (bytes, bytearray))
            else source.serialize_state(source.get_state())
        )
        self._state = self.plant.deserialize_state(bytes(data))
        if params:
            self.plant.set_state(self._state)
            self.plant.set_params(params)
            self._state = self.plant.get_state()

    def _start(self, q0: np.ndarray, dq0: np.ndarray) -> Any:
        if self._state is None:
            self.plant.reset(np.asarray(q0, dtype=float), np.asarray(dq0, dtype=float))
            return self.plant.get_state()
        return self._state

    def _run(self, state: Any, V: np.ndarray, keep: int) -> tuple[np.ndarray, np.ndarray, list]:
        """Step from ``state`` through ``V``; the states before the first ``keep`` steps too."""
        self.plant.set_state(state)
        Q, D, S = np.empty_like(V), np.empty_like(V), []
        for j in range(V.shape[0]):
            if j < keep:
                S.append(self.plant.get_state())
            m = self.plant.step(V[j], self.Ts)
            Q[j], D[j] = m.q, m.dq
        self.rollouts += V.shape[0]
        return Q, D, S

    def rollout(
        self, q0: np.ndarray, dq0: np.ndarray, V: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        V = _check_V(V)
        Q, D, _ = self._run(self._start(q0, dq0), V, keep=0)
        return Q, D

    def rollout_jac(self, q0, dq0, V):
        V = _check_V(V)
        n = V.shape[0]
        Q, D, states = self._run(self._start(q0, dq0), V, keep=n)
        dQ = np.zeros((n, 4, n, 4))
        dD = np.zeros((n, 4, n, 4))
        h = self.fd_step_V
        for l in range(n):
            for m in range(4):
                Vp = V[l:].copy()
                step = -h if V[l, m] + h > self.V_max else h
                Vp[0, m] += step
                Qp, Dp, _ = self._run(states[l], Vp, keep=0)
                dQ[l:, :, l, m] = (Qp - Q[l:]) / step
                dD[l:, :, l, m] = (Dp - D[l:]) / step
        return Q, D, dQ, dD

    def rollout_jac_held(self, q0, dq0, V, Nc: int):
        """q, dq (Np, 4) and their derivatives w.r.t. the NMPC's decision vector ``u``
        (4 Nc,), with ``V(k+j) = u[min(j, Nc - 1)]`` (``V`` must hold its last ``Np - Nc + 1``
        rows equal): ``dq_du``, ``ddq_du`` (Np, 4, 4 Nc).

        The same one-sided differences as :meth:`rollout_jac` mapped to ``u``, but each
        block of ``u`` is perturbed once: block ``b < Nc - 1`` perturbs ``V(k+b)``, the last
        perturbs the held inputs ``V(k+Nc-1..k+Np-1)`` together. That is 4 Nc perturbed
        rollouts instead of 4 Np (at Np = 10, Nc = 2: 86 plant steps instead of 230)."""
        V = _check_V(V)
        n = V.shape[0]
        Nc = int(Nc)
        if not 1 <= Nc <= n:
            raise NmpcError(f"Nc must be in 1..{n}, got {Nc}")
        if not np.array_equal(V[Nc - 1 :], np.broadcast_to(V[Nc - 1], (n - Nc + 1, 4))):
            raise NmpcError("V must hold its inputs from step Nc - 1 on")
        Q, D, states = self._run(self._start(q0, dq0), V, keep=Nc)
        dQ = np.zeros((n, 4, 4 * Nc))
        dD = np.zeros((n, 4, 4 * Nc))
        h = self.fd_step_V
        for b in range(Nc):
            rows = slice(0, 1) if b < Nc - 1 else slice(None)
            for m in range(4):
                Vp = V[b:].copy()
                step = -h if V[b, m] + h > self.V_max else h
                Vp[rows, m] += step
                Qp, Dp, _ = self._run(states[b], Vp, keep=0)
                dQ[b:, :, 4 * b + m] = (Qp - Q[b:]) / step
                dD[b:, :, 4 * b + m] = (Dp - D[b:]) / step
        return Q, D, dQ, dD

    def close(self) -> None:
        """Release the dedicated FMU instance."""
        self.plant.close()
