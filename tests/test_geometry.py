"""Geometry: FK vs eq. 1 and Pinocchio-free DH products, Jacobians vs finite
differences, capsule distances vs brute-force sampling, inverse kinematics."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller import geometry as G


def _dh(alpha: float, a: float, d: float, theta: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0, sa, ca, d],
            [0, 0, 0, 1],
        ]
    )


def _dh_points(q: np.ndarray, arm: G.Arm) -> np.ndarray:
    T = np.eye(4)
    pts = []
    for alpha, a, th in zip((np.pi / 2, 0, 0, 0), (0, arm.l2, arm.l3, arm.l4), q, strict=True):
        T = T @ _dh(alpha, a, 0.0, th)
        pts.append(T[:3, 3].copy())
    return np.array(pts)


def test_fk_matches_dh_chain_and_eq1(rng: np.random.Generator) -> None:
    arm = G.Arm()
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 4)
        assert np.allclose(G.link_points(q, arm), _dh_points(q, arm), atol=1e-12)
        c1, s1 = np.cos(q[0]), np.sin(q[0])
        p2, p23, p234 = q[1], q[1] + q[2], q[1] + q[2] + q[3]
        r = 0.5 * np.cos(p2) + 0.4 * np.cos(p23) + 0.3 * np.cos(p234)
        z = 0.5 * np.sin(p2) + 0.4 * np.sin(p23) + 0.3 * np.sin(p234)
        assert np.allclose(G.end_effector(q, arm), [c1 * r, s1 * r, z], atol=1e-12)


def test_point_jacobians_vs_finite_differences(rng: np.random.Generator) -> None:
    arm = G.Arm(0.6, 0.35, 0.25)
    q = rng.uniform(-2, 2, (5, 4))
    pts, J = G.link_points_jac(q, arm)
    h = 1e-6
    for k in range(4):
        dq = np.zeros(4)
        dq[k] = h
        fd = (G.link_points(q + dq, arm) - G.link_points(q - dq, arm)) / (2 * h)
        assert np.allclose(J[..., k], fd, atol=1e-8)
    ee, Je = G.end_effector_jac(q, arm)
    assert np.allclose(ee, pts[:, 3]) and np.allclose(Je, J[:, 3])


def test_segment_sphere_distance_vs_brute_force(rng: np.random.Generator) -> None:
    a = rng.normal(size=(6, 3))
    b = a + rng.normal(size=(6, 3))
    b[0] = a[0]  # a degenerate (zero-length) segment
    centers = rng.normal(size=(5, 3)) * 1.5
    radii = rng.uniform(0.05, 0.3, 5)
    d, _, _ = G.segment_sphere_distance(a, b, centers, radii, 0.02)
    s = np.linspace(0, 1, 20001)
    for i in range(6):
        seg = a[i] + s[:, None] * (b[i] - a[i])
        for m in range(5):
            brute = np.linalg.norm(seg - centers[m], axis=1).min() - radii[m] - 0.02
            assert d[i, m] == pytest.approx(brute, abs=1e-6)
            # the surface distance is also the distance between sampled surface points
            assert d[i, m] <= brute + 1e-12


def test_clearance_gradient_vs_finite_differences(rng: np.random.Generator) -> None:
    arm = G.Arm()
    obs = G.Spheres(rng.uniform(-0.6, 0.6, (4, 3)), rng.uniform(0.05, 0.1, 4))
    q = rng.uniform(-1.5, 1.5, (7, 4))
    d, g = G.clearances_jac(q, obs, arm)
    assert d.shape == (7, 3, 4) and g.shape == (7, 3, 4, 4)
    h = 1e-7
    for k in range(4):
        dq = np.zeros(4)
        dq[k] = h
        fd = (G.clearances(q + dq, obs, arm) - G.clearances(q - dq, obs, arm)) / (2 * h)
        assert np.allclose(g[..., k], fd, atol=1e-6)
    assert np.allclose(G.min_clearance(q, obs, arm), d.min(axis=(1, 2)))


def test_inverse_kinematics_reaches_target_near_preference() -> None:
    arm = G.Arm()
    target = np.array([0.5, -0.3, 0.5])
    pref = np.radians([0.0, 60.0, -60.0, -60.0])
    q = G.inverse_kinematics(target, pref, arm)
    assert np.allclose(G.end_effector(q, arm), target, atol=1e-7)
    # a random other posture on the same target is farther from the preference
    q_other = G.inverse_kinematics(target, np.radians([0.0, 10.0, 40.0, -120.0]), arm)
    assert np.allclose(G.end_effector(q_other, arm), target, atol=1e-7)
    assert np.linalg.norm(q - pref) <= np.linalg.norm(q_other - pref) + 1e-9


def test_inverse_kinematics_out_of_reach() -> None:
    with pytest.raises(NmpcError, match="reach"):
        G.inverse_kinematics([1.0, 1.0, 0.0], np.zeros(4))


def test_spheres_validation() -> None:
    with pytest.raises(NmpcError):
        G.Spheres(np.zeros((2, 3)), np.array([0.1]))
    with pytest.raises(NmpcError):
        G.Spheres(np.zeros((1, 3)), np.array([-0.1]))
