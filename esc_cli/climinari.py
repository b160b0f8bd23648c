"""`esc export minari` and `esc import minari`: datasets in and out of Minari."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from esc_cli.base.console import console, pairs_table
from esc_cli.clicommon import MinariPath, Output, user_errors, writes_artifact

export_app = typer.Typer(help="Write esc artifacts in other tools' formats.",
                         no_args_is_help=True)
import_app = typer.Typer(help="Turn other tools' datasets into esc artifacts.",
                         no_args_is_help=True)


@export_app.command("minari")
@user_errors
def export_minari(
    dataset: Annotated[Path, typer.Argument(help="A dataset artifact (esc collect or import).")],
    dataset_id: Annotated[str, typer.Option(
        help="The Minari id to write, namespace/name-vN, e.g. esc/minigrid-random-v0.")],
    minari_path: MinariPath = None,
    force: Annotated[bool, typer.Option(
        help="Replace a Minari dataset that already has this id.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Write a dataset as a Minari dataset: one episode per esc episode, rewards 0."""
    from esc_cli.interop import minari_export

    result = minari_export.export_minari(dataset, dataset_id, minari_path=minari_path, force=force,
                                     quiet=as_json)
    if as_json:
        sys.stdout.write(json.dumps(result.as_json(), indent=2) + "\n")
        return
    console.print(pairs_table(f"minari {result.dataset_id}", {
        "path": str(result.path), "episodes": result.episodes, "steps": result.steps,
        "bytes": f"{result.bytes:,}", "esc dataset": result.esc_dataset_id[:12],
        "load with": f"minari.load_dataset({result.dataset_id!r})"}))


@import_app.command("minari")
@user_errors
@writes_artifact()
def import_minari(
    dataset_id: Annotated[str, typer.Argument(help="A Minari id present locally, e.g. "
                                              "esc/minigrid-random-v0.")],
    minari_path: MinariPath = None,
    domain_labels: Annotated[str, typer.Option(
        help="auto (an esc export's own domains, else one), esc (those, or refuse), one "
             "(every sample in domain 0), or episode (each episode its own domain; needs "
             "equal episode lengths).")]
    = "auto",
    drop_done: Annotated[bool, typer.Option(
        help="Leave out the episodes that take MiniGrid's done (action 6) instead of "
             "refusing the dataset.")] = False,
    *,
    output: Output,
) -> None:
    """Turn a local Minari dataset of MiniGrid views into a dataset artifact."""
    from esc_cli.interop import minari_import

    artifact, skipped = minari_import.import_minari(
        dataset_id, out=output.out, minari_path=minari_path, domain_labels=domain_labels,
        drop_done=drop_done, force=output.force, quiet=output.as_json)
    output.report(artifact, skipped)
