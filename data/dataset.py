"""The one Parquet module: the declared dataset schema, ``write_dataset``, ``read_dataset``.

A dataset holds one row per sampling step of the plant, in this column order:

==================== ======= ======== ==========================================
column               type    unit     meaning
==================== ======= ======== ==========================================
``episode``          int64   -        episode index (0-based)
``k``                int64   -        step index within the episode (0-based)
``t``                float64 s        time within the episode, ``k * Ts``
``q1`` .. ``q4``     float64 rad      joint positions at step k
``dq1`` .. ``dq4``   float64 rad/s    joint velocities at step k
``V1`` .. ``V4``     float64 V        motor voltages held over [t, t + Ts)
``q1_next`` ..       float64 rad      joint positions at step k + 1
``dq1_next`` ..      float64 rad/s    joint velocities at step k + 1
``payload_mass``     float64 kg       tip payload during the step
==================== ======= ======== ==========================================

``episode`` and ``k`` are integer indices (int64); every physical quantity is
float64 in SI units. Each Arrow field carries its unit as field metadata
(``unit``). The file-level key-value metadata holds (keys prefixed ``nmpc.``):
``schema_version``, ``workflow`` (resolved workflow JSON), ``seed``,
``fmu_sha256``, ``version`` (package version), ``created_utc`` (ISO 8601), and
any extra JSON entries a writer adds (e.g. ``collect`` statistics).

Files are zstd-compressed and written atomically (temp file, then rename).
Writer settings are fixed, so the same rows give byte-identical data pages;
only the footer (which holds the metadata and the creation time) differs.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from nmpc import NmpcError, __version__
from nmpc.data.artefact import atomic_path, sha256_file
from nmpc.data.types import Transitions

if TYPE_CHECKING:  # pandas is imported where a frame is made (not by read_columns)
    import pandas as pd

__all__ = [
    "COLUMNS",
    "SCHEMA_VERSION",
    "UNITS",
    "Dataset",
    "DatasetError",
    "arrow_schema",
    "check_values",
    "LIMITS",
    "data_section_sha256",
    "frame_to_transitions",
    "read_dataset",
    "transitions_to_frame",
    "write_dataset",
]

SCHEMA_VERSION = 1

_J = (1, 2, 3, 4)


def _declare() -> list[tuple[str, str, str]]:
    cols = [("episode", "int64", "-"), ("k", "int64", "-"), ("t", "float64", "s")]
    cols += [(f"q{i}", "float64", "rad") for i in _J]
    cols += [(f"dq{i}", "float64", "rad/s") for i in _J]
    cols += [(f"V{i}", "float64", "V") for i in _J]
    cols += [(f"q{i}_next", "float64", "rad") for i in _J]
    cols += [(f"dq{i}_next", "float64", "rad/s") for i in _J]
    cols += [("payload_mass", "float64", "kg")]
    return cols


_DECL = _declare()
COLUMNS: tuple[str, ...] = tuple(c for c, _, _ in _DECL)
"""Column names in file order."""
UNITS: dict[str, str] = {c: u for c, _, u in _DECL}
"""Column name -> unit (``-`` for the integer indices)."""
_DTYPES: dict[str, str] = {c: d for c, d, _ in _DECL}

_PREFIX = "nmpc."
LIMITS: dict[str, float] = {"t": 1e7, "q": 100.0, "dq": 1e4, "V": 1e3, "payload_mass": 1e3}
"""Largest magnitude a dataset value may have, by column group (``q`` covers ``q1`` ..
``q4`` and ``q1_next`` ..): far beyond any plant state, so only garbage is refused."""
_COMPRESSION = "zstd"
_COMPRESSION_LEVEL = 3
_ROW_GROUP = 1 << 20


class DatasetError(NmpcError):
    """A dataset that cannot be written or read as declared."""


@dataclass(frozen=True)
class Dataset:
    """A dataset read back from disk.

    Attributes
    ----------
    frame : pandas.DataFrame
        The rows, columns exactly :data:`COLUMNS`.
    metadata : dict
        The key-value metadata with the ``nmpc.`` prefix removed; JSON values
        (``workflow`` and extra entries) decoded, ``schema_version`` and
        ``seed`` as int.
    sha256 : str
        sha256 of the whole file (what downstream artefacts record).
    data_sha256 : str
        sha256 of the data section only (everything before the footer): equal
        for two files with the same rows, whatever their metadata.
    """

    frame: pd.DataFrame
    metadata: dict[str, Any]
    sha256: str
    data_sha256: str

    def transitions(self) -> Transitions:
        """The rows as a :class:`~nmpc.data.types.Transitions` batch."""
        return frame_to_transitions(self.frame)


def arrow_schema() -> pa.Schema:
    """The declared Arrow schema (each field has ``unit`` metadata)."""
    return pa.schema(
        [
            pa.field(
                c,
                pa.int64() if d == "int64" else pa.float64(),
                nullable=False,
                metadata={"unit": UNITS[c]},
            )
            for c, d, _ in _DECL
        ]
    )


def transitions_to_frame(tr: Transitions) -> pd.DataFrame:
    """Flatten a batch into a frame with the declared columns."""
    cols: dict[str, np.ndarray] = {"episode": tr.episode, "k": tr.k, "t": tr.t}
    for name in ("q", "dq", "V"):
        for i in _J:
            cols[f"{name}{i}"] = getattr(tr, name)[:, i - 1]
    for name in ("q", "dq"):
        for i in _J:
            cols[f"{name}{i}_next"] = getattr(tr, f"{name}_next")[:, i - 1]
    cols["payload_mass"] = tr.payload_mass
    import pandas as pd

    return pd.DataFrame(cols, columns=list(COLUMNS))


def frame_to_transitions(frame: pd.DataFrame) -> Transitions:
    """Inverse of :func:`transitions_to_frame`."""
    _check_columns(list(frame.columns))
    return columns_to_transitions({c: frame[c].to_numpy() for c in COLUMNS})


def columns_to_transitions(cols: dict[str, np.ndarray]) -> Transitions:
    """A batch from the declared columns (name -> (N,) array), e.g. :func:`read_columns`'."""
    _check_columns(list(cols))

    def mat(fmt: str) -> np.ndarray:
        return np.stack([np.asarray(cols[fmt.format(i)], np.float64) for i in _J], axis=1)

    return Transitions(  # copies: Arrow's zero-copy arrays are read-only
        episode=np.array(cols["episode"], np.int64),
        k=np.array(cols["k"], np.int64),
        t=np.array(cols["t"], np.float64),
        q=mat("q{}"),
        dq=mat("dq{}"),
        V=mat("V{}"),
        q_next=mat("q{}_next"),
        dq_next=mat("dq{}_next"),
        payload_mass=np.array(cols["payload_mass"], np.float64),
    )


def _check_columns(names: list[str]) -> None:
    if names != list(COLUMNS):
        missing = [c for c in COLUMNS if c not in names]
        extra = [c for c in names if c not in COLUMNS]
        if missing or extra:
            raise DatasetError(
                f"dataset columns do not match schema v{SCHEMA_VERSION}: "
                f"missing {missing or 'none'}, unexpected {extra or 'none'}"
            )
        raise DatasetError("dataset columns are not in the declared order")


def _to_table(data: Transitions | pd.DataFrame) -> pa.Table:
    frame = transitions_to_frame(data) if isinstance(data, Transitions) else data
    _check_columns(list(frame.columns))
    arrays = []
    for c in COLUMNS:
        values = frame[c].to_numpy()
        want = np.int64 if _DTYPES[c] == "int64" else np.float64
        if _DTYPES[c] == "int64" and not np.issubdtype(values.dtype, np.integer):
            raise DatasetError(f"column {c!r} must be integer, got {values.dtype}")
        try:
            values = np.ascontiguousarray(values, dtype=want)
        except (TypeError, ValueError):
            raise DatasetError(f"column {c!r} is not numeric") from None
        if want is np.float64 and not np.all(np.isfinite(values)):
            raise DatasetError(f"column {c!r} has non-finite values")
        arrays.append(pa.array(values))
    return pa.Table.from_arrays(arrays, schema=arrow_schema())


def write_dataset(
    data: Transitions | pd.DataFrame,
    path: str | Path,
    *,
    workflow_json: str,
    seed: int,
    fmu_sha256: str,
    extra: dict[str, Any] | None = None,
    force: bool = False,
    created_utc: str | None = None,
) -> Path:
    """Write ``data`` as a zstd Parquet file at ``path``, atomically.

    Parameters
    ----------
    data
        A :class:`Transitions` batch or a frame with exactly :data:`COLUMNS`.
    workflow_json
        The resolved workflow config (``Workflow.to_json()``).
    seed
        The seed the rows were generated with.
    fmu_sha256
        sha256 of the plant FMU that produced the rows.
    extra
        Further JSON-able metadata, stored under ``nmpc.<key>``.
    force
        Overwrite an existing file.
    created_utc
        Creation time to record (ISO 8601); now (UTC) when omitted.

    Returns the final path. Raises :class:`DatasetError` for rows that do not
    match the schema and :class:`~nmpc.data.artefact.ArtefactError` for an
    output that exists (without ``force``) or cannot be written.
    """
    table = _to_table(data)
    meta: dict[str, str] = {
        "schema_version": str(SCHEMA_VERSION),
        "workflow": workflow_json,
        "seed": str(int(seed)),
        "fmu_sha256": fmu_sha256,
        "version": __version__,
        "created_utc": created_utc
        or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    for key, value in (extra or {}).items():
        if key in meta:
            raise DatasetError(f"extra metadata key {key!r} is reserved")
        meta[key] = json.dumps(value, sort_keys=True, separators=(",", ":"))
    table = table.replace_schema_metadata({f"{_PREFIX}{k}": v for k, v in meta.items()})
    with atomic_path(path, force=force) as tmp:
        try:
            pq.write_table(
                table,
                tmp,
                compression=_COMPRESSION,
                compression_level=_COMPRESSION_LEVEL,
                row_group_size=_ROW_GROUP,
                use_dictionary=False,
                use_byte_stream_split=[c for c in COLUMNS if _DTYPES[c] == "float64"],
                write_statistics=True,
                store_schema=True,
            )
        except OSError as err:
            raise DatasetError(f"cannot write {path}: {err}") from None
    return Path(path)


def _decode_meta(raw: dict[bytes, bytes] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in (raw or {}).items():
        key = k.decode("utf-8", "replace")
        if not key.startswith(_PREFIX):
            continue
        key = key[len(_PREFIX) :]
        text = v.decode("utf-8", "replace")
        if key in ("schema_version", "seed"):
            try:
                out[key] = int(text)
            except ValueError:
                raise DatasetError(
                    f"metadata {_PREFIX}{key} must be an integer, got {text[:40]!r}"
                ) from None
        elif key in ("fmu_sha256", "version", "created_utc"):
            out[key] = text
        else:
            try:
                out[key] = json.loads(text)
            except json.JSONDecodeError:
                out[key] = text
    return out


def read_dataset_metadata(path: str | Path) -> dict[str, Any]:
    """The ``nmpc.*`` file metadata of a dataset (footer only, no data pages read)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"dataset not found: {p}")
    try:
        raw = pq.read_schema(p).metadata
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{p}: cannot read Parquet: {' '.join(str(err).split())}") from None
    return _decode_meta(raw)


def data_section_sha256(path: str | Path) -> str:
    """sha256 of the bytes before the Parquet footer (the data pages)."""
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        f.seek(size - 8)
        tail = f.read(8)
        if size < 12 or tail[4:] != b"PAR1":
            raise DatasetError(f"{p} is not a Parquet file")
        footer_len = int.from_bytes(tail[:4], "little")
        f.seek(0)
        h = hashlib.sha256()
        remaining = size - 8 - footer_len
        if remaining < 4:
            raise DatasetError(f"{p} is not a Parquet file")
        while remaining > 0:
            block = f.read(min(remaining, 1 << 20))
            h.update(block)
            remaining -= len(block)
    return h.hexdigest()


def _group(col: str) -> str:
    return col.removesuffix("_next").rstrip("1234")


def check_values(frame: pd.DataFrame | dict[str, np.ndarray], source: str = "dataset") -> None:
    """Refuse absurd values: magnitudes beyond :data:`LIMITS`, negative indices or payloads.
    (Non-finite rows are left to the reader: training drops them and says so.) ``frame``:
    a data frame or the columns (name -> array)."""
    for c in COLUMNS:
        v = np.asarray(frame[c])
        if c in ("episode", "k"):
            if v.size and v.min() < 0:
                raise DatasetError(f"{source}: column {c!r} has negative values")
            continue
        limit = LIMITS[_group(c)]
        finite = v[np.isfinite(v)]
        if finite.size and np.abs(finite).max() > limit:
            raise DatasetError(
                f"{source}: column {c!r} has a value of {np.abs(finite).max():.3g}, "
                f"beyond the plausible limit {limit:g}"
            )
        if c == "payload_mass" and finite.size and finite.min() < 0:
            raise DatasetError(f"{source}: column 'payload_mass' has negative values")


def read_columns(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any], str]:
    """The rows of a dataset written by :func:`write_dataset` as numpy columns (name ->
    (N,) array, the declared order), its metadata and the file's sha256: the checks of
    :func:`read_dataset` without pandas.

    Raises :class:`DatasetError` for a missing or unreadable file, a file that
    is not Parquet, a different schema version or columns that do not match.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"dataset not found: {p}")
    try:
        table = pq.ParquetFile(p).read()  # not read_table: its dataset layer imports pandas
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{p}: cannot read Parquet: {' '.join(str(err).split())}") from None
    meta = _decode_meta(table.schema.metadata)
    version = meta.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{p}: dataset schema version {version} is not supported (this is v{SCHEMA_VERSION})"
        )
    _check_columns(table.column_names)
    for field in table.schema:
        want = pa.int64() if _DTYPES[field.name] == "int64" else pa.float64()
        if field.type != want:
            raise DatasetError(f"{p}: column {field.name!r} is {field.type}, expected {want}")
    cols = {c: _numpy_column(table.column(c), c, p) for c in COLUMNS}
    check_values(cols, str(p))
    return cols, meta, sha256_file(p)


def _numpy_column(col: pa.ChunkedArray, name: str, p: Path) -> np.ndarray:
    """A non-null int64 / float64 column as a numpy array, read from its data buffers
    (``to_numpy`` would import pandas only to probe for it, a third of a second)."""
    arr = col.combine_chunks()
    if arr.null_count:
        raise DatasetError(f"{p}: column {name!r} has {arr.null_count} missing values")
    dtype = np.int64 if _DTYPES[name] == "int64" else np.float64
    data = arr.buffers()[1]
    if data is None:  # an empty column
        return np.zeros(0, dtype=dtype)
    return np.frombuffer(data, dtype=dtype, count=len(arr), offset=arr.offset * 8).copy()


def read_dataset(path: str | Path) -> Dataset:
    """Read and validate a dataset written by :func:`write_dataset` (:func:`read_columns`,
    as a data frame).

    Raises :class:`DatasetError` for a missing or unreadable file, a file that
    is not Parquet, a different schema version or columns that do not match.
    """
    import pandas as pd

    cols, meta, sha = read_columns(path)
    frame = pd.DataFrame(cols, columns=list(COLUMNS))
    return Dataset(frame=frame, metadata=meta, sha256=sha, data_sha256=data_section_sha256(path))
