"""The Parquet dataset module: schema, round trip, metadata, determinism, bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from nmpc import NmpcError, __version__
from nmpc.data.artefact import ArtefactError
from nmpc.data.dataset import (
    COLUMNS,
    SCHEMA_VERSION,
    UNITS,
    DatasetError,
    data_section_sha256,
    frame_to_transitions,
    read_dataset,
    transitions_to_frame,
    write_dataset,
)
from nmpc.data.types import Transitions


def _batch(rng: np.random.Generator, episodes: int = 2, steps: int = 5) -> Transitions:
    n = episodes * steps
    return Transitions(
        episode=np.repeat(np.arange(episodes), steps),
        k=np.tile(np.arange(steps), episodes),
        t=np.tile(np.arange(steps) * 0.5, episodes),
        q=rng.normal(size=(n, 4)),
        dq=rng.normal(size=(n, 4)),
        V=rng.uniform(-24, 24, size=(n, 4)),
        q_next=rng.normal(size=(n, 4)),
        dq_next=rng.normal(size=(n, 4)),
        payload_mass=rng.uniform(0, 20, n),
    )


def _write(tr, path, **kw):
    args = {"workflow_json": '{"name":"t"}', "seed": 7, "fmu_sha256": "f" * 64}
    args.update(kw)
    return write_dataset(tr, path, **args)


def test_declared_columns_and_units():
    expected = (
        ["episode", "k", "t"]
        + [f"q{i}" for i in range(1, 5)]
        + [f"dq{i}" for i in range(1, 5)]
        + [f"V{i}" for i in range(1, 5)]
        + [f"q{i}_next" for i in range(1, 5)]
        + [f"dq{i}_next" for i in range(1, 5)]
        + ["payload_mass"]
    )
    assert list(COLUMNS) == expected
    assert UNITS["q3_next"] == "rad" and UNITS["dq2"] == "rad/s" and UNITS["V4"] == "V"
    assert UNITS["t"] == "s" and UNITS["payload_mass"] == "kg"


def test_round_trip_dtypes_metadata(tmp_path, rng):
    tr = _batch(rng)
    p = _write(tr, tmp_path / "d.parquet", extra={"collect": {"overrides": 3}})
    ds = read_dataset(p)
    assert list(ds.frame.columns) == list(COLUMNS)
    for c in COLUMNS:
        want = np.int64 if c in ("episode", "k") else np.float64
        assert ds.frame[c].dtype == want, c
    back = ds.transitions()
    for name in ("q", "dq", "V", "q_next", "dq_next", "payload_mass", "t", "episode", "k"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
    md = ds.metadata
    assert md["schema_version"] == SCHEMA_VERSION
    assert md["workflow"] == {"name": "t"}
    assert md["seed"] == 7 and md["fmu_sha256"] == "f" * 64
    assert md["version"] == __version__
    assert md["created_utc"].endswith("+00:00")
    assert md["collect"] == {"overrides": 3}
    # units live in the Arrow schema, compression is zstd
    schema = pq.read_schema(p)
    assert schema.field("dq1_next").metadata[b"unit"] == b"rad/s"
    meta = pq.ParquetFile(p).metadata
    assert meta.row_group(0).column(0).compression == "ZSTD"
    assert json.loads(schema.metadata[b"nmpc.workflow"]) == {"name": "t"}


def test_frame_round_trip(rng):
    tr = _batch(rng)
    frame = transitions_to_frame(tr)
    np.testing.assert_array_equal(frame[["V1", "V2", "V3", "V4"]].to_numpy(), tr.V)
    np.testing.assert_array_equal(frame_to_transitions(frame).dq_next, tr.dq_next)


def test_data_section_depends_on_rows_only(tmp_path, rng):
    tr = _batch(rng)
    a = _write(tr, tmp_path / "a.parquet", created_utc="2020-01-01T00:00:00+00:00")
    b = _write(tr, tmp_path / "b.parquet", created_utc="2030-01-01T00:00:00+00:00", seed=9)
    assert a.read_bytes() != b.read_bytes()
    assert data_section_sha256(a) == data_section_sha256(b)
    assert read_dataset(a).data_sha256 == read_dataset(b).data_sha256
    other = _batch(np.random.default_rng(99))
    c = _write(other, tmp_path / "c.parquet")
    assert data_section_sha256(c) != data_section_sha256(a)


def test_overwrite_needs_force(tmp_path, rng):
    tr = _batch(rng)
    p = _write(tr, tmp_path / "d.parquet")
    before = p.read_bytes()
    with pytest.raises(ArtefactError, match="--force"):
        _write(_batch(np.random.default_rng(5)), p)
    assert p.read_bytes() == before
    _write(_batch(np.random.default_rng(5)), p, force=True)
    assert p.read_bytes() != before


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda f: f.drop(columns=["V3"]), "missing"),
        (lambda f: f.assign(extra=1.0), "unexpected"),
        (lambda f: f[list(reversed(f.columns))], "order"),
        (lambda f: f.assign(q2=np.nan), "non-finite"),
        (lambda f: f.assign(k=f["k"] + 0.5), "integer"),
    ],
)
def test_bad_frames_are_refused_without_a_file(tmp_path, rng, mutate, match):
    frame = mutate(transitions_to_frame(_batch(rng)))
    with pytest.raises(DatasetError, match=match):
        _write(frame, tmp_path / "d.parquet")
    assert list(tmp_path.iterdir()) == []


def test_transitions_shape_checks():
    with pytest.raises(NmpcError, match="q"):
        Transitions(
            episode=[0],
            k=[0],
            t=[0.0],
            q=np.zeros((1, 3)),
            dq=np.zeros((1, 4)),
            V=np.zeros((1, 4)),
            q_next=np.zeros((1, 4)),
            dq_next=np.zeros((1, 4)),
            payload_mass=[0.0],
        )
    with pytest.raises(NmpcError, match="rows"):
        Transitions(
            episode=[0, 1],
            k=[0],
            t=[0.0],
            q=np.zeros((1, 4)),
            dq=np.zeros((1, 4)),
            V=np.zeros((1, 4)),
            q_next=np.zeros((1, 4)),
            dq_next=np.zeros((1, 4)),
            payload_mass=[0.0],
        )


def test_read_errors(tmp_path, rng):
    with pytest.raises(DatasetError, match="not found"):
        read_dataset(tmp_path / "missing.parquet")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not a parquet file at all")
    with pytest.raises(DatasetError, match="cannot read"):
        read_dataset(junk)
    # a Parquet file without our metadata (e.g. written by hand) is refused by version
    foreign = tmp_path / "foreign.parquet"
    transitions_to_frame(_batch(rng)).to_parquet(foreign)
    with pytest.raises(DatasetError, match="schema version"):
        read_dataset(foreign)


def test_concat_and_select(rng):
    a, b = _batch(rng, 1, 3), _batch(rng, 1, 4)
    c = Transitions.concat([a, b])
    assert len(c) == 7
    np.testing.assert_array_equal(c.select(np.arange(3, 7)).V, b.V)
    assert isinstance(transitions_to_frame(c), pd.DataFrame)


def test_read_columns_is_read_dataset_without_pandas(tmp_path, rng):
    """``read_columns`` (training's reader) gives the frame's columns, dtypes and checks,
    and never imports pandas; a column with missing values is refused."""
    import subprocess
    import sys

    import pyarrow as pa

    from nmpc.data.dataset import read_columns

    path = tmp_path / "d.parquet"
    _write(_batch(rng, episodes=3, steps=7), path)
    cols, meta, sha = read_columns(path)
    ds = read_dataset(path)
    assert list(cols) == list(COLUMNS) and meta == ds.metadata and sha == ds.sha256
    for c in COLUMNS:
        assert cols[c].dtype == ds.frame[c].to_numpy().dtype
        np.testing.assert_array_equal(cols[c], ds.frame[c].to_numpy())
        cols[c][:1] = cols[c][:1]  # writable
    code = (
        "import sys\n"
        "from nmpc.data.dataset import read_columns\n"
        f"read_columns({str(path)!r})\n"
        "assert 'pandas' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    table = pq.read_table(path)
    i = table.column_names.index("q1")
    q1 = pa.array([None] + table.column("q1").to_pylist()[1:], type=pa.float64())
    pq.write_table(table.set_column(i, "q1", q1), tmp_path / "nulls.parquet")
    with pytest.raises(DatasetError, match="missing values"):
        read_columns(tmp_path / "nulls.parquet")
