"""Polyline paths: arc length, moving reference, distance to the geometry."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller.path import PolylinePath

RECT = [(0.5, -0.3, 0.5), (0.5, 0.3, 0.5), (0.5, 0.3, 0.1), (0.5, -0.3, 0.1)]


def test_rectangle_length_speed_and_corners() -> None:
    p = PolylinePath(RECT, closed=True, lap_time_s=25.0)
    assert p.length == pytest.approx(2.0)
    assert p.speed == pytest.approx(0.08)
    # corners at the times the constant-speed point reaches them
    for s, corner in zip((0.0, 0.6, 1.0, 1.6, 2.0), RECT + [RECT[0]], strict=True):
        assert np.allclose(p.reference(s / 0.08), corner)
    assert np.allclose(p.reference(25.0 + 3.0), p.reference(3.0))  # wraps after a lap
    assert np.allclose(p.reference(1.0), [0.5, -0.22, 0.5])


def test_reference_moves_at_constant_speed(rng: np.random.Generator) -> None:
    p = PolylinePath(RECT, closed=True, lap_time_s=25.0)
    t = np.linspace(0, 50, 50001)
    steps = np.linalg.norm(np.diff(p.reference(t), axis=0), axis=1)
    # straight pieces move exactly speed*dt; pieces over a corner cut it slightly
    assert np.allclose(np.median(steps), 0.08 * 1e-3)
    assert steps.max() <= 0.08 * 1e-3 + 1e-12
    assert np.allclose(p.distance(p.reference(rng.uniform(0, 25, 100))), 0.0, atol=1e-12)


def test_open_path_stops_at_the_end() -> None:
    p = PolylinePath([(0, 0, 0), (1, 0, 0)], closed=False, lap_time_s=10.0)
    assert np.allclose(p.reference(20.0), [1, 0, 0])
    assert np.allclose(p.reference(-1.0), [0, 0, 0])


def test_distance_vs_dense_sampling(rng: np.random.Generator) -> None:
    p = PolylinePath(RECT, closed=True, lap_time_s=25.0)
    dense = p.point_at(np.linspace(0, p.length, 200001))
    pts = rng.uniform(-0.2, 1.0, (30, 3))
    brute = np.linalg.norm(pts[:, None, :] - dense[None], axis=2).min(axis=1)
    assert np.allclose(p.distance(pts), brute, atol=1e-5)
    assert p.distance(pts).shape == (30,)


def test_bad_paths() -> None:
    with pytest.raises(NmpcError):
        PolylinePath([(0, 0, 0)])
    with pytest.raises(NmpcError, match="zero-length"):
        PolylinePath([(0, 0, 0), (0, 0, 0), (1, 0, 0)], closed=False)
    with pytest.raises(NmpcError):
        PolylinePath(RECT, lap_time_s=0.0)
