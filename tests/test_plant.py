"""Plant: payload change, state snapshots, independent instances, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.plant_fmu.plant import Plant

Q0 = np.array([0.2, 0.5, -0.7, 0.4])


def _run(p: Plant, Vs: np.ndarray, dt: float = 0.5, change_at: int | None = None):
    p.reset(Q0)
    qs = []
    for k, V in enumerate(Vs):
        if k == change_at:
            p.set_params({"payload_mass": 20.0})
        qs.append(p.step(V, dt).q)
    return np.array(qs)


def test_payload_change_affects_trajectory_from_that_step_only(plant, rng):
    Vs = rng.uniform(-10, 10, (8, 4))
    ref = _run(plant(), Vs)
    changed = _run(plant(), Vs, change_at=4)
    np.testing.assert_array_equal(changed[:4], ref[:4])  # bit-identical before
    assert np.all(np.max(np.abs(changed[4:] - ref[4:]), axis=1) > 1e-3)  # differs from that step on
    # and it equals a run that had the payload from a state snapshot at that step
    p = plant()
    p.reset(Q0)
    for V in Vs[:4]:
        p.step(V, 0.5)
    st = p.get_state()
    p.set_params({"payload_mass": 20.0})
    tail = np.array([p.step(V, 0.5).q for V in Vs[4:]])
    np.testing.assert_array_equal(tail, changed[4:])
    assert p.get_params()["payload_mass"] == 20.0
    del st


def test_get_set_and_serialize_state_round_trip_bit_exact(plant, rng):
    p = plant()
    p.reset(Q0, [0.1, 0.0, -0.2, 0.3])
    p.step([5, -3, 2, 1], 0.5)
    st = p.get_state()
    blob = p.serialize_state(st)
    Vs = rng.uniform(-20, 20, (3, 4))
    first = [p.step(V, 0.5) for V in Vs]
    p.set_state(st)
    again = [p.step(V, 0.5) for V in Vs]
    p.set_state(p.deserialize_state(blob))
    third = [p.step(V, 0.5) for V in Vs]
    for a, b, c in zip(first, again, third, strict=True):
        assert a.t == b.t == c.t
        for f in ("q", "dq", "ddq", "ee"):
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes() == getattr(c, f).tobytes()
    # a serialized state restores in another instance of the same FMU, too
    other = plant()
    other.reset(np.zeros(4))
    other.set_state(other.deserialize_state(blob))
    assert other.step(Vs[0], 0.5).q.tobytes() == first[0].q.tobytes()
    assert p.serialize_state(p.deserialize_state(blob)) == blob


def test_two_instances_side_by_side_are_independent(plant, rng):
    Vs = rng.uniform(-10, 10, (6, 4))
    solo = _run(plant(), Vs)
    a, b = plant(), plant(params={"payload_mass": 10.0})
    a.reset(Q0)
    b.reset(-Q0)
    qa = []
    for V in Vs:
        qa.append(a.step(V, 0.5).q)
        b.step(-V, 0.5)
    np.testing.assert_array_equal(np.array(qa), solo)


def test_measurement_fields_and_reset_reuses_instance(plant):
    p = plant()
    m = p.reset(Q0)
    assert m.t == 0.0 and m.q.shape == (4,) and m.ee.shape == (3,)
    np.testing.assert_allclose(m.q, Q0)
    p.step([1, 1, 1, 1], 0.25)
    m2 = p.reset(Q0)
    assert m2.t == 0.0 and m2.q.tobytes() == m.q.tobytes() and m2.ddq.tobytes() == m.ddq.tobytes()
    assert len(p.fmu_sha256) == 64


def test_voltage_saturates_at_V_max(plant):
    a, b = plant(), plant()
    a.reset(Q0)
    b.reset(Q0)
    assert (
        a.step([100, -100, 30, -24], 0.5).q.tobytes() == b.step([24, -24, 24, -24], 0.5).q.tobytes()
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda p: p.step([np.nan, 0, 0, 0], 0.5), "voltage must be finite"),
        (lambda p: p.step([np.inf, 0, 0, 0], 0.5), "voltage must be finite"),
        (lambda p: p.step([0, 0, 0, 0], -0.1), "dt must be finite and > 0"),
        (lambda p: p.step([0, 0, 0, 0], 0.0), "dt must be finite and > 0"),
        (lambda p: p.step([0, 0, 0], 0.5), "V must have 4 entries"),
        (
            lambda p: p.set_params({"payload_mas": 1.0}),
            "unknown plant parameter.*valid: payload_mass",
        ),
        (lambda p: p.set_params({"m2": float("nan")}), "must be finite"),
        (lambda p: p.set_params({"Ra": -1.0}), "rejected"),
        (lambda p: p.reset([0, 0, 0, np.nan]), "q0 must be finite"),
        (lambda p: p.set_state("nope"), "not a state of this plant"),
        (lambda p: p.deserialize_state(b"garbage-garbage-garbage"), "not a serialized state"),
    ],
)
def test_bad_input_is_one_line_nmpc_error(plant, call, match):
    p = plant()
    p.reset(Q0)
    with pytest.raises(NmpcError, match=match) as info:
        call(p)
    assert "\n" not in str(info.value)
    assert p.step([0, 0, 0, 0], 0.1).t == pytest.approx(0.1)  # still usable


def test_unknown_parameter_in_constructor(fmu_path):
    with pytest.raises(
        NmpcError, match=r"unknown plant parameter\(s\) 'mass'; valid: payload_mass"
    ):
        Plant(fmu_path, params={"mass": 1.0})


def test_missing_and_corrupt_fmu(tmp_path):
    with pytest.raises(NmpcError, match="FMU not found"):
        Plant(tmp_path / "none.fmu")
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"not a zip")
    with pytest.raises(NmpcError, match="not a valid FMU") as info:
        Plant(bad)
    assert "\n" not in str(info.value)


def test_step_before_reset_and_after_close(plant):
    p = plant()
    with pytest.raises(NmpcError, match="reset"):
        p.step([0, 0, 0, 0], 0.1)
    p.reset(Q0)
    p.close()
    with pytest.raises(NmpcError, match="closed"):
        p.reset(Q0)
    p.close()  # idempotent


def test_context_manager_closes(fmu_path):
    with Plant(fmu_path) as p:
        p.reset(Q0)
        st = p.get_state()
    assert p._closed
    del st
