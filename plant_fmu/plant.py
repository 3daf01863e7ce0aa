"""``Plant``: the arm FMU stepped through fmpy's ``FMU2Slave`` (the only fmpy user).

The FMU is extracted and instantiated once; :meth:`Plant.reset` reuses the
instance (``fmi2Reset``). :meth:`Plant.step` holds the voltages for ``dt``
seconds and returns a :class:`Measurement`. The hot path calls the FMI
functions fmpy loaded with preallocated ctypes buffers, so one step costs a
few microseconds of Python on top of the FMU's own work.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import shutil
import tempfile
import weakref
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nmpc import NmpcError

__all__ = ["PARAMETER_NAMES", "Measurement", "Plant", "PlantError", "PlantState"]

_Q = ("q1", "q2", "q3", "q4")
_DQ = ("dq1", "dq2", "dq3", "dq4")
_DDQ = ("ddq1", "ddq2", "ddq3", "ddq4")
_EE = ("ee_x", "ee_y", "ee_z")
_V = ("V1", "V2", "V3", "V4")
_Q0 = ("q1_0", "q2_0", "q3_0", "q4_0")
_DQ0 = ("dq1_0", "dq2_0", "dq3_0", "dq4_0")

#: Tunable parameters plus ``solver_step`` (settable at :meth:`Plant.reset`).
PARAMETER_NAMES = (
    "payload_mass",
    "m2",
    "m3",
    "m4",
    "l2",
    "l3",
    "l4",
    "I1",
    "Ra",
    "KT",
    "KE",
    "Jm",
    "Bm",
    "r",
    "Dv",
    "Dd",
    "friction_eps",
    "V_max",
    "g",
    "solver_step",
)


class PlantError(NmpcError):
    """The FMU is missing/corrupt, a name is unknown, or an input is invalid."""


@dataclass(frozen=True)
class Measurement:
    """Plant output after a step: time [s], q [rad] (4,), dq [rad/s] (4,),
    ddq [rad/s^2] (4,) at the current state and input, ee [m] (3,) in the base frame."""

    t: float
    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    ee: np.ndarray


class PlantState:
    """Opaque snapshot of the whole FMU state (from :meth:`Plant.get_state`)."""

    __slots__ = ("__weakref__", "_fin", "_ptr", "_t")

    def __init__(self, ptr: ctypes.c_void_p, t: float) -> None:
        self._ptr = ptr
        self._t = t
        self._fin: Any = None


def _free_state(free_fn: Any, component: Any, ptr: ctypes.c_void_p) -> None:
    if ptr.value:
        free_fn(component, ctypes.byref(ptr))


class Plant:
    """The arm plant as an FMI 2.0 co-simulation FMU.

    ``fmu_path`` None builds (or reuses) the cached FMU via
    :func:`nmpc.plant_fmu.build.ensure_fmu`. ``params`` are FMU parameter
    names -> values (SI units), ``solver_step`` the internal RK4 step [s].
    """

    def __init__(
        self,
        fmu_path: str | Path | None = None,
        params: dict[str, float] | None = None,
        solver_step: float = 1e-3,
    ) -> None:
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave

        from nmpc.data.artefact import sha256_file

        if fmu_path is None:
            from nmpc.plant_fmu.build import ensure_fmu

            fmu_path = ensure_fmu()
        path = Path(fmu_path)
        if not path.is_file():
            raise PlantError(f"FMU not found: {path}")
        try:
            md = read_model_description(str(path), validate=False)
        except Exception as err:  # fmpy raises assorted errors for a bad archive
            raise PlantError(f"not a valid FMU: {path} ({type(err).__name__})") from None
        if md.coSimulation is None:
            raise PlantError(f"{path} has no co-simulation interface")
        self.fmu_path = path
        self.fmu_sha256: str = sha256_file(path)
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self._start = {v.name: float(v.start) for v in md.modelVariables if v.start is not None}
        missing = [n for n in (*_Q, *_DQ, *_DDQ, *_EE, *_V, *_Q0, *_DQ0) if n not in self._vr]
        if missing:
            raise PlantError(f"{path} lacks the variables {', '.join(missing)}")
        self._params: dict[str, float] = {
            n: self._start[n] for n in PARAMETER_NAMES if n in self._start
        }
        base = dict(params or {})
        base.setdefault("solver_step", solver_step)
        self._check_names(base)
        self._params.update({k: float(v) for k, v in base.items()})
        self._closed = True  # until the instance exists
        self._tmp = tempfile.mkdtemp(prefix="nmpc-plant-")
        try:
            with zipfile.ZipFile(path) as zf:
                zf.extractall(self._tmp)
            self._fmu = FMU2Slave(
                guid=md.guid,
                unzipDirectory=self._tmp,
                modelIdentifier=md.coSimulation.modelIdentifier,
                instanceName="plant",
            )
            self._fmu.instantiate()
        except Exception as err:
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise PlantError(f"cannot load FMU {path}: {type(err).__name__}: {err}") from None
        f = self._fmu._functions
        self._c = self._fmu.component
        self._set_real = f["fmi2SetReal"]
        self._get_real = f["fmi2GetReal"]
        self._do_step = f["fmi2DoStep"]
        self._free = f["fmi2FreeFMUstate"]
        vr_t = ctypes.c_uint * 4
        self._vr_in = vr_t(*(self._vr[n] for n in _V))
        self._v_in = (ctypes.c_double * 4)()
        out_names = (*_Q, *_DQ, *_DDQ, *_EE)
        self._vr_out = (ctypes.c_uint * len(out_names))(*(self._vr[n] for n in out_names))
        self._n_out = len(out_names)
        self._out = np.zeros(self._n_out)
        self._out_ptr = self._out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._states: weakref.WeakSet[PlantState] = weakref.WeakSet()
        self._t = 0.0
        self._initialized = False
        self._closed = False

    # -- helpers -----------------------------------------------------------
    def _check_names(self, params: dict[str, float]) -> None:
        bad = [k for k in params if k not in self._params]
        if bad:
            raise PlantError(
                f"unknown plant parameter(s) {', '.join(map(repr, bad))}; valid: {', '.join(self._params)}"
            )
        for k, v in params.items():
            try:
                fv = float(v)
            except (TypeError, ValueError):
                raise PlantError(f"plant parameter {k!r} must be a number, got {v!r}") from None
            if not math.isfinite(fv):
                raise PlantError(f"plant parameter {k!r} must be finite, got {fv}")

    def _alive(self) -> None:
        if self._closed:
            raise PlantError("the plant is closed")

    def _set(self, names: list[str], values: list[float]) -> None:
        from fmpy.fmi1 import FMICallException

        try:
            self._fmu.setReal([self._vr[n] for n in names], [float(v) for v in values])
        except FMICallException:
            raise PlantError(
                "the FMU rejected the values of " + ", ".join(names) + " (see its log)"
            ) from None

    def _measure(self) -> Measurement:
        if self._get_real(self._c, self._vr_out, self._n_out, self._out_ptr) != 0:
            raise PlantError("fmi2GetReal failed")
        o = self._out
        return Measurement(self._t, o[0:4].copy(), o[4:8].copy(), o[8:12].copy(), o[12:15].copy())

    @staticmethod
    def _vec(x: Any, n: int, what: str) -> np.ndarray:
        a = np.asarray(x, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise PlantError(f"{what} must have {n} entries, got shape {np.shape(x)}")
        if not np.all(np.isfinite(a)):
            raise PlantError(f"{what} must be finite, got {a.tolist()}")
        return a

    # -- public API ----------------------------------------------------------
    def reset(
        self, q0: Any, dq0: Any = None, params: dict[str, float] | None = None
    ) -> Measurement:
        """Restart at t = 0 from q0 [rad] (4,), dq0 [rad/s] (4,, default 0), with the
        parameters given here on top of those from the constructor/:meth:`set_params`."""
        self._alive()
        q = self._vec(q0, 4, "q0")
        dq = np.zeros(4) if dq0 is None else self._vec(dq0, 4, "dq0")
        if params:
            self._check_names(params)
            self._params.update({k: float(v) for k, v in params.items()})
        if self._initialized:
            self._fmu.reset()
        self._fmu.setupExperiment(startTime=0.0)
        names = [*self._params, *_Q0, *_DQ0]
        self._set(names, [*self._params.values(), *q, *dq])
        self._fmu.enterInitializationMode()
        self._fmu.exitInitializationMode()
        self._initialized = True
        self._t = 0.0
        return self._measure()

    def step(self, V: Any, dt: float) -> Measurement:
        """Hold the voltages V [V] (4,) for dt [s] > 0 and return the new measurement."""
        if not self._initialized:
            self._alive()
            raise PlantError("call reset() before step()")
        v = self._v_in
        try:
            v[0], v[1], v[2], v[3] = V
        except (TypeError, ValueError):
            raise PlantError(f"V must have 4 entries, got {V!r}") from None
        if not (
            math.isfinite(v[0])
            and math.isfinite(v[1])
            and math.isfinite(v[2])
            and math.isfinite(v[3])
        ):
            raise PlantError(f"voltage must be finite, got {list(v)}")
        if not (dt > 0.0 and math.isfinite(dt)):
            raise PlantError(f"step size dt must be finite and > 0, got {dt}")
        if self._set_real(self._c, self._vr_in, 4, v) != 0:
            raise PlantError("the FMU rejected the voltages")
        if self._do_step(self._c, self._t, dt, 1) != 0:
            raise PlantError(f"fmi2DoStep failed at t = {self._t} s")
        self._t += dt
        return self._measure()

    def set_params(self, params: dict[str, float]) -> None:
        """Set tunable parameters (SI units); they take effect at the next step.
        ``solver_step`` is fixed once running and is applied at the next :meth:`reset`."""
        self._alive()
        self._check_names(params)
        vals = {k: float(v) for k, v in params.items()}
        if self._initialized:
            live = {k: v for k, v in vals.items() if k != "solver_step"}
            if live:
                self._set(list(live), list(live.values()))
        self._params.update(vals)

    def get_params(self) -> dict[str, float]:
        """Current parameter values (name -> SI value)."""
        return dict(self._params)

    def get_state(self) -> PlantState:
        """Snapshot of the full FMU state (and the plant clock)."""
        self._alive()
        ptr = ctypes.c_void_p()
        if self._fmu._functions["fmi2GetFMUstate"](self._c, ctypes.byref(ptr)) != 0:
            raise PlantError("fmi2GetFMUstate failed")
        st = PlantState(ptr, self._t)
        st._fin = weakref.finalize(st, _free_state, self._free, self._c, ptr)
        self._states.add(st)
        return st

    def set_state(self, state: PlantState) -> None:
        """Restore a snapshot taken by :meth:`get_state` or :meth:`deserialize_state`."""
        self._alive()
        if not isinstance(state, PlantState) or state not in self._states:
            raise PlantError("not a state of this plant")
        if self._fmu._functions["fmi2SetFMUstate"](self._c, state._ptr) != 0:
            raise PlantError("fmi2SetFMUstate failed")
        self._t = state._t
        self._initialized = True

    def serialize_state(self, state: PlantState) -> bytes:
        """Bytes of a state (FMI serialization, prefixed with the plant clock)."""
        self._alive()
        if not isinstance(state, PlantState) or state not in self._states:
            raise PlantError("not a state of this plant")
        return np.float64(state._t).tobytes() + self._fmu.serializeFMUstate(state._ptr)

    def deserialize_state(self, data: bytes) -> PlantState:
        """Inverse of :meth:`serialize_state`."""
        from fmpy.fmi1 import FMICallException

        self._alive()
        if not isinstance(data, (bytes, bytearray)) or len(data) < 8:
            raise PlantError("serialized plant state must be bytes")
        t = float(np.frombuffer(bytes(data[:8]), dtype=np.float64)[0])
        try:
            ptr = self._fmu.deSerializeFMUstate(bytes(data[8:]))
        except FMICallException:
            raise PlantError("not a serialized state of this FMU") from None
        st = PlantState(ptr, t)
        st._fin = weakref.finalize(st, _free_state, self._free, self._c, ptr)
        self._states.add(st)
        return st

    @property
    def t(self) -> float:
        """Plant time [s]."""
        return self._t

    def close(self) -> None:
        """Free the FMU instance and its extracted files (idempotent)."""
        if self._closed:
            return
        for st in list(self._states):
            if st._fin is not None:
                st._fin()
        try:
            if self._initialized:
                self._fmu.terminate()
        except Exception:
            pass
        try:
            self._fmu.freeInstance()
        finally:
            self._closed = True
            self._initialized = False
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> Plant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()
