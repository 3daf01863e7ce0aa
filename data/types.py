"""Shared data types: a batch of one-step transitions of the arm.

Arrays are float64 numpy in SI units, joint order 1..4; ``episode`` and ``k``
are int64 indices.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from nmpc import NmpcError

__all__ = ["Transitions"]

_VECTOR = ("q", "dq", "V", "q_next", "dq_next")
_SCALAR_F = ("t", "payload_mass")
_SCALAR_I = ("episode", "k")


@dataclass(frozen=True)
class Transitions:
    """``N`` sampling steps ``(q, dq, V) -> (q_next, dq_next)``.

    Attributes
    ----------
    episode, k : (N,) int64
        Episode index and step index within the episode [-].
    t : (N,) float64
        Time of the step within its episode [s] (``t = k * Ts``).
    q, dq : (N, 4) float64
        Joint positions [rad] and velocities [rad/s] at step ``k``.
    V : (N, 4) float64
        Motor voltages held from ``t`` to ``t + Ts`` [V].
    q_next, dq_next : (N, 4) float64
        Joint positions [rad] and velocities [rad/s] at step ``k + 1``.
    payload_mass : (N,) float64
        Tip payload during the step [kg].
    """

    episode: np.ndarray
    k: np.ndarray
    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    V: np.ndarray
    q_next: np.ndarray
    dq_next: np.ndarray
    payload_mass: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            name = f.name
            dtype = np.int64 if name in _SCALAR_I else np.float64
            arr = np.ascontiguousarray(getattr(self, name), dtype=dtype)
            want = (4,) if name in _VECTOR else ()
            if arr.ndim != 1 + len(want) or arr.shape[1:] != want:
                raise NmpcError(
                    f"Transitions.{name}: expected shape (N{', 4' if want else ''}), got {arr.shape}"
                )
            if n is None:
                n = arr.shape[0]
            elif arr.shape[0] != n:
                raise NmpcError(f"Transitions.{name}: {arr.shape[0]} rows, expected {n}")
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def concat(cls, parts: list[Transitions]) -> Transitions:
        """Rows of ``parts`` one after the other."""
        if not parts:
            raise NmpcError("Transitions.concat needs at least one batch")
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    def select(self, mask: np.ndarray) -> Transitions:
        """The rows where boolean ``mask`` is true (or the given integer indices)."""
        return Transitions(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})
