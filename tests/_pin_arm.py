"""Independent rigid-body model of the arm in Pinocchio (test oracle for the FMU)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

DEFAULTS = {
    "payload_mass": 0.0,
    "m2": 0.5,
    "m3": 0.4,
    "m4": 0.3,
    "l2": 0.5,
    "l3": 0.4,
    "l4": 0.3,
    "I1": 0.005,
    "Ra": 0.25,
    "KT": 0.0688,
    "KE": 0.0688,
    "Jm": 5e-5,
    "Bm": 1e-4,
    "r": 0.02,
    "Dv": 0.2,
    "Dd": 0.5,
    "friction_eps": 0.01,
    "V_max": 24.0,
    "g": 9.81,
}


def _rod(m: float, l: float) -> pin.Inertia:
    """Slender rod along x from 0 to l: m l^2/12 about y and z at the centre, 0 about x."""
    return pin.Inertia(
        m, np.array([l / 2, 0.0, 0.0]), np.diag([0.0, m * l * l / 12, m * l * l / 12])
    )


class PinArm:
    """The SPEC chain built joint by joint from the DH table, plus motors and friction."""

    def __init__(self, armature: bool = True, **params: float) -> None:
        p = {**DEFAULTS, **params}
        self.p = p
        model = pin.Model()
        rx90 = pin.SE3(pin.utils.rotate("x", np.pi / 2), np.zeros(3))
        j1 = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "j1")
        model.appendBodyToJoint(
            j1, pin.Inertia(0.0, np.zeros(3), np.diag([0.0, 0.0, p["I1"]])), pin.SE3.Identity()
        )
        j2 = model.addJoint(j1, pin.JointModelRZ(), rx90, "j2")  # link 1: alpha = 90 deg, a = 0
        model.appendBodyToJoint(j2, _rod(p["m2"], p["l2"]), pin.SE3.Identity())
        j3 = model.addJoint(
            j2, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([p["l2"], 0, 0])), "j3"
        )
        model.appendBodyToJoint(j3, _rod(p["m3"], p["l3"]), pin.SE3.Identity())
        j4 = model.addJoint(
            j3, pin.JointModelRZ(), pin.SE3(np.eye(3), np.array([p["l3"], 0, 0])), "j4"
        )
        tip = pin.Inertia(p["payload_mass"], np.array([p["l4"], 0, 0]), np.zeros((3, 3)))
        model.appendBodyToJoint(j4, _rod(p["m4"], p["l4"]) + tip, pin.SE3.Identity())
        model.addFrame(
            pin.Frame(
                "ee", j4, pin.SE3(np.eye(3), np.array([p["l4"], 0, 0])), pin.FrameType.OP_FRAME
            )
        )
        model.gravity.linear = np.array([0.0, 0.0, -p["g"]])
        self.Ja = p["Jm"] / p["r"] ** 2
        if armature:
            model.armature = np.full(4, self.Ja)
        self.model, self.data = model, model.createData()
        self.b = (p["Bm"] + p["KE"] * p["KT"] / p["Ra"]) / p["r"] ** 2 + p["Dv"]
        self.ku = p["KT"] / (p["Ra"] * p["r"])

    def tau(self, dq: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Motor torque minus motor damping and joint friction [N m]."""
        p = self.p
        u = np.clip(V, -p["V_max"], p["V_max"])
        return self.ku * u - self.b * dq - p["Dd"] * np.tanh(dq / p["friction_eps"])

    def ddq(self, q: np.ndarray, dq: np.ndarray, V: np.ndarray) -> np.ndarray:
        return pin.aba(self.model, self.data, q, dq, self.tau(dq, V)).copy()

    def ee(self, q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.model.getFrameId("ee")].translation.copy()

    def energy(self, q: np.ndarray, dq: np.ndarray) -> float:
        """Kinetic (links + rotor armature) plus potential energy [J] (model built without armature)."""
        kin = pin.computeKineticEnergy(self.model, self.data, q, dq)
        pot = pin.computePotentialEnergy(self.model, self.data, q)
        return float(kin + pot + 0.5 * self.Ja * dq @ dq)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()
