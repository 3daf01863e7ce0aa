"""The FMU's dynamics against an independent rigid-body implementation (Pinocchio)."""

from __future__ import annotations

import shutil
import tempfile
import zipfile

import numpy as np
import pytest
from scipy.integrate import solve_ivp

pin = pytest.importorskip("pinocchio")

from _pin_arm import PinArm  # noqa: E402 -- after the importorskip

_V = ["V1", "V2", "V3", "V4"]
_OUT = ["ddq1", "ddq2", "ddq3", "ddq4", "ee_x", "ee_y", "ee_z"]


@pytest.fixture
def raw_fmu(fmu_path):
    """The FMU driven directly through fmpy (to read ddq at a set state and input)."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu_path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    tmp = tempfile.mkdtemp()
    with zipfile.ZipFile(fmu_path) as zf:
        zf.extractall(tmp)
    fmu = FMU2Slave(
        guid=md.guid, unzipDirectory=tmp, modelIdentifier=md.coSimulation.modelIdentifier
    )
    fmu.instantiate()

    def accel(q, dq, V, params):
        fmu.reset()
        fmu.setupExperiment(startTime=0.0)
        names = [*params, "q1_0", "q2_0", "q3_0", "q4_0", "dq1_0", "dq2_0", "dq3_0", "dq4_0", *_V]
        fmu.setReal([vr[n] for n in names], [*params.values(), *q, *dq, *V])
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        out = np.array(fmu.getReal([vr[n] for n in _OUT]))
        return out[:4], out[4:]

    yield accel
    fmu.freeInstance()
    shutil.rmtree(tmp, ignore_errors=True)


def test_ddq_matches_pinocchio_for_random_states_inputs_payloads(raw_fmu, rng):
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 4)
        dq = rng.uniform(-7.0, 7.0, 4)
        V = rng.uniform(-30.0, 30.0, 4)  # beyond +-24 V: saturation is part of the model
        params = {
            "payload_mass": float(rng.uniform(0.0, 20.0)),
            "l3": float(rng.uniform(0.2, 0.6)),
            "m4": float(rng.uniform(0.1, 1.0)),
            "I1": float(rng.uniform(0.0, 0.05)),
        }
        ddq, ee = raw_fmu(q, dq, V, params)
        arm = PinArm(**params)
        ref = arm.ddq(q, dq, V)
        err = np.max(np.abs(ddq - ref)) / max(np.max(np.abs(ref)), 1e-12)
        worst = max(worst, err)
        np.testing.assert_allclose(ee, arm.ee(q), atol=1e-14)
    assert worst <= 1e-8, worst


@pytest.mark.parametrize(
    "solver_step,Dd,tol", [(1e-3, 0.5, 1e-5), (2.5e-4, 0.5, 1e-6), (1e-3, 0.0, 1e-6)]
)
def test_trajectory_matches_ode_solve_of_pinocchio_dynamics(plant, rng, solver_step, Dd, tol):
    # With Coulomb friction, a joint crossing zero speed passes the tanh zone
    # (friction_eps = 0.01 rad/s, i.e. 50 N m s/rad of extra damping), where RK4 at the
    # default 1 ms loses its 4th order: ~4e-6 rad over this run; 1e-6 needs 0.25 ms.
    # Without Coulomb friction RK4 at 1 ms is within ~1e-9 rad.
    arm = PinArm(payload_mass=2.0, Dd=Dd)
    q0 = np.array([0.3, 0.4, -0.6, 0.5])
    dq0 = np.array([0.5, -0.2, 0.3, 0.1])
    p = plant(params={"payload_mass": 2.0, "Dd": Dd}, solver_step=solver_step)
    p.reset(q0, dq0)
    worst = 0.0
    x = np.concatenate([q0, dq0])
    Ts = 0.25
    for _k in range(8):  # 2 s
        V = rng.uniform(-8.0, 8.0, 4)
        m = p.step(V, Ts)

        def rhs(_t, y, V=V):
            return np.concatenate([y[4:], arm.ddq(y[:4], y[4:], V)])

        sol = solve_ivp(rhs, (0.0, Ts), x, method="DOP853", rtol=1e-12, atol=1e-12)
        x = sol.y[:, -1]
        worst = max(worst, np.max(np.abs(m.q - x[:4])))
    print(f"solver_step {solver_step}: max |q - q_ode| = {worst:.2e} rad")
    assert worst <= tol, worst
    assert m.t == pytest.approx(2.0)


def test_energy_conserved_without_friction_damping_and_input(plant):
    # conservative setting: no joint friction (Dv = Dd = 0), no rotor damping (Bm = 0),
    # no back-EMF damping (KE = 0) and no input (V = 0)
    params = {"Dv": 0.0, "Dd": 0.0, "Bm": 0.0, "KE": 0.0, "payload_mass": 1.0}
    arm = PinArm(armature=False, **params)
    p = plant(params=params)
    q0, dq0 = np.array([0.2, 0.3, -0.4, 0.6]), np.array([1.0, -0.5, 0.8, 0.0])
    m = p.reset(q0, dq0)
    e0 = arm.energy(m.q, m.dq)
    drift = 0.0
    for _ in range(50):  # 5 s
        m = p.step(np.zeros(4), 0.1)
        drift = max(drift, abs(arm.energy(m.q, m.dq) - e0) / abs(e0))
    assert np.max(np.abs(m.q - q0)) > 0.1  # it did move
    assert drift <= 1e-6, drift


def test_holding_voltage_from_gravity_keeps_the_arm_at_rest(plant):
    q0 = np.array([0.4, 0.6, -0.9, 0.3])
    arm = PinArm(payload_mass=5.0)
    V = arm.gravity(q0) / arm.ku  # tau = G(q) at rest
    p = plant(params={"payload_mass": 5.0})
    p.reset(q0)
    for _ in range(6):
        m = p.step(V, 0.5)
    np.testing.assert_allclose(m.q, q0, atol=1e-9)
    np.testing.assert_allclose(m.dq, 0.0, atol=1e-9)


@pytest.mark.parametrize("friction", [True, False])
def test_joint1_steady_speed_at_24V(plant, friction):
    p0 = PinArm().p
    params = {} if friction else {"Dv": 0.0, "Dd": 0.0}
    pp = {**p0, **params}
    expected = (pp["KT"] * 24 / (pp["Ra"] * pp["r"]) - pp["Dd"]) / (
        (pp["Bm"] + pp["KE"] * pp["KT"] / pp["Ra"]) / pp["r"] ** 2 + pp["Dv"]
    )
    p = plant(params=params)
    p.reset([0.0, np.pi / 2, 0.0, 0.0])  # arm straight up: no gravity or centrifugal load
    for _ in range(4):
        m = p.step([24.0, 0.0, 0.0, 0.0], 0.5)
    assert m.dq[0] == pytest.approx(expected, rel=1e-9)
    assert np.degrees(m.dq[0]) == pytest.approx(395.4 if friction else 397.6, abs=0.1)
