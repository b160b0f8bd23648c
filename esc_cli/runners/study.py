"""`esc study run | status`: the runs a study file declares, what state each is in, and
running what is missing.

Where a study's runs live (:mod:`esc_cli.runners.studyfile` reads the file):

- a finished run is *kept* without its weights (:mod:`esc_cli.base.keep`) under the study's
  directory, ``<dir>/runs/<task>/<arm>/`` by default: small, committed with the study, so
  a study can be finished over several checkouts or machines;
- a run trains, with its weights and checkpoints, in ``artifacts/studies/<name>/<task>/<arm>``
  (the partial directory ``.<arm>.partial`` while it runs; ``tensorboard --logdir
  artifacts/studies/<name>`` shows the whole study).

A run's state is ``complete`` (kept, or a finished full run), ``partial`` (its partial
directory holds this run's id: ``esc study run`` resumes it from its last checkpoint) or
``missing``; a partial run that another live esc process is writing names it (``writer``,
its pid), and ``esc study run`` leaves it to that process. A cell with ``shards`` whose
whole run is neither complete nor partial is a row per shard (``task/arm/seeds-A-B``),
each its own run. A kept or full run whose id is not the one the file gives is refused:
the file was edited, or the run belongs to another study.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.table import Table

from esc_cli.base.artifacts import (
    MANIFEST,
    PARTIAL_MARK,
    Artifact,
    EscError,
    open_artifact,
    partial_dir,
)
from esc_cli.base.console import console
from esc_cli.base.keep import keep_curves
from esc_cli.base.raysession import check_backend, import_ray
from esc_cli.base.stage import read_progress
from esc_cli.base.writelock import holder
from esc_cli.downstream.finetune import prepare_run
from esc_cli.methods.registry import get_method
from esc_cli.runners.scheduler import Job, run_local, run_ray
from esc_cli.runners.studyfile import Cell, Study, picks

STATES = ("complete", "partial", "missing")
STATE_STYLE = {"complete": "green", "partial": "yellow", "missing": "red"}


@dataclass(frozen=True)
class Row:
    cell: Cell
    state: str
    path: Path  # the complete run (kept or full), else where it will be kept
    writer: int | None = None  # partial: the pid of the live process writing it, if any
    step: int | None = None  # partial: the env step its checkpoint holds, if it says

    def as_json(self) -> dict:
        return {"task": self.cell.task, "arm": self.cell.arm, "part": self.cell.part,
                "id": self.cell.id, "state": self.state, "path": str(self.path),
                "writer": self.writer, "step": self.step}


def _run_at(path: Path, cell: Cell, study: Study) -> Artifact | None:
    """The complete run at ``path``, if there is one; refused if it is not ``cell``'s."""
    if not (path / MANIFEST).is_file():
        return None
    run = open_artifact(path, kind="run")  # intact, or one line saying what is wrong
    if run.id != cell.id:
        planned = json.loads(json.dumps(cell.run_config))  # tuples as the manifest's lists
        differs = _differences(run.config, planned) or ["inputs (another set)"]
        raise EscError(f"{path}: holds run {run.id[:12]}, but {study.file} makes {cell.key} "
                       f"the run {cell.id[:12]} (they differ in {', '.join(differs)}); remove "
                       "it, or give the study the options it was run with")
    return run


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    found = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            found += _differences(x, y, f"{prefix}{key}.")
        elif x != y:
            found.append(prefix + key)
    return found


def _partial_id(work: Path) -> str | None:
    try:
        return json.loads((partial_dir(work) / PARTIAL_MARK).read_text()).get("id")
    except (OSError, ValueError):
        return None


def status(study: Study, only: list[str] | None = None) -> list[Row]:
    """Each selected run's state, without running anything: a cell's whole run, or where it
    has shards and its whole run is neither complete nor partial, a row per shard."""
    rows = []
    for cell in study.select(only):
        whole = _row(cell, study)
        if cell.shards and whole.state == "missing":
            rows += [_row(shard, study) for shard in cell.shards if picks(only, shard)]
        else:
            rows.append(whole)
    return rows


def _row(cell: Cell, study: Study) -> Row:
    """One run's state: complete (kept or full), partial (resumable) or missing."""
    run = _run_at(cell.kept, cell, study) or _run_at(cell.work, cell, study)
    if run is not None:
        return Row(cell, "complete", run.path)
    if _partial_id(cell.work) == cell.id:
        partial = partial_dir(cell.work)
        return Row(cell, "partial", cell.kept, holder(partial), read_progress(partial))
    return Row(cell, "missing", cell.kept)


# -- the estimate ------------------------------------------------------------------------------
def measured_rates(rows: list[Row]) -> dict[str, float]:
    """Env steps per second of each method, from the study's complete runs (median)."""
    found: dict[str, list[float]] = {}
    for row in rows:
        if row.state == "complete":
            metrics = open_artifact(row.path, kind="run").metrics
            if metrics.get("env_steps") and metrics.get("seconds"):
                found.setdefault(row.cell.config.method, []).append(
                    metrics["env_steps"] / metrics["seconds"])
    return {m: sorted(r)[len(r) // 2] for m, r in found.items()}


def estimates(rows: list[Row]) -> dict[str, float]:
    """Seconds each run not complete still needs (a partial run from its checkpoint's step,
    or whole where it has not said one)."""
    rates = measured_rates(rows)
    return {row.cell.key: (row.cell.config.steps - (row.step or 0)) * row.cell.config.seeds
            / rates.get(row.cell.config.method, get_method(row.cell.config.method).rate)
            for row in rows if row.state != "complete"}


def wall_seconds(seconds: list[float], workers: int) -> float:
    """The longest worker's share when the runs go longest first to the least loaded."""
    loads = [0.0] * max(1, min(workers, len(seconds)))
    for s in sorted(seconds, reverse=True):
        loads[loads.index(min(loads))] += s
    return max(loads)


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{minutes} min"


# -- the grid ------------------------------------------------------------------------------------
def grid_table(study: Study, rows: list[Row], remaining: dict[str, float] | None = None
               ) -> Table:
    counts = {s: sum(r.state == s for r in rows) for s in STATES}
    table = Table(title=f"study {study.name}: " + ", ".join(f"{n} {s}" for s, n in
                                                             counts.items() if n))
    for column in ("task", "arm", "run", "state", "path"):
        table.add_column(column)
    if remaining is not None:
        table.add_column("estimate", justify="right")
    for row in rows:
        style = STATE_STYLE[row.state]
        detail = "" if row.step is None else f" at {row.step:,} of {row.cell.config.steps:,}"
        if row.writer is not None:
            detail += f" (pid {row.writer or '?'} writing)"
        arm = row.cell.arm + (f" {row.cell.part}" if row.cell.part else "")
        cells = [row.cell.task, arm, row.cell.id[:12],
                 f"[{style}]{row.state}{detail}[/{style}]", str(row.path)]
        if remaining is not None:
            left = remaining.get(row.cell.key)
            cells.append("-" if left is None else _duration(left))
        table.add_row(*cells)
    return table


def print_grid(study: Study, rows: list[Row], remaining: dict | None = None) -> None:
    Console(width=max(console.width, 160)).print(grid_table(study, rows, remaining))


# -- esc study run -------------------------------------------------------------------------------
def run(study: Study, backend: str = "local", address: str | None = None, workers: int = 1,
        only: list[str] | None = None, dry_run: bool = False, seeds_per_task: int = 16,
        quiet: bool = False, tensorboard: bool = True) -> list[Row]:
    """Run every selected run that is not complete (a partial one resumes), keep each as it
    finishes, and return the grid after. Every check comes first: bad input starts nothing."""
    check_backend(backend, seeds_per_task)
    if workers < 1:
        raise EscError(f"--workers {workers}: must be at least 1")
    rows = status(study, only)
    todo = [row for row in rows if row.state != "complete" and row.writer is None]
    if busy := [row for row in rows if row.writer is not None]:
        console.print(f"study {study.name}: left to the esc processes writing them: " + ", ".join(
            f"{row.cell.key} (pid {row.writer or '?'})" for row in busy), highlight=False)
    if dry_run:
        remaining = estimates(rows)
        print_grid(study, rows, remaining)
        if todo:
            total = sum(remaining.values())
            where = ("on Ray, as the cluster's cores allow" if backend == "ray" else
                     f"about {_duration(wall_seconds(list(remaining.values()), workers))} "
                     f"with {workers} worker{'s' if workers > 1 else ''}")
            console.print(f"{len(todo)} runs to do: {_duration(total)} of one core, {where} "
                          "(rates measured on the study's complete runs, else "
                          "each method's rate in esc_cli/methods/)", highlight=False)
        return rows
    for row in rows:  # a full run finished earlier, not kept yet
        if row.state == "complete" and row.path == row.cell.work:
            keep_curves(row.cell.work, row.cell.kept)
    if not todo:
        what = "every other run" if busy else "every run"
        console.print(f"study {study.name}: {what} is complete; nothing to do")
        return status(study, only)
    if backend == "ray":
        import_ray()
    for row in todo:  # the inputs each run needs are here and intact, before any starts
        *_, writer = prepare_run(row.cell.config, row.cell.set_path, row.cell.work, False, {})
        if writer.id != row.cell.id:
            raise EscError(f"{row.cell.key}: finetune makes run {writer.id[:12]}, the study "
                           f"file {row.cell.id[:12]}; report this as a bug in esc study")
    console.print(f"study {study.name}: {len(todo)} runs to do; live curves: tensorboard "
                  f"--logdir {study.work}", highlight=False)
    cells = {row.cell.key: row.cell for row in todo}
    jobs = [Job(cell.key, cell.config, cell.set_path, cell.work) for cell in cells.values()]

    def keep(job: Job, artifact: Artifact, skipped: bool) -> None:
        cell = cells[job.label]
        if not (cell.kept / MANIFEST).is_file():
            keep_curves(artifact.path, cell.kept)

    if backend == "ray":
        run_ray(jobs, address, seeds_per_task, quiet, tensorboard, workers, on_done=keep)
    else:
        run_local(jobs, workers, quiet, tensorboard, on_done=keep)
    return status(study, only)
