"""What every esc command shares: the option types, and the decorators that turn bad input
into one line and exit 2 (``user_errors``) and re-hash inputs first (``verifies``)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from esc_cli.base import stopping
from esc_cli.base.artifacts import EscError
from esc_cli.base.console import console
from esc_cli.base.verify import verify_inputs
from esc_cli.base.writer import abandon_open_writers

Out = Annotated[
    Path | None,
    typer.Option(help="Artifact directory to write (default: artifacts/<kind>/<id[:12]>)."),
]
Force = Annotated[bool, typer.Option(help="Redo the stage even if --out holds this artifact.")]
Json = Annotated[bool, typer.Option("--json", help="Print the manifest as JSON on stdout.")]
Device = Annotated[str, typer.Option(help="Torch device: cpu, or cuda when present.")]
# options the two training stages share
DatasetIn = Annotated[Path, typer.Option("--dataset", help="A dataset artifact (esc collect).")]
Steps = Annotated[int, typer.Option(help="Gradient steps.")]
BatchSize = Annotated[int, typer.Option(help="Samples per mini-batch.")]
Holdout = Annotated[float, typer.Option(help="Held-out fraction of each domain.")]
CheckpointEvery = Annotated[int, typer.Option(help="Steps between checkpoints.")]
Resume = Annotated[bool, typer.Option(help="Continue an interrupted run.")]
Threads = Annotated[int, typer.Option(help="Torch CPU threads (0: torch's default).")]
# the task options finetune and diagnose share
Task = Annotated[str, typer.Option(
    help="goal, pickup-grey-box, put-near, or a registered MiniGrid/BabyAI id.")]
RoomSize = Annotated[int | None, typer.Option(
    help="Grid size with walls, for goal / pickup-grey-box / put-near (default 8/6/6).")]
Boxes = Annotated[int | None, typer.Option(help="put-near: coloured boxes (default 1).")]
MaxEpisodeSteps = Annotated[int | None, typer.Option(
    help="Built-in tasks: steps per episode (default 100).")]
Backend = Annotated[str, typer.Option(
    help="local (this machine's processes) or ray (Ray tasks: pip install -e '.[ray]').")]
RayAddress = Annotated[str | None, typer.Option(
    help="--backend ray: auto or HOST:PORT joins a cluster (default: a local Ray instance).")]
VerifyInputs = Annotated[bool, typer.Option(
    "--verify-inputs",
    help="First re-hash every input artifact and its lineage (as esc verify --inputs).")]


MinariPath = Annotated[Path | None, typer.Option(
    help="Minari's datasets directory (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets).")]
Tensorboard = Annotated[bool, typer.Option(
    "--tensorboard/--no-tensorboard",
    help="Write TensorBoard event files into the artifact's tensorboard/ directory.")]


# how to go on after an interrupt, by command (the default: the same command again)
RESUME_HINTS = {
    "finetune": "the same command with --resume goes on from the last evaluation's checkpoint",
    "train_vae": "the same command with --resume goes on from the last checkpoint",
    "train_sf": "the same command with --resume goes on from the last checkpoint",
}


def user_errors(fn):
    """Turn an EscError into one red line on stderr and exit code 2, no traceback; and an
    interrupt (SIGINT, or SIGTERM from a job scheduler) into one line saying how to go on,
    exit 130 or 143, the partial directory kept for resuming."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except EscError as err:
            abandon_open_writers()  # a stage stopped by bad input leaves nothing behind
            # escaped: a message may name brackets, e.g. pip install -e '.[minari]'
            console.print(f"[red]error:[/red] {escape(str(err))}", highlight=False,
                          soft_wrap=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt as err:
            hint = RESUME_HINTS.get(fn.__name__, "the same command goes on where it stopped")
            console.print(f"[yellow]interrupted ({stopping.signal_name(err)}):[/yellow] every "
                          f"worker was stopped and nothing was written as complete; {hint}",
                          highlight=False, soft_wrap=True)
            raise typer.Exit(stopping.exit_code(err)) from None

    return wrapper


def verifies(*names: str):
    """``--verify-inputs``: before the command runs, re-hash the artifacts its parameters
    ``names`` point at (a path, a list of paths, or None) and their lineage."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if kwargs.get("verify_inputs_"):
                paths = []
                for name in names:
                    value = kwargs.get(name)
                    paths += value if isinstance(value, list) else [value] if value else []
                verify_inputs(paths)
            return fn(*args, **kwargs)

        return wrapper

    return decorate
