"""Content hashes that do not depend on timings.

The sha256 of an artefact file changes between two runs with the same seed even
when every number that matters is identical: files record when they were made
and how long things took (``created_utc``, ``wall_s``, ``train_time_s``, solve
and learning times per step). :func:`content_sha256` hashes what an artefact
*says* with those fields left out, so two runs with the same inputs and seed
give the same content hash; the pipeline's manifest and the provenance records
(``model.json``'s dataset, a run's model) carry it next to the file sha256.

What is left out, per artefact type:

* dataset (``.parquet``): the footer's ``created_utc``, ``version`` and the
  ``collect`` timing statistics (``wall_s``, ``samples_per_s``, ``workers``);
  the data pages are hashed as written;
* model directory (``model.json``): ``train_time_s``, ``version``,
  ``package_version``, the dataset's path and file sha256 (its content hash stays);
  the weights file is hashed as written;
* run log (``.mcap``): the per-step ``solve_time_s``, ``prepare_time_s`` and ``learn_time_s``, the
  metadata ``package_version``, ``model_dir`` and ``model_sha256`` (the model's
  content hash stays), and the MCAP container itself (chunking, library string);
* report directory: ``metrics.json`` without the step-time metrics (``runtime_*``, ``solve_time_*``,
  ``prepare_time_*``, ``learn_time_*``),
  the package version and the inputs' paths and file hashes (their metadata stays,
  without the fields left out of a run log); figures and HTML show timings and are
  not hashed;
* any other file: its bytes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from nmpc.data.artefact import sha256_file

__all__ = ["content_sha256", "VOLATILE_RUN_FIELDS"]

VOLATILE_RUN_FIELDS = ("solve_time_s", "learn_time_s", "prepare_time_s")
_DATASET_DROP = ("created_utc", "version")
_COLLECT_DROP = ("wall_s", "samples_per_s", "workers")
_MODEL_DROP = ("train_time_s", "version", "package_version")
_RUN_META_DROP = ("package_version", "model_dir", "model_sha256")
_TIME_METRICS = ("runtime_", "solve_time_", "learn_time_", "prepare_time_")


def _canon(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str).encode()


def _dataset(path: Path) -> str:
    from nmpc.data.dataset import data_section_sha256, read_dataset_metadata

    meta = dict(read_dataset_metadata(path))
    for k in _DATASET_DROP:
        meta.pop(k, None)
    if isinstance(meta.get("collect"), dict):
        meta["collect"] = {k: v for k, v in meta["collect"].items() if k not in _COLLECT_DROP}
    h = hashlib.sha256(b"nmpc-dataset\0")
    h.update(data_section_sha256(path).encode())
    h.update(_canon(meta))
    return h.hexdigest()


def _model(path: Path) -> str:
    doc = json.loads((path / "model.json").read_text(encoding="utf-8"))
    for k in _MODEL_DROP:
        doc.pop(k, None)
    if isinstance(doc.get("dataset"), dict):
        doc["dataset"] = {k: v for k, v in doc["dataset"].items() if k not in ("path", "sha256")}
    h = hashlib.sha256(b"nmpc-model\0")
    h.update(_canon(doc))
    for f in sorted(p for p in path.rglob("*") if p.is_file() and p.name != "model.json"):
        h.update(str(f.relative_to(path)).encode())
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def _run(path: Path) -> str:
    from dataclasses import fields

    from nmpc.data.runlog import read_run

    log = read_run(path)
    h = hashlib.sha256(b"nmpc-run\0")
    meta = {k: v for k, v in log.metadata.items() if k not in _RUN_META_DROP}
    h.update(_canon(meta))
    h.update(_canon({"status": log.status, "error": log.error}))
    for part in ("state", "control", "reference", "clearance", "model_error"):
        rec = getattr(log, part)
        for f in fields(rec):
            if part == "control" and f.name in VOLATILE_RUN_FIELDS:
                continue
            arr = np.ascontiguousarray(getattr(rec, f.name))
            h.update(f"{part}.{f.name}:{arr.dtype.str}:{arr.shape}".encode())
            h.update(arr.tobytes())
    h.update(_canon([[e.t, e.kind, e.detail] for e in log.events]))
    return h.hexdigest()


def _report(path: Path) -> str:
    metrics = json.loads((path / "metrics.json").read_text(encoding="utf-8"))

    def strip(obj: Any) -> Any:
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items() if not str(k).startswith(_TIME_METRICS)}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    doc = strip(metrics)
    if isinstance(doc, dict):
        doc.pop("package_version", None)
        doc["inputs"] = [
            {k: v for k, v in (i.get("metadata") or {}).items() if k not in _RUN_META_DROP}
            for i in doc.get("inputs") or []
            if isinstance(i, dict)
        ]
    return hashlib.sha256(b"nmpc-report\0" + _canon(doc)).hexdigest()


def content_sha256(path: str | Path) -> str:
    """The timing-independent content hash of the artefact at ``path`` (see the module doc)."""
    p = Path(path)
    if p.is_dir():
        if (p / "model.json").is_file():
            return _model(p)
        if (p / "metrics.json").is_file():
            return _report(p)
        from nmpc.data.artefact import sha256_dir

        return sha256_dir(p)
    if p.name.endswith(".parquet"):
        return _dataset(p)
    if p.name.endswith(".mcap"):
        return _run(p)
    return sha256_file(p)
