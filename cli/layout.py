"""``nmpc layout``: random feasible layouts (path + obstacles) and the feasibility check."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import PlainCommand, handle_errors, out_option

app = typer.Typer(
    help="Random task layouts and the layout feasibility check.", no_args_is_help=True
)


@app.command("random", cls=PlainCommand)
@handle_errors
def random_cmd(
    seed: int = typer.Option(
        0,
        "--seed",
        min=0,
        max=2**32 - 1,
        metavar="SEED",
        help="Seed of the layout, 0 <= SEED < 2**32 (same seed, same layout).",
    ),
    workflow: str = typer.Option(
        "paper",
        "--workflow",
        "-w",
        metavar="WORKFLOW",
        help="Workflow the layout is for and extends.",
    ),
    out: Path | None = out_option(
        "FILE", "Write the workflow TOML here [default: print it on stdout]."
    ),
    shape: str = typer.Option(
        "rectangle", "--shape", metavar="SHAPE", help="rectangle, polyline or any."
    ),
    n_spheres: int = typer.Option(
        4, "--spheres", metavar="N", help="Number of spherical obstacles."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
) -> None:
    """Draw a random feasible layout and write it as a workflow that ``extends`` WORKFLOW."""
    from pydantic import ValidationError

    from nmpc import NmpcError
    from nmpc.controller.layout import LayoutRules, layout_toml, random_layout
    from nmpc.data.artefact import atomic_path, check_output
    from nmpc.workflows import load_workflow

    if out is not None:
        check_output(out, force)
    base = load_workflow(workflow)
    try:
        rules = LayoutRules(shape=shape, n_spheres=n_spheres)
    except ValidationError as err:
        first = err.errors()[0]
        raise NmpcError(
            f"layout rules: {'.'.join(map(str, first['loc']))}: {first['msg']}"
        ) from None
    lay = random_layout(seed, rules, base)
    text = layout_toml(lay, workflow, base)
    if out is None:
        typer.echo(text, nl=False)
        return
    with atomic_path(out, force=force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    typer.echo(str(out))


@app.command("check", cls=PlainCommand)
@handle_errors
def check_cmd(
    workflow: str = typer.Argument(
        ..., metavar="WORKFLOW", help="Workflow TOML or a built-in name.", show_default=False
    ),
    samples: int = typer.Option(121, "--samples", metavar="N", help="Path samples per lap."),
    margin: float = typer.Option(
        0.01, "--margin", metavar="M", help="Clearance asked above min_clearance, in metres."
    ),
    laps: int | None = typer.Option(
        None,
        "--laps",
        metavar="N",
        help="Laps of a closed path the branch must go on over [default: those of the "
        "nominal run].",
        show_default=False,
    ),
) -> None:
    """Is there a continuous collision-free IK branch along the path, and does it go on over
    the run's laps? Exit 1 if not."""
    from nmpc import NmpcError
    from nmpc.controller.layout import check_layout, plan_branch, run_laps
    from nmpc.workflows import load_workflow

    if samples < 2 or margin < 0 or (laps is not None and laps < 1):
        raise NmpcError("--samples must be >= 2, --margin >= 0 and --laps >= 1")
    wf = load_workflow(workflow)
    n = run_laps(wf, wf.scenario("nominal").duration_s if "nominal" in wf.scenarios else None)
    n = n if laps is None else (laps if wf.path.closed else 1)
    res = check_layout(wf, samples=samples, margin_m=margin)
    if res.ok and n > 1:
        more = plan_branch(wf, res.postures[0], laps=n, samples=samples, margin_m=margin)
        if not more.ok:
            typer.echo(
                f"infeasible: a branch clears one lap but none goes on over {n}: {more.reason}"
            )
            raise typer.Exit(1)
    if res.ok:
        typer.echo(
            f"ok: feasible over {n} lap{'s' if n > 1 else ''} "
            f"(peak joint speed {res.max_joint_speed_deg_s:.0f} deg/s)"
        )
        return
    typer.echo(f"infeasible: {res.reason}")
    raise typer.Exit(1)
