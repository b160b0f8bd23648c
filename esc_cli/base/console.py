"""Shared terminal output: progress bars, the end-of-stage summary, --json output."""

from __future__ import annotations

import json
import sys

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from esc_cli.base.artifacts import Artifact, input_paths, lineage_paths

console = Console(stderr=True)


def progress(quiet: bool = False) -> Progress:
    """A Rich progress bar on stderr; ``description`` can carry the current losses."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        disable=quiet,
        transient=False,
    )


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict | list):
        text = json.dumps(value, default=str)
        return text if len(text) < 80 else text[:77] + "..."
    return str(value)


def summary_table(artifact: Artifact, title: str | None = None) -> Table:
    manifest = artifact.manifest
    table = Table(title=title or f"{manifest['kind']} {manifest['id'][:12]}", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    table.add_row("path", str(artifact.path))
    table.add_row("id", manifest["id"])
    for name, ref in manifest.get("inputs", {}).items():
        found = input_paths(artifact.path, ref)
        looked = " or ".join(map(str, lineage_paths(artifact.path, ref))) or "no path recorded"
        where = f"found at {found[0]}" if found else f"not found (looked at {looked})"
        table.add_row(f"input {name}", f"{ref['id'][:12]}  {where}")
    for key, value in manifest.get("config", {}).items():
        table.add_row(f"config.{key}", _fmt(value))
    for key, value in manifest.get("metrics", {}).items():
        table.add_row(f"metrics.{key}", _fmt(value))
    for key, value in manifest.get("shapes", {}).items():
        table.add_row(f"shape {key}", f"{value} {manifest.get('dtypes', {}).get(key, '')}")
    if "bytes" in manifest:
        table.add_row("bytes", f"{manifest['bytes']:,}")
    return table


def pairs_table(title: str, rows: dict) -> Table:
    """A two-column table of ``name: value`` rows."""
    table = Table(title=title, show_header=False)
    table.add_column(style="bold")
    table.add_column()
    for key, value in rows.items():
        table.add_row(key, _fmt(value))
    return table


def report(artifact: Artifact, as_json: bool, skipped: bool = False) -> None:
    """End of a stage: the manifest as JSON on stdout, or a summary table."""
    if as_json:
        sys.stdout.write(json.dumps(artifact.manifest, indent=2, default=str) + "\n")
        return
    if skipped:
        console.print(
            f"[yellow]{artifact.path} already holds {artifact.kind} {artifact.id[:12]} "
            "with this config; skipped (--force redoes it)"
        )
    console.print(summary_table(artifact))


STATUS_STYLE = {"ok": "green", "missing": "red", "changed": "red", "unexpected": "yellow",
                "edited": "red"}


def verify_table(results) -> Table:
    """``esc verify``: one row per file of each artifact (a list of artifacts.Verified)."""
    ok = all(r.ok for r in results)
    table = Table(title="verify: " + ("every file matches" if ok else "damage found"))
    for column in ("artifact", "kind", "file", "status"):
        table.add_column(column)
    for result in results:
        bad = [(name, status) for name, status in result.rows if status != "ok"]
        fine = len(result.rows) - len(bad)
        for name, status in bad:
            style = STATUS_STYLE[status]
            table.add_row(str(result.path), result.kind, name, f"[{style}]{status}[/{style}]")
        if fine:
            table.add_row(str(result.path), result.kind,
                          f"{fine} other files" if bad else f"all {fine} files",
                          "[green]ok[/green]")
    return table
