"""Small datasets from the real plant for the model, training and learner tests."""

from __future__ import annotations

from pathlib import Path

from nmpc.workflows.schema import Workflow, builtin_workflow


def small_workflow(
    payload_kg: float = 0.0, episodes: int = 16, steps: int = 150, max_epochs: int = 40
) -> Workflow:
    """``workflows/paper.toml`` with a short collection (episodes x steps samples) and training."""
    wf = builtin_workflow("paper")
    return wf.model_copy(
        update={
            "plant": wf.plant.model_copy(update={"payload_mass": payload_kg}),
            "collect": wf.collect.model_copy(
                update={"episodes": episodes, "steps_per_episode": steps}
            ),
            "train": wf.train.model_copy(update={"max_epochs": max_epochs}),
        }
    )


def make_dataset(
    out: Path, payload_kg: float = 0.0, episodes: int = 16, steps: int = 150, seed: int = 0
) -> Path:
    from nmpc.data.collect import collect

    return collect(small_workflow(payload_kg, episodes, steps), out, seed=seed, quiet=True)
