"""`esc study run|status|report`: a comparison declared in one TOML file (esc_cli.runners.study)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from esc_cli.base.console import console
from esc_cli.clicommon import (
    Backend,
    RayAddress,
    Tensorboard,
    user_errors,
)

study_app = typer.Typer(help="A comparison (tasks × arms × seeds) declared in one TOML file: "
                        "run what is missing, see its state, report it.",
                        no_args_is_help=True)
StudyFile = Annotated[Path, typer.Argument(help="A study file (TOML; see docs/studies.md, "
                                           "\"Studies\").", show_default=False)]
Only = Annotated[list[str] | None, typer.Option(
    help="Only this run, TASK/ARM (repeatable; shell patterns: goal/*).", show_default=False)]


@study_app.command("run")
@user_errors
def study_run(
    file: StudyFile,
    backend: Backend = "local",
    ray_address: RayAddress = None,
    workers: Annotated[int, typer.Option(help="Runs trained at once on this machine (0: all "
                                         "cores); with --backend ray, a local Ray's CPUs.")]
    = 0,
    only: Only = None,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="Print the grid, each run's state and the time left; run nothing.")]
    = False,
    seeds_per_task: Annotated[int, typer.Option(
        help="--backend ray: seeds trained side by side in one Ray task.")] = 16,
    tensorboard: Tensorboard = True,
) -> None:
    """Run every run of the study that is not complete (resuming interrupted ones), keep each
    as it finishes, then print the grid."""
    from esc_cli.runners import study as stage
    from esc_cli.runners.studyfile import load_study

    study = load_study(file)
    rows = stage.run(study, backend=backend, address=ray_address,
                     workers=workers or os.cpu_count() or 1, only=only, dry_run=dry_run,
                     seeds_per_task=seeds_per_task, tensorboard=tensorboard)
    if not dry_run:
        stage.print_grid(study, rows)


@study_app.command("status")
@user_errors
def study_status(
    file: StudyFile,
    only: Only = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print {\"runs\": [{task, arm, id, "
                                          "state, path}, ...]} on stdout.")] = False,
) -> None:
    """The study's grid: each run's id and state (complete, partial, missing); runs nothing."""
    from esc_cli.runners import study as stage
    from esc_cli.runners.studyfile import load_study

    study = load_study(file)
    rows = stage.status(study, only)
    if as_json:
        sys.stdout.write(json.dumps({"runs": [r.as_json() for r in rows]}, indent=2) + "\n")
    else:
        stage.print_grid(study, rows)


@study_app.command("report")
@user_errors
def study_report(
    file: StudyFile,
    out: Annotated[Path | None, typer.Option(
        help="Where the reports go: DIR/<task>/ and DIR/study.{md,json,png} (default: the "
             "study's dir).")] = None,
    eval_epsilon: Annotated[float | None, typer.Option(
        help="Read each run's curve scored at this epsilon (as esc eval --eval-epsilon).",
        show_default=False)] = None,
    min_seeds: Annotated[int, typer.Option(
        help="Seeds per arm below which no verdict is given (as esc eval).")] = 10,
) -> None:
    """esc eval's report per task over the complete runs, and study.md / study.json /
    study.png across the tasks."""
    from esc_cli.analysis.report import EvalConfig
    from esc_cli.runners.studyfile import load_study
    from esc_cli.runners.studyreport import report as run_report

    study = load_study(file)
    run_report(study, out, EvalConfig(eval_epsilon=eval_epsilon, min_seeds=min_seeds))
    target = out if out is not None else study.dir
    console.print((target / "study.md").read_text(), markup=False, highlight=False,
                  soft_wrap=True)
