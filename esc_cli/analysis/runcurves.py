"""Reading the runs ``esc eval`` compares: each run's curves, checked, and the runs pooled
into one seed matrix per method.

Each run artifact (made by ``esc finetune``) holds ``curves.csv``: one row per seed per
evaluation (``seed, step, success_rate, mean_return``), and ``curves-eps<e>.csv`` for each
further evaluation epsilon. Runs are grouped by their label
(:func:`esc_cli.analysis.runlabels.run_label`); two different run artifacts of one group are
pooled (their seeds joined, in seed order) when they are the same experiment on different
seeds. :func:`run_cpus` says which kinds of CPU the runs were made on.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from esc_cli.analysis.runlabels import (
    method_sort_key,
    run_label,
    shared_options,
    task_description,
    task_name,
)
from esc_cli.base.artifacts import Artifact, EscError, open_artifact
from esc_cli.base.machine import UNKNOWN, cpu_of
from esc_cli.methods.registry import RANDOM

RUN_COLUMNS = ("seed", "step", "success_rate", "mean_return")


@dataclass
class MethodCurves:
    """All seeds of one method: success[i, j] is seed ``seeds[i]`` at step ``steps[j]``."""

    method: str
    runs: list[Artifact]
    seeds: np.ndarray  # (n_seeds,) int64
    steps: np.ndarray  # (n_evals,) int64, increasing
    success: np.ndarray  # (n_seeds, n_evals) float64 in 0..1
    stats: dict = field(default_factory=dict)


def read_run_curves(run: Artifact, name: str = "curves.csv"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run's curves file as (seeds (n,), steps (e,), success (n, e)), every value checked."""
    path = run.path / name
    if not path.is_file():
        raise EscError(f"{run.path}: has no {name}; the run artifact is damaged")
    run.check_hash(name)
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        missing = [c for c in RUN_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise EscError(f"{path}: lacks the column(s) {', '.join(missing)}; "
                           f"expected {', '.join(RUN_COLUMNS)}")
        table: dict[int, dict[int, float]] = {}  # seed -> step -> success rate
        for line, row in enumerate(reader, start=2):
            try:
                seed, step = int(row["seed"]), int(row["step"])
                success = float(row["success_rate"])
            except (TypeError, ValueError):
                raise EscError(f"{path}:{line}: seed and step must be integers and "
                               "success_rate a number") from None
            if not (math.isfinite(success) and 0.0 <= success <= 1.0):
                raise EscError(f"{path}:{line}: success_rate {row['success_rate']} is not in 0..1")
            if step < 0:
                raise EscError(f"{path}:{line}: step {step} is negative")
            if step in table.setdefault(seed, {}):
                raise EscError(f"{path}:{line}: seed {seed} has step {step} twice")
            table[seed][step] = success
    if not table:
        raise EscError(f"{path}: has no evaluations; the run holds no curve to compare")
    seeds = sorted(table)
    steps = sorted(table[seeds[0]])
    for seed in seeds:
        if sorted(table[seed]) != steps:
            raise EscError(f"{path}: seed {seed} was evaluated at other steps than seed "
                           f"{seeds[0]}; every seed of a run needs the same evaluation steps")
    success = np.array([[table[s][t] for t in steps] for s in seeds], dtype=np.float64)
    return np.array(seeds, dtype=np.int64), np.array(steps, dtype=np.int64), success


def _pooling_key(run: Artifact) -> str:
    """What two runs of one method must share to be pooled: config but the seeds, inputs."""
    config = {k: v for k, v in run.config.items() if "seed" not in k}
    inputs = {k: ref.get("id") for k, ref in run.inputs.items()}
    return json.dumps({"config": config, "inputs": inputs}, sort_keys=True, default=str)


def _open_runs(paths: list[Path]) -> list[Artifact]:
    """The run artifacts, each opened and checked once, all of one task."""
    if not paths:
        raise EscError("no runs given; pass one or more run artifacts: esc eval --runs RUN ...")
    runs: list[Artifact] = []
    seen: dict[str, Path] = {}
    for path in paths:
        run = open_artifact(path, kind="run")
        if run.id in seen:
            raise EscError(f"{path}: is the same run ({run.id[:12]}) as {seen[run.id]}; "
                           "pass each run once")
        seen[run.id] = path
        if not isinstance(run.config.get("method"), str):
            raise EscError(f"{path}: the run's config has no 'method'; the artifact is damaged")
        if not isinstance(run.config.get("task"), str | dict):
            raise EscError(f"{path}: the run's config has no 'task'; the artifact is damaged")
        runs.append(run)
    tasks = sorted({task_description(run.config) for run in runs})
    if len(tasks) > 1:
        by_task = "; ".join(
            f"{t}: {', '.join(str(r.path) for r in runs if task_description(r.config) == t)}"
            for t in tasks
        )
        raise EscError(f"the runs are of {len(tasks)} different tasks ({by_task}); "
                       "eval compares the runs of one task")
    return runs


def _pool(pooled: MethodCurves, run: Artifact, seeds, steps, success) -> None:
    """Add ``run``'s seeds to a method's pooled curves: same config, disjoint seeds."""
    method, first = pooled.method, pooled.runs[0]
    if _pooling_key(run) != _pooling_key(first):
        raise EscError(f"{run.path} and {first.path}: two {method} runs with different "
                       "configs or inputs; pass one of them (only seeds may differ)")
    common = sorted(set(seeds.tolist()) & set(pooled.seeds.tolist()))
    if common:
        raise EscError(f"{run.path} and {first.path}: both hold {method} seed {common[0]}; "
                       "pool only runs of disjoint seeds")
    if not np.array_equal(steps, pooled.steps):
        raise EscError(f"{run.path} and {first.path}: {method} runs evaluated at different "
                       "steps; pooled runs need the same evaluation steps")
    pooled.runs.append(run)
    pooled.seeds = np.concatenate([pooled.seeds, seeds])
    pooled.success = np.concatenate([pooled.success, success])


def load_runs(paths: list[Path], eps: float | None = None
              ) -> tuple[str, dict[str, MethodCurves]]:
    """Open and check the run artifacts; returns the task and each method's pooled seeds.

    ``eps``: read each run's curve scored at that epsilon (None: each run's first)."""
    runs = _open_runs(paths)
    curve_files = {run.id: curve_file(run, eps) for run in runs}
    scored = {eval_epsilon(run, eps) for run in runs} - {None}
    if len(scored) > 1:
        by_eps = "; ".join(
            f"{e:g}: {', '.join(str(r.path) for r in runs if eval_epsilon(r, eps) == e)}"
            for e in sorted(scored))
        raise EscError(f"the runs were scored with different --eval-epsilon ({by_eps}); "
                       "compare runs evaluated by the same policy, or pick one with "
                       "esc eval --eval-epsilon E where each run was scored at E")
    shared = shared_options(runs)
    methods: dict[str, MethodCurves] = {}
    for run in sorted(runs, key=lambda r: r.id):  # pooled seeds in an order that is fixed
        seeds, steps, success = read_run_curves(run, curve_files[run.id])
        method = run_label(run.config, shared)
        if method not in methods:
            methods[method] = MethodCurves(method, [run], seeds, steps, success)
        else:
            _pool(methods[method], run, seeds, steps, success)
    for pooled in methods.values():  # by seed: runs of seeds 0-7 and 8-15 read as one of 0-15
        order = np.argsort(pooled.seeds, kind="stable")
        pooled.seeds, pooled.success = pooled.seeds[order], pooled.success[order]
    task = task_name(runs[0].config)
    return task, {m: methods[m] for m in sorted(methods, key=method_sort_key)}


def run_epsilons(run: Artifact) -> tuple[float, ...]:
    """The epsilons that scored the run, curves.csv's first (absent from its config: 0)."""
    eps = run.config.get("eval_epsilon", 0.0)
    return tuple(float(e) for e in eps) if isinstance(eps, list) else (float(eps),)


def eval_epsilon(run: Artifact, eps: float | None = None) -> float | None:
    """The epsilon of the curve read from the run: ``eps`` if given, else its first; None
    for ``random``, whose uniform policy is the same at every epsilon."""
    if run.config.get("method") == RANDOM:
        return None
    return run_epsilons(run)[0] if eps is None else eps


def curve_file(run: Artifact, eps: float | None) -> str:
    """The run's curves file scored at ``eps`` (None: its first, curves.csv); EscError if the
    run was not scored there."""
    if eps is None or run.config.get("method") == RANDOM:
        return "curves.csv"
    epsilons = run_epsilons(run)
    if eps not in epsilons:
        raise EscError(f"{run.path}: was scored at --eval-epsilon "
                       f"{','.join(f'{e:g}' for e in epsilons)}, not at {eps:g}; pass runs "
                       "scored there, or another --eval-epsilon")
    return "curves.csv" if eps == epsilons[0] else f"curves-eps{eps:g}.csv"


def run_cpus(runs: list[Artifact]) -> list[str]:
    """The distinct kinds of CPU the runs were made on ("model (capability)"), sorted, with
    "unknown" last for runs whose manifest predates the record."""
    labels = {cpu_of(run.manifest) for run in runs}
    return sorted(labels - {UNKNOWN}) + ([UNKNOWN] if UNKNOWN in labels else [])


def mixed_cpus(cpus: list[str]) -> bool:
    """Whether two known kinds of CPU differ (unknown ones are no evidence either way)."""
    return len(set(cpus) - {UNKNOWN}) > 1
