"""Reference paths: polylines parameterised by arc length, a reference point
moving along them at constant speed, and the distance of a point to the path
geometry itself (independent of time). Lengths in metres, times in seconds."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from nmpc import NmpcError

if TYPE_CHECKING:
    from nmpc.workflows.schema import PathConfig

__all__ = ["PolylinePath", "Path", "Reference"]


@runtime_checkable
class Reference(Protocol):
    """Anything the controllers track: a reference point ``reference(t)`` -> (..., 3) [m]."""

    def reference(self, t: np.ndarray | float) -> np.ndarray: ...


class PolylinePath:
    """A polyline through ``waypoints`` (N, 3) [m], optionally closed, traversed once
    per ``lap_time_s`` [s] at constant speed starting at the first waypoint."""

    def __init__(
        self, waypoints: Sequence[Sequence[float]], closed: bool = True, lap_time_s: float = 25.0
    ):
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2:
            raise NmpcError("a path needs at least two 3-D waypoints")
        if not np.all(np.isfinite(w)):
            raise NmpcError("path waypoints must be finite")
        if not (np.isfinite(lap_time_s) and lap_time_s > 0):
            raise NmpcError("path lap_time_s must be positive")
        self.waypoints = w
        self.closed = bool(closed)
        self.lap_time_s = float(lap_time_s)
        corners = np.vstack([w, w[:1]]) if self.closed else w
        self._a = corners[:-1]
        self._ab = corners[1:] - corners[:-1]
        seg_len = np.linalg.norm(self._ab, axis=1)
        if np.any(seg_len <= 1e-12):
            raise NmpcError("path has repeated consecutive waypoints (a zero-length segment)")
        self._len = seg_len
        self._cum = np.concatenate([[0.0], np.cumsum(seg_len)])

    @classmethod
    def from_config(cls, cfg: PathConfig) -> PolylinePath:
        """From a :class:`~nmpc.workflows.schema.PathConfig`."""
        return cls(cfg.waypoints, cfg.closed, cfg.lap_time_s)

    @property
    def length(self) -> float:
        """Total arc length of one lap [m]."""
        return float(self._cum[-1])

    @property
    def speed(self) -> float:
        """Speed of the reference point [m/s]."""
        return self.length / self.lap_time_s

    def point_at(self, s: np.ndarray | float) -> np.ndarray:
        """Point(s) at arc length ``s`` [m], shape (..., 3). A closed path wraps around;
        an open one stays at its ends."""
        s = np.asarray(s, dtype=float)
        s = np.mod(s, self.length) if self.closed else np.clip(s, 0.0, self.length)
        i = np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self._len) - 1)
        u = np.clip((s - self._cum[i]) / self._len[i], 0.0, 1.0)
        return self._a[i] + u[..., None] * self._ab[i]

    def reference(self, t: np.ndarray | float) -> np.ndarray:
        """Reference point(s) at time ``t`` [s], shape (..., 3) [m]."""
        return self.point_at(np.asarray(t, dtype=float) * self.speed)

    position = reference  # alias used by the closed loop

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of point(s) (..., 3) to the path geometry, shape (...) [m]."""
        p = np.asarray(points, dtype=float)
        ap = p[..., None, :] - self._a  # (..., S, 3)
        u = np.clip(np.einsum("...sk,sk->...s", ap, self._ab) / self._len**2, 0.0, 1.0)
        diff = ap - u[..., None] * self._ab
        return np.sqrt(np.einsum("...sk,...sk->...s", diff, diff)).min(axis=-1)

    def sample(self, n: int) -> np.ndarray:
        """``n`` points (n, 3) evenly spaced by arc length over one lap (corners included
        when ``n`` is a multiple of the segment count and segments are equal)."""
        if n < 2:
            raise NmpcError("sample needs n >= 2")
        end = self.length * (1.0 - 1.0 / n) if self.closed else self.length
        return self.point_at(np.linspace(0.0, end, n))


Path = PolylinePath
"""Alias: ``nmpc.controller.path.Path`` is the polyline path."""
