"""The one MCAP module: the closed-loop run log (``nmpc simulate`` writes, ``nmpc report`` reads).

A run log is an MCAP file with

* JSON messages, one JSON schema per topic (SI units, log time = simulation
  time in ns):

  ==================  ==========  =====================================================
  topic               rate        fields
  ==================  ==========  =====================================================
  ``/plant/state``    log rate    ``t, q[4], dq[4], ee[3], payload_mass, links[5][3]``
  ``/control``        every Ts    ``t, V[4], cost, solver_status, iterations,
                                  solve_time_s, prepare_time_s, learn_time_s``
  ``/reference``      every Ts    ``t, ref[3], tracking_error_m, path_deviation_m``
  ``/clearance``      log rate    ``t, min_clearance_m, per_obstacle_m[]``
  ``/model/error``    every Ts    ``t, predicted_q[4], measured_q[4]``
  ``/events``         as needed   ``t, kind, detail{}``
  ==================  ==========  =====================================================

* a Foxglove 3-D scene on ``/scene`` (``foxglove.SceneUpdate``, protobuf): the
  obstacles (spheres) and the path (line) once at the start, from the workflow
  in the metadata; the arm (line strip through the joints, spheres at the joints)
  with every state sample; the end-effector trace in pieces of about one
  simulated second;
* the metadata record ``nmpc.run`` (written first): the resolved workflow JSON,
  scenario, controller, seed, sha256 of the FMU and model, package version; and
  ``nmpc.run.end`` (written by :meth:`RunWriter.close` / :meth:`RunWriter.abort`)
  with ``status`` ``complete`` or ``aborted``.

While a run is written the file is ``NAME.partial.mcap`` next to the final
``NAME.mcap``; it is flushed (chunk closed) at least every ``flush_every_s`` of
simulated time, so a process that dies leaves a readable partial file under
that name. :meth:`RunWriter.close` renames it to ``NAME.mcap``;
:meth:`RunWriter.abort` (called by the ``with`` block on an exception) closes
it and keeps the ``.partial.mcap`` name. :func:`read_run` reads complete,
aborted and truncated (no footer) files; the latter two give
``RunLog.truncated = True``.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nmpc import NmpcError, __version__
from nmpc.data.artefact import ArtefactError, check_output, sha256_file

__all__ = [
    "EVENT_PARAM_CHANGE",
    "EVENT_PAYLOAD_CHANGE",
    "EVENT_SAFETY_MARGIN",
    "EVENT_SOLVER_FALLBACK",
    "METADATA_NAME",
    "SCENE_TOPIC",
    "TOPICS",
    "ClearanceLog",
    "ControlLog",
    "ModelErrorLog",
    "ReferenceLog",
    "RunEvent",
    "RunLog",
    "StaticScene",
    "RunLogError",
    "RunWriter",
    "StateLog",
    "partial_path",
    "check_partial",
    "read_run",
]

METADATA_NAME = "nmpc.run"
_END_NAME = "nmpc.run.end"
SCENE_TOPIC = "/scene"
EVENT_PARAM_CHANGE = "parameter_change"
EVENT_PAYLOAD_CHANGE = "payload_change"
EVENT_SOLVER_FALLBACK = "solver_fallback"
EVENT_SAFETY_MARGIN = "safety_margin"
_FRAME = "world"


class RunLogError(NmpcError):
    """A run log that cannot be written or read."""


def _num(description: str) -> dict[str, Any]:
    # null stands for a non-finite value (NaN, inf), which JSON cannot hold
    return {"type": ["number", "null"], "description": description}


def _vec(n: int | None, description: str) -> dict[str, Any]:
    s: dict[str, Any] = {
        "type": "array",
        "items": {"type": ["number", "null"]},
        "description": description,
    }
    if n is not None:
        s["minItems"] = n
        s["maxItems"] = n
    return s


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props),
    }


_T = _num("simulation time [s]")

#: topic -> JSON schema of its messages.
TOPICS: dict[str, dict[str, Any]] = {
    "/plant/state": _schema(
        "nmpc.PlantState",
        {
            "t": _T,
            "q": _vec(4, "joint positions [rad]"),
            "dq": _vec(4, "joint velocities [rad/s]"),
            "ee": _vec(3, "end-effector position [m]"),
            "payload_mass": _num("tip payload [kg]"),
            "links": {
                "type": "array",
                "items": _vec(3, "point [m]"),
                "minItems": 5,
                "maxItems": 5,
                "description": "base, joints 2-4 and end effector positions [m]",
            },
        },
    ),
    "/control": _schema(
        "nmpc.Control",
        {
            "t": _T,
            "V": _vec(4, "motor voltages applied from t to t + Ts [V]"),
            "cost": _num("NMPC cost at the solution [-]"),
            "solver_status": {
                "type": "string",
                "description": "solver outcome (ok, max_iter, fallback, ...)",
            },
            "iterations": {"type": "integer", "description": "solver iterations [-]"},
            "solve_time_s": _num("wall time of the NMPC solve [s]"),
            "learn_time_s": _num("wall time of the online model update [s]"),
            "prepare_time_s": _num(
                "wall time after the input was decided, spent on preparing the next step's solve "
                "(split real-time iteration; 0 otherwise) [s]"
            ),
        },
    ),
    "/reference": _schema(
        "nmpc.Reference",
        {
            "t": _T,
            "ref": _vec(3, "reference point [m]"),
            "tracking_error_m": _num("distance end effector - reference point [m]"),
            "path_deviation_m": _num("distance end effector - path geometry [m]"),
        },
    ),
    "/clearance": _schema(
        "nmpc.Clearance",
        {
            "t": _T,
            "min_clearance_m": _num("smallest link-obstacle surface distance [m]"),
            "per_obstacle_m": _vec(None, "surface distance to each obstacle [m]"),
        },
    ),
    "/model/error": _schema(
        "nmpc.ModelError",
        {
            "t": _T,
            "predicted_q": _vec(4, "one-step prediction of q(t) made at t - Ts [rad]"),
            "measured_q": _vec(4, "measured q(t) [rad]"),
        },
    ),
    "/events": _schema(
        "nmpc.Event",
        {
            "t": _T,
            "kind": {
                "type": "string",
                "description": "parameter_change, payload_change, solver_fallback, ...",
            },
            "detail": {"type": "object", "description": "event parameters (SI units)"},
        },
    ),
}

_REQUIRED = ("/plant/state", "/control", "/reference", "/clearance")


def partial_path(path: str | Path) -> Path:
    """Where a run log lives while written or after a crash: ``NAME.mcap`` -> ``NAME.partial.mcap``."""
    p = Path(path)
    stem = p.name.removesuffix(".mcap")
    return p.with_name(f"{stem}.partial.mcap")


def check_partial(path: str | Path, force: bool) -> Path:
    """Refuse to start over a ``NAME.partial.mcap`` left by an interrupted run without ``force``."""
    part = partial_path(path)
    if (part.exists() or part.is_symlink()) and not force:
        raise ArtefactError(
            f"{part} exists (left by an interrupted run); keep it elsewhere or pass --force to overwrite it"
        )
    return part


def _ns(t: float) -> int:
    if not np.isfinite(t) or t < 0:
        raise RunLogError(f"log time must be finite and >= 0 s, got {t}")
    return int(round(float(t) * 1e9))


def _floats(x: Any, shape: tuple[int, ...], name: str) -> list:
    a = np.asarray(x, dtype=np.float64)
    if shape and a.shape != shape:
        raise RunLogError(f"{name}: expected shape {shape}, got {a.shape}")
    return a.tolist()


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, list):
        return [_finite(v) for v in x]
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    return x


def _json(msg: dict[str, Any]) -> bytes:
    """Strict JSON (readable by any JSON parser): non-finite numbers become null."""
    try:
        return json.dumps(msg, allow_nan=False, separators=(",", ":")).encode()
    except ValueError:
        return json.dumps(_finite(msg), allow_nan=False, separators=(",", ":")).encode()


def _meta_strings(metadata: dict[str, Any]) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in metadata.items():
        if isinstance(v, str):
            out[str(k)] = v
        elif isinstance(v, (dict, list, tuple)):
            out[str(k)] = json.dumps(v, sort_keys=True)
        else:
            out[str(k)] = str(v)
    out.setdefault("package_version", __version__)
    return out


@dataclass(frozen=True)
class StaticScene:
    """What the Foxglove scene draws once at the start: spheres ``centers`` (M, 3) [m] and
    ``radii`` (M,) [m], and the path through ``waypoints`` (N, 3) [m] (a loop if ``closed``)."""

    centers: np.ndarray
    radii: np.ndarray
    waypoints: np.ndarray
    closed: bool = True

    @classmethod
    def from_workflow_json(cls, wf: dict[str, Any]) -> StaticScene:
        """From a resolved workflow dict (``obstacles``, ``path``)."""
        obs = wf.get("obstacles", []) or []
        path = wf.get("path", {}) or {}
        return cls(
            np.array([o["center"] for o in obs], dtype=float).reshape(-1, 3),
            np.array([o["radius"] for o in obs], dtype=float),
            np.array(path.get("waypoints") or [], dtype=float).reshape(-1, 3),
            bool(path.get("closed", True)),
        )


class RunWriter:
    """Write one closed-loop run log (see the module docstring for the topics).

    Parameters
    ----------
    path : the final ``NAME.mcap``; refused if it exists unless ``force``.
    metadata : the ``nmpc.run`` record; string values (dicts/lists are JSON-encoded,
        numbers turned into strings). Expected keys: ``workflow`` (resolved workflow
        JSON), ``scenario``, ``controller``, ``seed``, ``fmu_sha256``, ``model_sha256``;
        ``package_version`` is added.
    scene : the obstacles and path of the Foxglove scene; None: read from ``workflow``.
    force : overwrite an existing ``path``.
    flush_every_s : close the current chunk and flush the file at least this often
        [s of simulated time].

    Use as a context manager: a normal exit calls :meth:`close` (rename to ``path``),
    an exception calls :meth:`abort` (keep ``NAME.partial.mcap``) and propagates.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, Any],
        force: bool = False,
        flush_every_s: float = 1.0,
        scene: StaticScene | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        if not flush_every_s > 0:
            raise RunLogError(f"flush_every_s must be > 0, got {flush_every_s}")
        self.path = check_output(path, force, kind="file")
        self.partial = check_partial(self.path, force)
        self.metadata = _meta_strings(metadata)
        if scene is None:
            try:
                scene = StaticScene.from_workflow_json(
                    json.loads(self.metadata.get("workflow", "{}"))
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise RunLogError(f"metadata 'workflow' has no readable scene: {err}") from None
        self._static_scene = scene
        self._flush_every_ns = _ns(flush_every_s)
        self._last_flush_ns = 0
        self._t_end_ns = 0
        self._closed = False
        try:
            # exclusive create without force: a second writer of the same log is refused
            self._file = open(self.partial, "wb" if force else "xb")  # noqa: SIM115 -- owned by the writer, closed in close()/abort()
        except FileExistsError:
            raise ArtefactError(
                f"{self.partial} exists (another run is writing it, or one was interrupted); "
                "pass --force to overwrite it"
            ) from None
        except OSError as err:
            raise ArtefactError(f"cannot write {self.partial}: {err.strerror}") from None
        self._w = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=f"nmpc-arm {__version__}")
        self._w.add_metadata(METADATA_NAME, self.metadata)
        self._ch: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        for topic, schema in TOPICS.items():
            sid = self._w.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._ch[topic] = self._w.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
            self._seq[topic] = 0
        self._init_scene()

    # -- JSON topics -------------------------------------------------------------------
    def _put(self, topic: str, t: float, msg: dict[str, Any]) -> None:
        if self._closed:
            raise RunLogError(f"{self.partial}: the run log is closed")
        ns = _ns(t)
        self._w.add_message(
            self._ch[topic],
            log_time=ns,
            publish_time=ns,
            data=_json(msg),
            sequence=self._seq[topic],
        )
        self._seq[topic] += 1
        self._t_end_ns = max(self._t_end_ns, ns)
        if ns - self._last_flush_ns >= self._flush_every_ns:
            self._flush(ns)

    def _flush(self, ns: int) -> None:
        self._emit_trace(ns)
        self._w.flush()
        self._last_flush_ns = ns

    def plant_state(
        self, t: float, q: Any, dq: Any, ee: Any, payload_mass: float, links: Any
    ) -> None:
        """``/plant/state`` at the log rate: q (4,) [rad], dq (4,) [rad/s], ee (3,) [m],
        payload [kg], links (5,3) [m] (base, joints 2-4, end effector). Also moves the
        arm in the Foxglove scene (no separate :meth:`scene` call needed)."""
        links_l = _floats(links, (5, 3), "links")
        self._put(
            "/plant/state",
            t,
            {
                "t": float(t),
                "q": _floats(q, (4,), "q"),
                "dq": _floats(dq, (4,), "dq"),
                "ee": _floats(ee, (3,), "ee"),
                "payload_mass": float(payload_mass),
                "links": links_l,
            },
        )
        self._scene_arm(t, np.asarray(links_l))

    def control(
        self,
        t: float,
        V: Any,
        cost: float,
        solver_status: str,
        iterations: int,
        solve_time_s: float,
        learn_time_s: float,
        prepare_time_s: float = 0.0,
    ) -> None:
        """``/control`` every Ts: V (4,) [V], cost [-], solver status, iterations, wall times [s]."""
        self._put(
            "/control",
            t,
            {
                "t": float(t),
                "V": _floats(V, (4,), "V"),
                "cost": float(cost),
                "solver_status": str(solver_status),
                "iterations": int(iterations),
                "solve_time_s": float(solve_time_s),
                "learn_time_s": float(learn_time_s),
                "prepare_time_s": float(prepare_time_s),
            },
        )

    def reference(
        self, t: float, ref: Any, tracking_error_m: float, path_deviation_m: float
    ) -> None:
        """``/reference`` every Ts: reference point (3,) [m], tracking error and path deviation [m]."""
        self._put(
            "/reference",
            t,
            {
                "t": float(t),
                "ref": _floats(ref, (3,), "ref"),
                "tracking_error_m": float(tracking_error_m),
                "path_deviation_m": float(path_deviation_m),
            },
        )

    def clearance(self, t: float, min_clearance_m: float, per_obstacle_m: Any) -> None:
        """``/clearance`` at the log rate: smallest and per-obstacle surface distances [m]."""
        per = np.atleast_1d(np.asarray(per_obstacle_m, dtype=np.float64))
        if per.ndim != 1:
            raise RunLogError(f"per_obstacle_m: expected a 1-D array, got shape {per.shape}")
        self._put(
            "/clearance",
            t,
            {
                "t": float(t),
                "min_clearance_m": float(min_clearance_m),
                "per_obstacle_m": per.tolist(),
            },
        )

    def model_error(self, t: float, predicted_q: Any, measured_q: Any) -> None:
        """``/model/error`` every Ts: one-step prediction of q(t) and the measured q(t) [rad]."""
        self._put(
            "/model/error",
            t,
            {
                "t": float(t),
                "predicted_q": _floats(predicted_q, (4,), "predicted_q"),
                "measured_q": _floats(measured_q, (4,), "measured_q"),
            },
        )

    def event(self, t: float, kind: str, detail: dict[str, Any] | None = None) -> None:
        """``/events``: ``parameter_change``/``payload_change`` (detail: the parameters set) or
        ``solver_fallback`` (detail: reason); detail must be JSON-able."""
        try:
            json.dumps(detail or {})
        except (TypeError, ValueError) as err:
            raise RunLogError(f"event detail is not JSON-able: {err}") from None
        self._put("/events", t, {"t": float(t), "kind": str(kind), "detail": dict(detail or {})})

    # -- Foxglove scene ----------------------------------------------------------------
    def _init_scene(self) -> None:
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from mcap_protobuf.schema import build_file_descriptor_set

        sid = self._w.register_schema(
            name=SceneUpdate.DESCRIPTOR.full_name,
            encoding="protobuf",
            data=build_file_descriptor_set(SceneUpdate).SerializeToString(),
        )
        self._ch[SCENE_TOPIC] = self._w.register_channel(
            topic=SCENE_TOPIC, message_encoding="protobuf", schema_id=sid
        )
        self._seq[SCENE_TOPIC] = 0
        self._trace: list[list[float]] = []
        self._trace_id = 0
        self._last_arm_ns = -1
        self._write_static_scene(0)

    def _put_scene(self, ns: int, entities: list) -> None:
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        msg = SceneUpdate(entities=entities)
        self._w.add_message(
            self._ch[SCENE_TOPIC],
            log_time=ns,
            publish_time=ns,
            data=msg.SerializeToString(),
            sequence=self._seq[SCENE_TOPIC],
        )
        self._seq[SCENE_TOPIC] += 1

    def _entity(self, ns: int, eid: str, **prims: Any) -> Any:
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from google.protobuf.timestamp_pb2 import Timestamp

        ts = Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)
        return SceneEntity(timestamp=ts, frame_id=_FRAME, id=eid, **prims)

    def _write_static_scene(self, ns: int) -> None:
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.Point3_pb2 import Point3
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

        sc = self._static_scene
        spheres = [
            SpherePrimitive(
                pose=Pose(position=Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2]))),
                size=Vector3(x=2 * float(r), y=2 * float(r), z=2 * float(r)),
                color=Color(r=0.85, g=0.2, b=0.2, a=0.6),
            )
            for c, r in zip(sc.centers, sc.radii, strict=True)
        ]
        ents = [self._entity(ns, "obstacles", spheres=spheres)]
        wps = sc.waypoints.tolist()
        if wps:
            line = LinePrimitive(
                type=LinePrimitive.LINE_LOOP if sc.closed else LinePrimitive.LINE_STRIP,
                thickness=0.005,
                points=[Point3(x=p[0], y=p[1], z=p[2]) for p in wps],
                color=Color(r=0.2, g=0.4, b=0.9, a=1.0),
            )
            ents.append(self._entity(ns, "path", lines=[line]))
        self._put_scene(ns, ents)

    def scene(self, t: float, link_points: Any) -> None:
        """Move the arm in the Foxglove scene: link points (5,3) [m]. :meth:`plant_state`
        already does this; a call for the time of the last state sample is ignored."""
        pts = np.asarray(_floats(link_points, (5, 3), "link_points"))
        if _ns(t) != self._last_arm_ns:
            self._scene_arm(t, pts)

    def _scene_arm(self, t: float, links: np.ndarray) -> None:
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.Point3_pb2 import Point3
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

        ns = _ns(t)
        self._last_arm_ns = ns
        pts = [Point3(x=p[0], y=p[1], z=p[2]) for p in links.tolist()]
        line = LinePrimitive(
            type=LinePrimitive.LINE_STRIP,
            thickness=0.05,
            points=pts,
            color=Color(r=0.3, g=0.3, b=0.3, a=1.0),
        )
        joints = [
            SpherePrimitive(
                pose=Pose(position=Vector3(x=p.x, y=p.y, z=p.z)),
                size=Vector3(x=0.06, y=0.06, z=0.06),
                color=Color(r=0.95, g=0.6, b=0.1, a=1.0),
            )
            for p in pts
        ]
        self._put_scene(ns, [self._entity(ns, "arm", lines=[line], spheres=joints)])
        self._trace.append(links[-1].tolist())

    def _emit_trace(self, ns: int) -> None:
        """Write the end-effector points gathered since the last piece as one trace entity."""
        if len(self._trace) < 2:
            return
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.Point3_pb2 import Point3

        line = LinePrimitive(
            type=LinePrimitive.LINE_STRIP,
            thickness=0.004,
            points=[Point3(x=p[0], y=p[1], z=p[2]) for p in self._trace],
            color=Color(r=0.1, g=0.7, b=0.2, a=1.0),
        )
        self._put_scene(ns, [self._entity(ns, f"ee_trace/{self._trace_id}", lines=[line])])
        self._trace_id += 1
        self._trace = self._trace[-1:]

    # -- end ---------------------------------------------------------------------------
    def _finish(self, status: str, error: str = "") -> None:
        self._closed = True
        try:
            self._emit_trace(self._t_end_ns)
            end = {"status": status, "t_end_s": repr(self._t_end_ns / 1e9)}
            if error:
                end["error"] = error
            self._w.add_metadata(_END_NAME, end)
            self._w.finish()
        finally:
            self._file.close()

    def close(self) -> Path:
        """Finish the file and rename it to its final name; returns that path."""
        if self._closed:
            return self.path
        self._finish("complete")
        os.replace(self.partial, self.path)
        return self.path

    def abort(self, error: str = "") -> Path:
        """Close what can be closed, mark the run ``aborted`` and keep ``NAME.partial.mcap``
        (returned). Never raises on a half-written file."""
        if not self._closed:
            try:
                self._finish("aborted", " ".join(str(error).split())[:500])
            except Exception:  # the log stays readable as a truncated file
                self._file.close()
        return self.partial

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort(f"{exc_type.__name__}: {exc}")


# ---------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StateLog:
    """``/plant/state``: t (N,) [s], q, dq (N,4) [rad, rad/s], ee (N,3) [m],
    payload_mass (N,) [kg], links (N,5,3) [m]."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    ee: np.ndarray
    payload_mass: np.ndarray
    links: np.ndarray


@dataclass(frozen=True)
class ControlLog:
    """``/control``: t (N,) [s], V (N,4) [V], cost (N,), solver_status (N,) str,
    iterations (N,) int, solve_time_s, learn_time_s, prepare_time_s (N,) [s] (logs written
    before ``prepare_time_s`` existed read zeros)."""

    t: np.ndarray
    V: np.ndarray
    cost: np.ndarray
    solver_status: np.ndarray
    iterations: np.ndarray
    solve_time_s: np.ndarray
    learn_time_s: np.ndarray
    prepare_time_s: np.ndarray


@dataclass(frozen=True)
class ReferenceLog:
    """``/reference``: t (N,) [s], ref (N,3) [m], tracking_error_m, path_deviation_m (N,) [m]."""

    t: np.ndarray
    ref: np.ndarray
    tracking_error_m: np.ndarray
    path_deviation_m: np.ndarray


@dataclass(frozen=True)
class ClearanceLog:
    """``/clearance``: t (N,) [s], min_clearance_m (N,) [m], per_obstacle_m (N, n_obstacles) [m]."""

    t: np.ndarray
    min_clearance_m: np.ndarray
    per_obstacle_m: np.ndarray


@dataclass(frozen=True)
class ModelErrorLog:
    """``/model/error``: t (N,) [s], predicted_q, measured_q (N,4) [rad]."""

    t: np.ndarray
    predicted_q: np.ndarray
    measured_q: np.ndarray


@dataclass(frozen=True)
class RunEvent:
    """One ``/events`` entry: time [s], kind, detail."""

    t: float
    kind: str
    detail: dict[str, Any]


@dataclass(frozen=True)
class RunLog:
    """A run log read back by :func:`read_run`.

    ``metadata`` is the ``nmpc.run`` record (strings); ``workflow`` its parsed
    ``workflow`` JSON ({} if absent). ``status`` is ``complete``, ``aborted`` or
    ``truncated`` (no footer: the writer died); ``truncated`` is true unless complete.
    """

    path: Path
    sha256: str
    metadata: dict[str, str]
    workflow: dict[str, Any]
    state: StateLog
    control: ControlLog
    reference: ReferenceLog
    clearance: ClearanceLog
    model_error: ModelErrorLog
    events: list[RunEvent] = field(default_factory=list)
    status: str = "complete"
    error: str = ""
    truncated: bool = False

    @property
    def label(self) -> str:
        """``controller/scenario`` from the metadata, else the file stem."""
        c, s = self.metadata.get("controller"), self.metadata.get("scenario")
        if c or s:
            return f"{c or '?'}/{s or '?'}"
        return self.path.name.removesuffix(".mcap")

    @property
    def t_end(self) -> float:
        """Last logged time [s]."""
        ends = [a.t[-1] for a in (self.state, self.control, self.reference) if a.t.size]
        return float(max(ends)) if ends else 0.0


def _arr(rows: list[dict], key: str, shape: tuple[int, ...]) -> np.ndarray:
    if not rows:
        return np.zeros((0, *shape))
    return np.asarray([r[key] for r in rows], dtype=np.float64).reshape(len(rows), *shape)


def _read_records(
    path: Path,
) -> tuple[dict, dict[str, list[dict]], dict[str, dict[str, str]], bool]:
    """Stream every record; stop quietly at a truncated tail. Returns channels by id,
    messages by topic (decoded JSON), metadata by name, footer_seen."""
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    msgs: dict[str, list[dict]] = {t: [] for t in TOPICS}
    meta: dict[str, dict[str, str]] = {}
    footer = False
    with open(path, "rb") as f:
        reader = StreamReader(f, record_size_limit=1 << 30)
        it = reader.records
        try:
            first = next(it)
        except (InvalidMagic, McapError, struct.error, StopIteration, ValueError):
            raise RunLogError(f"{path} is not an MCAP file") from None
        records = [first]
        try:
            for rec in _chain(records, it):
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic in msgs:
                        msgs[topic].append(json.loads(rec.data))
                elif isinstance(rec, Metadata):
                    meta[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    footer = True
        except json.JSONDecodeError as err:
            raise RunLogError(f"{path}: corrupt JSON message: {err}") from None
        except (
            Exception
        ):  # a truncated or damaged tail (mcap, struct, zstd errors): keep what was read
            footer = False
    return channels, msgs, meta, footer


def _chain(head: list, tail: Any) -> Any:
    yield from head
    yield from tail


def read_run(path: str | Path) -> RunLog:
    """Read a run log written by :class:`RunWriter` (complete, aborted or truncated).

    Raises :class:`RunLogError` for a missing file, a file that is not MCAP, an MCAP
    without the run-log topics, or a run with no state or control messages.
    """
    p = Path(path)
    if not p.is_file():
        raise RunLogError(f"run log not found: {p}")
    channels, msgs, meta, footer = _read_records(p)
    topics = set(channels.values())
    missing = [t for t in _REQUIRED if t not in topics]
    if METADATA_NAME not in meta and (missing or not topics):
        raise RunLogError(
            f"{p}: not an nmpc run log (no '{METADATA_NAME}' metadata; "
            f"missing topics {', '.join(missing) or 'none'})"
        )
    if not any(msgs.values()) or not msgs["/plant/state"] or not msgs["/control"]:
        raise RunLogError(f"{p}: empty run (no /plant/state or /control messages)")
    if missing:
        raise RunLogError(f"{p}: not an nmpc run log: missing topics {', '.join(missing)}")

    metadata = meta.get(METADATA_NAME, {})
    try:
        workflow = json.loads(metadata["workflow"]) if metadata.get("workflow") else {}
    except json.JSONDecodeError:
        raise RunLogError(f"{p}: metadata 'workflow' is not valid JSON") from None
    if not isinstance(workflow, dict):
        raise RunLogError(f"{p}: metadata 'workflow' is not a JSON object")
    end = meta.get(_END_NAME, {})
    status = "truncated" if not footer else end.get("status", "truncated")

    try:
        return _build_log(p, msgs, metadata, workflow, status, end)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        what = f"missing field {err}" if isinstance(err, KeyError) else " ".join(str(err).split())
        raise RunLogError(f"{p}: messages do not have the run-log fields ({what[:120]})") from None


def _build_log(
    p: Path,
    msgs: dict[str, list[dict]],
    metadata: dict[str, str],
    workflow: Any,
    status: str,
    end: dict[str, str],
) -> RunLog:
    s, c, r = msgs["/plant/state"], msgs["/control"], msgs["/reference"]
    cl, me = msgs["/clearance"], msgs["/model/error"]
    n_obs = max((len(x["per_obstacle_m"]) for x in cl), default=0)
    per = np.full((len(cl), n_obs), np.nan)
    for i, x in enumerate(cl):
        per[i, : len(x["per_obstacle_m"])] = np.asarray(x["per_obstacle_m"], dtype=np.float64)
    return RunLog(
        path=p,
        sha256=sha256_file(p),
        metadata=metadata,
        workflow=workflow,
        state=StateLog(
            t=_arr(s, "t", ()),
            q=_arr(s, "q", (4,)),
            dq=_arr(s, "dq", (4,)),
            ee=_arr(s, "ee", (3,)),
            payload_mass=_arr(s, "payload_mass", ()),
            links=_arr(s, "links", (5, 3))
            if all("links" in x for x in s)
            else np.full((len(s), 5, 3), np.nan),
        ),
        control=ControlLog(
            t=_arr(c, "t", ()),
            V=_arr(c, "V", (4,)),
            cost=_arr(c, "cost", ()),
            solver_status=np.asarray([x["solver_status"] for x in c], dtype=str),
            iterations=np.asarray([x["iterations"] for x in c], dtype=np.int64),
            solve_time_s=_arr(c, "solve_time_s", ()),
            learn_time_s=_arr(c, "learn_time_s", ()),
            prepare_time_s=np.asarray(
                [float(x.get("prepare_time_s", 0.0)) for x in c], dtype=np.float64
            ),
        ),
        reference=ReferenceLog(
            t=_arr(r, "t", ()),
            ref=_arr(r, "ref", (3,)),
            tracking_error_m=_arr(r, "tracking_error_m", ()),
            path_deviation_m=_arr(r, "path_deviation_m", ()),
        ),
        clearance=ClearanceLog(
            t=_arr(cl, "t", ()), min_clearance_m=_arr(cl, "min_clearance_m", ()), per_obstacle_m=per
        ),
        model_error=ModelErrorLog(
            t=_arr(me, "t", ()),
            predicted_q=_arr(me, "predicted_q", (4,)),
            measured_q=_arr(me, "measured_q", (4,)),
        ),
        events=[
            RunEvent(t=float(e["t"]), kind=str(e["kind"]), detail=dict(e.get("detail") or {}))
            for e in msgs["/events"]
        ],
        status=status,
        error=end.get("error", ""),
        truncated=status != "complete",
    )
