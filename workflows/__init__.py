"""Workflow files (``*.toml``) and their validated schema."""

from nmpc.workflows.schema import (
    Workflow,
    WorkflowError,
    builtin_workflow,
    builtin_workflow_names,
    load_workflow,
    parse_workflow,
    section_hash,
)

__all__ = [
    "Workflow",
    "WorkflowError",
    "builtin_workflow",
    "builtin_workflow_names",
    "load_workflow",
    "parse_workflow",
    "section_hash",
]
