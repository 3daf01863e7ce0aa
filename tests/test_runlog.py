"""The MCAP run log: round trip, partial/truncated files, Foxglove scene, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nmpc import NmpcError, __version__
from nmpc.data.artefact import ArtefactError
from nmpc.data.runlog import (
    METADATA_NAME,
    SCENE_TOPIC,
    TOPICS,
    RunWriter,
    partial_path,
    read_run,
)
from nmpc.workflows.schema import builtin_workflow

RATE = 50.0
TS = 0.5


def _meta() -> dict:
    wf = builtin_workflow("paper")
    return {
        "workflow": wf.to_json(),
        "scenario": "payload",
        "controller": "neuro",
        "seed": 7,
        "fmu_sha256": "f" * 64,
        "model_sha256": "m" * 64,
    }


def _arrays(rng: np.random.Generator, T: float) -> dict:
    n = int(round(T * RATE)) + 1
    t = np.arange(n) / RATE
    kc = np.arange(0, n, int(round(TS * RATE)))
    return {
        "t": t,
        "q": rng.standard_normal((n, 4)),
        "dq": rng.standard_normal((n, 4)),
        "ee": rng.standard_normal((n, 3)),
        "pm": np.where(t >= 1.0, 20.0, 0.0),
        "links": rng.standard_normal((n, 5, 3)),
        "clr": rng.standard_normal(n),
        "per": rng.standard_normal((n, 4)),
        "kc": kc,
        "tc": t[kc],
        "V": rng.uniform(-24, 24, (kc.size, 4)),
        "cost": rng.random(kc.size),
        "it": rng.integers(1, 20, kc.size),
        "solve": rng.random(kc.size) * 1e-3,
        "learn": rng.random(kc.size) * 1e-4,
        "ref": rng.standard_normal((kc.size, 3)),
        "err": rng.random(kc.size),
        "dev": rng.random(kc.size),
        "pq": rng.standard_normal((kc.size, 4)),
        "mq": rng.standard_normal((kc.size, 4)),
    }


def _write(log: RunWriter, a: dict, upto: float = np.inf) -> None:
    c = 0
    for i, t in enumerate(a["t"]):
        if t > upto:
            break
        if c < a["kc"].size and a["kc"][c] == i:
            if abs(t - 1.0) < 1e-9:
                log.event(t, "parameter_change", {"payload_mass": 20.0})
            log.control(
                t,
                a["V"][c],
                a["cost"][c],
                "ok" if c % 3 else "max_iter",
                a["it"][c],
                a["solve"][c],
                a["learn"][c],
            )
            log.reference(t, a["ref"][c], a["err"][c], a["dev"][c])
            log.model_error(t, a["pq"][c], a["mq"][c])
            c += 1
        log.plant_state(t, a["q"][i], a["dq"][i], a["ee"][i], a["pm"][i], a["links"][i])
        log.clearance(t, a["clr"][i], a["per"][i])


def test_round_trip(tmp_path, rng):
    a = _arrays(rng, 3.0)
    p = tmp_path / "run.mcap"
    with RunWriter(p, _meta()) as log:
        assert log.partial.exists() and not p.exists()
        _write(log, a)
    assert p.exists() and not partial_path(p).exists()
    r = read_run(p)
    assert r.status == "complete" and not r.truncated
    assert r.metadata["controller"] == "neuro" and r.metadata["seed"] == "7"
    assert r.metadata["package_version"] == __version__
    assert r.workflow["Ts"] == 0.5 and len(r.workflow["obstacles"]) == 4
    assert r.label == "neuro/payload"
    np.testing.assert_array_equal(r.state.t, a["t"])
    np.testing.assert_array_equal(r.state.q, a["q"])
    np.testing.assert_array_equal(r.state.dq, a["dq"])
    np.testing.assert_array_equal(r.state.ee, a["ee"])
    np.testing.assert_array_equal(r.state.payload_mass, a["pm"])
    np.testing.assert_array_equal(r.state.links, a["links"])
    np.testing.assert_array_equal(r.clearance.min_clearance_m, a["clr"])
    np.testing.assert_array_equal(r.clearance.per_obstacle_m, a["per"])
    np.testing.assert_array_equal(r.control.t, a["tc"])
    np.testing.assert_array_equal(r.control.V, a["V"])
    np.testing.assert_array_equal(r.control.cost, a["cost"])
    np.testing.assert_array_equal(r.control.iterations, a["it"])
    np.testing.assert_array_equal(r.control.solve_time_s, a["solve"])
    np.testing.assert_array_equal(r.control.learn_time_s, a["learn"])
    assert list(r.control.solver_status[:4]) == ["max_iter", "ok", "ok", "max_iter"]
    np.testing.assert_array_equal(r.reference.ref, a["ref"])
    np.testing.assert_array_equal(r.reference.tracking_error_m, a["err"])
    np.testing.assert_array_equal(r.reference.path_deviation_m, a["dev"])
    np.testing.assert_array_equal(r.model_error.predicted_q, a["pq"])
    np.testing.assert_array_equal(r.model_error.measured_q, a["mq"])
    assert [(e.t, e.kind, e.detail) for e in r.events] == [
        (1.0, "parameter_change", {"payload_mass": 20.0})
    ]


def test_messages_follow_schemas_and_scene_decodes(tmp_path, rng):
    jsonschema = pytest.importorskip("jsonschema")
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    p = tmp_path / "run.mcap"
    with RunWriter(p, _meta()) as log:
        _write(log, _arrays(rng, 2.5))
    with open(p, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        enc = {ch.topic: summary.schemas[ch.schema_id].encoding for ch in summary.channels.values()}
        assert enc == {**dict.fromkeys(TOPICS, "jsonschema"), SCENE_TOPIC: "protobuf"}
        for schema, _channel, message in reader.iter_messages(topics=list(TOPICS)):
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            assert message.log_time == round(json.loads(message.data)["t"] * 1e9)
        ids: list[str] = []
        n_spheres = 0
        for _, _, _, scene in reader.iter_decoded_messages(topics=[SCENE_TOPIC]):
            for e in scene.entities:
                ids.append(e.id)
                if e.id == "obstacles":
                    n_spheres = len(e.spheres)
        assert [m.name for m in reader.iter_metadata()][0] == METADATA_NAME
    assert n_spheres == 4 and ids[:2] == ["obstacles", "path"]
    assert ids.count("arm") == 126  # one per state sample (2.5 s at 50 Hz, both ends)
    assert any(i.startswith("ee_trace/") for i in ids)


def test_scene_call_at_state_time_is_not_duplicated(tmp_path, rng):
    from mcap.reader import make_reader

    p = tmp_path / "run.mcap"
    a = _arrays(rng, 0.5)
    with RunWriter(p, _meta()) as log:
        for i, t in enumerate(a["t"]):
            log.plant_state(t, a["q"][i], a["dq"][i], a["ee"][i], 0.0, a["links"][i])
            log.scene(t, a["links"][i])
        log.control(0.0, np.zeros(4), 0.0, "ok", 1, 0.0, 0.0)
    with open(p, "rb") as f:
        counts = make_reader(f).get_summary().statistics.channel_message_counts
    assert (
        sum(counts.values()) == len(a["t"]) * 2 + 1 + 2
    )  # states, arm updates, control, static+trace


def test_truncated_file_reads_its_prefix(tmp_path, rng):
    a = _arrays(rng, 6.0)
    p = tmp_path / "run.mcap"
    with RunWriter(p, _meta()) as log:
        _write(log, a)
    data = p.read_bytes()
    ends = []
    for frac in (0.35, 0.6, 0.9, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        r = read_run(cut)
        assert r.truncated and r.status == "truncated"
        n = r.state.t.size
        np.testing.assert_array_equal(r.state.q, a["q"][:n])
        np.testing.assert_array_equal(r.control.V, a["V"][: r.control.t.size])
        ends.append(r.t_end)
    assert ends == sorted(ends) and ends[0] < 6.0


def test_unfinished_writer_is_readable_up_to_last_flush(tmp_path, rng):
    """A process that dies mid-run: the partial file holds everything up to the last
    flush, which is at most flush_every_s behind."""
    a = _arrays(rng, 6.0)
    p = tmp_path / "run.mcap"
    log = RunWriter(p, _meta(), flush_every_s=1.0)
    _write(log, a, upto=3.7)
    r = read_run(partial_path(p))
    assert r.truncated and not p.exists()
    assert 3.7 - 1.0 <= r.state.t[-1] <= 3.7
    log.abort("test")


def test_exception_aborts_and_keeps_partial(tmp_path, rng):
    p = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError), RunWriter(p, _meta()) as log:
        _write(log, _arrays(rng, 2.0))
        raise RuntimeError("solver exploded")
    assert not p.exists()
    r = read_run(partial_path(p))
    assert r.status == "aborted" and r.truncated
    assert "solver exploded" in r.error
    assert r.t_end == pytest.approx(2.0)


def test_existing_output_refused_without_force(tmp_path):
    p = tmp_path / "run.mcap"
    p.write_bytes(b"keep")
    with pytest.raises(ArtefactError, match="--force"):
        RunWriter(p, _meta())
    assert p.read_bytes() == b"keep"


def test_bad_values_rejected(tmp_path):
    with RunWriter(tmp_path / "run.mcap", _meta()) as log:
        with pytest.raises(NmpcError, match="links"):
            log.plant_state(0.0, np.zeros(4), np.zeros(4), np.zeros(3), 0.0, np.zeros((4, 3)))
        with pytest.raises(NmpcError, match="log time"):
            log.control(-1.0, np.zeros(4), 0.0, "ok", 1, 0.0, 0.0)
        log.plant_state(0.0, np.zeros(4), np.zeros(4), np.zeros(3), 0.0, np.zeros((5, 3)))
        log.control(0.0, np.zeros(4), 0.0, "ok", 1, 0.0, 0.0)


def test_read_errors(tmp_path):
    from mcap.writer import Writer

    txt = tmp_path / "notes.mcap"
    txt.write_text("hello, not an mcap\n")
    with pytest.raises(NmpcError, match="not an MCAP file"):
        read_run(txt)
    with pytest.raises(NmpcError, match="not found"):
        read_run(tmp_path / "missing.mcap")

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/chatter", "json", 0)
        w.add_message(ch, 0, b"{}", 0)
        w.finish()
    with pytest.raises(NmpcError, match="not an nmpc run log.*/plant/state"):
        read_run(other)

    empty = tmp_path / "empty.mcap"
    RunWriter(empty, _meta()).close()
    with pytest.raises(NmpcError, match="empty run"):
        read_run(empty)


def test_non_finite_values_are_strict_json_nulls(tmp_path):
    from mcap.reader import make_reader

    p = tmp_path / "run.mcap"
    with RunWriter(p, _meta()) as log:
        log.plant_state(0.0, np.zeros(4), np.zeros(4), np.zeros(3), 0.0, np.zeros((5, 3)))
        log.clearance(0.0, math.inf, [])  # no obstacles
        log.control(0.0, np.zeros(4), math.nan, "fallback", 0, 0.0, 0.0)

    def _reject(c: str) -> None:
        raise AssertionError(f"non-standard JSON constant {c}")

    with open(p, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=list(TOPICS)):
            json.loads(m.data, parse_constant=_reject)
    r = read_run(p)
    assert np.isnan(r.control.cost[0]) and np.isnan(r.clearance.min_clearance_m[0])
    assert r.clearance.per_obstacle_m.shape == (1, 0)


def test_scene_from_objects_equals_scene_from_the_workflow(tmp_path, rng):
    """The closed loop passes its obstacles and path as objects; the scene is the one the
    workflow JSON describes, and a scene given as objects wins over the metadata."""
    from mcap.reader import make_reader

    from nmpc.controller.geometry import Spheres
    from nmpc.controller.path import PolylinePath
    from nmpc.data.runlog import StaticScene

    wf = builtin_workflow("paper")
    sph, path = Spheres.from_config(wf.obstacles), PolylinePath.from_config(wf.path)
    a = _arrays(rng, 1.0)

    def first_scene(p, **kw):
        with RunWriter(p, _meta(), **kw) as log:
            _write(log, a)
        with open(p, "rb") as f:
            return next(iter(make_reader(f).iter_messages(topics=[SCENE_TOPIC])))[2].data

    from_json = first_scene(tmp_path / "a.mcap")
    scene = StaticScene(sph.centers, sph.radii, path.waypoints, path.closed)
    assert first_scene(tmp_path / "b.mcap", scene=scene) == from_json
    other = StaticScene(sph.centers[:1], sph.radii[:1], path.waypoints, path.closed)
    assert first_scene(tmp_path / "c.mcap", scene=other) != from_json
