"""Inspect and validate an FMU file (``nmpc fmu info`` / ``nmpc fmu validate``)."""

from __future__ import annotations

import zipfile
from pathlib import Path

from nmpc import NmpcError

__all__ = ["FmuInfoError", "fmu_variables", "validate"]


class FmuInfoError(NmpcError):
    """The FMU file is missing or not a readable FMU."""


def _existing(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FmuInfoError(f"FMU not found: {p}")
    if not zipfile.is_zipfile(p):
        raise FmuInfoError(f"not a valid FMU (not a zip archive): {p}")
    return p


def fmu_variables(path: str | Path) -> list[dict[str, str]]:
    """One dict per variable: name, causality, variability, start, unit, description."""
    from fmpy import read_model_description

    p = _existing(path)
    try:
        md = read_model_description(str(p), validate=False)
    except Exception as err:
        raise FmuInfoError(f"not a valid FMU: {p} ({type(err).__name__})") from None
    return [
        {
            "name": v.name,
            "causality": v.causality or "",
            "variability": v.variability or "",
            "start": "" if v.start is None else str(v.start),
            "unit": v.unit or "",
            "description": v.description or "",
        }
        for v in md.modelVariables
    ]


def validate(path: str | Path) -> list[str]:
    """Problems found by fmpy's validation (XML schema, structure, start values, units); empty if none."""
    from fmpy.validation import validate_fmu

    p = _existing(path)
    try:
        return list(validate_fmu(str(p)))
    except Exception as err:
        return [f"{type(err).__name__}: {err}"]
