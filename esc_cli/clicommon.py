"""What every esc command shares: the option types; the options made from a stage's config
dataclass (``config_options``); the tail of every command that writes an artifact,
``--verify-inputs --out --force --json`` (``writes_artifact``); and the decorator that turns
bad input into one line and exit 2 (``user_errors``)."""

from __future__ import annotations

import functools
import inspect
import typing
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from esc_cli.base import stopping
from esc_cli.base.artifacts import EscError
from esc_cli.base.console import console, report
from esc_cli.base.options import HELP, flag_name, option_fields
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
CheckpointEvery = Annotated[int, typer.Option(help="Steps between checkpoints.")]
Resume = Annotated[bool, typer.Option(help="Continue an interrupted run.")]
Threads = Annotated[int, typer.Option(help="Torch CPU threads (0: torch's default).")]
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
}
RESUME_HINT = "the same command with --resume goes on from the last checkpoint"
AGAIN_HINT = "the same command goes on where it stopped"


def resume_hint(fn) -> str:
    """How to go on after ``fn``'s command was interrupted: with --resume where it takes one
    (without it, a stage starts over and drops the checkpoint), else the same command."""
    if fn.__name__ in RESUME_HINTS:
        return RESUME_HINTS[fn.__name__]
    return RESUME_HINT if "resume" in inspect.signature(fn).parameters else AGAIN_HINT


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
            hint = resume_hint(fn)
            console.print(f"[yellow]interrupted ({stopping.signal_name(err)}):[/yellow] every "
                          f"worker was stopped and nothing was written as complete; {hint}",
                          highlight=False, soft_wrap=True)
            raise typer.Exit(stopping.exit_code(err)) from None

    return wrapper


KEYWORD = inspect.Parameter.KEYWORD_ONLY


def config_option(cls, name: str):
    """The option of field ``name`` of the config dataclass ``cls``, as an annotation (for a
    command that takes a field of a config it does not build: diagnose's task options)."""
    f = next(f for f in option_fields(cls) if f.name == name)
    return _annotation(f, typing.get_type_hints(cls)[name])


def config_options(cls, build=None):
    """In place of the command's ``config`` parameter, one option per option field of the
    config dataclass ``cls`` (:mod:`esc_cli.base.options`), in the fields' order; the command
    is called with ``config=build(**values)`` (default ``cls(**values)``), values by field."""
    hints = typing.get_type_hints(cls)
    by_param = {flag_name(f): f for f in option_fields(cls)}
    params = [inspect.Parameter(name, KEYWORD, default=_default(f),
                                annotation=_annotation(f, hints[f.name]))
              for name, f in by_param.items()]

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            values = {f.name: kwargs.pop(name) for name, f in by_param.items()}
            return fn(*args, config=(build or cls)(**values), **kwargs)

        return _splice(wrapper, fn, "config", params)

    return decorate


def _annotation(f, hint):
    meta = f.metadata
    kind = meta["cli_type"] or hint  # what the command line takes
    decls = (meta["flag"],) if meta["flag"] else ()
    return Annotated[kind, typer.Option(*decls, help=meta[HELP],
                                        show_default=meta["show_default"])]


def _default(f):
    """A field's default on the command line (none: the option is required)."""
    if f.metadata["cli_default"] is not MISSING:
        return f.metadata["cli_default"]
    if f.default is not MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not MISSING else inspect.Parameter.empty


def _splice(wrapper, fn, name: str, params: list[inspect.Parameter]):
    """Give ``wrapper`` the signature of ``fn`` with its parameter ``name`` replaced by
    ``params`` (Typer reads a command's options from its signature)."""
    own = inspect.signature(fn, eval_str=True).parameters
    if name not in own:
        raise TypeError(f"{fn.__name__}: no parameter {name!r} to put the options in")
    new = [q for p in own.values()
           for q in (params if p.name == name else [p.replace(kind=KEYWORD)])]
    wrapper.__signature__ = inspect.Signature(new)
    wrapper.__annotations__ = {p.name: p.annotation for p in new}
    return wrapper


@dataclass(frozen=True)
class Output:
    """Where a command writes its artifact and how it tells (``--out --force --json``)."""

    out: Path | None
    force: bool
    as_json: bool

    def report(self, artifact, skipped: bool) -> None:
        report(artifact, self.as_json, skipped)


def writes_artifact(*inputs: str):
    """In place of the command's ``output`` parameter (an :class:`Output`), the tail of every
    command that writes an artifact: ``--verify-inputs`` when it has inputs (before the
    command runs, re-hash the artifacts its parameters ``inputs`` name, each a path, a list
    of paths or None, and their lineage), then ``--out``, ``--force`` and ``--json``."""
    tail = [inspect.Parameter("verify_inputs_", KEYWORD, default=False,
                              annotation=VerifyInputs)] if inputs else []
    tail += [inspect.Parameter("out", KEYWORD, default=None, annotation=Out),
             inspect.Parameter("force", KEYWORD, default=False, annotation=Force),
             inspect.Parameter("as_json", KEYWORD, default=False, annotation=Json)]

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if kwargs.pop("verify_inputs_", False):
                paths = []
                for name in inputs:
                    value = kwargs.get(name)
                    paths += value if isinstance(value, list) else [value] if value else []
                verify_inputs(paths)
            output = Output(kwargs.pop("out"), kwargs.pop("force"), kwargs.pop("as_json"))
            return fn(*args, output=output, **kwargs)

        return _splice(wrapper, fn, "output", tail)

    return decorate
