"""workflows/README.md documents every field of every section of the workflow schema."""

from __future__ import annotations

import re
import typing
from pathlib import Path

from pydantic import BaseModel

from nmpc.workflows.schema import Workflow

README = Path(__file__).resolve().parents[1] / "workflows" / "README.md"


def _models_in(annotation: typing.Any) -> list[type[BaseModel]]:
    """The pydantic models inside a field's type (through tuple, dict, Optional)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def _sections(text: str) -> dict[str, str]:
    """Level-2 heading -> the text under it."""
    parts = re.split(r"^## (.+)$", text, flags=re.MULTILINE)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


def _documented(body: str, name: str) -> bool:
    return re.search(rf"^\|\s*`{re.escape(name)}`\s*\|", body, flags=re.MULTILINE) is not None


def _all_fields(model: type[BaseModel]) -> list[str]:
    out = []
    for name, field in model.model_fields.items():
        out.append(name)
        for sub in _models_in(field.annotation):
            out += _all_fields(sub)
    return out


def test_every_schema_field_is_documented():
    secs = _sections(README.read_text(encoding="utf-8"))
    missing = []
    top = secs.get("Top level", "")
    for name, field in Workflow.model_fields.items():
        models = _models_in(field.annotation)
        if not models:
            if not _documented(top, name):
                missing.append(name)
            continue
        heading = [h for h in secs if re.search(rf"`\[\[?{re.escape(name)}[\].]", h)]
        assert heading, f"no section heading for [{name}] in {README.name}"
        body = secs[heading[0]]
        for model in models:
            missing += [f"{name}.{f}" for f in _all_fields(model) if not _documented(body, f)]
    assert not missing, f"undocumented workflow fields in {README.name}: {missing}"


def test_documented_defaults_match_collect_section():
    """The [collect] table's defaults are the schema's (the section this file tunes)."""
    body = _sections(README.read_text(encoding="utf-8"))["`[collect]`"]
    from nmpc.workflows.schema import CollectConfig

    for name, field in CollectConfig.model_fields.items():
        row = re.search(rf"^\|\s*`{name}`\s*\|\s*([^|]+)\|", body, flags=re.MULTILINE)
        assert row, name
        cell = row.group(1).strip().lower()
        want = field.default_factory() if field.default_factory is not None else field.default
        if isinstance(want, dict):
            assert cell == "{}" and not want, name
        elif isinstance(want, bool):
            assert cell == str(want).lower(), name
        elif isinstance(want, tuple):
            assert [float(x) for x in cell.strip("[]").split(",")] == list(want), name
        else:
            assert float(cell) == float(want), name


def test_the_readme_names_every_builtin_sweep():
    from nmpc.workflows.sweep import builtin_sweep_names

    text = (README.parents[1] / "README.md").read_text()
    start = text.index("built in: `robustness`")
    listed = text[start : text.index("(`workflows/sweeps/`)", start)]
    missing = [n for n in builtin_sweep_names() if f"`{n}`" not in listed]
    assert not missing, f"README's list of built-in sweeps lacks {missing}"
