"""``--backend ray``: collect's domains and finetune's seed groups as Ray tasks.

Ray is an optional extra (``pip install -e '.[ray]'``). Without ``--ray-address`` a local
Ray instance is started for the command and stopped after it; ``auto`` or ``HOST:PORT``
joins a running cluster (``ray start --head`` on one node, ``ray start --address`` on the
others). Every node must see the artifact paths: ``--out`` and the inputs lie on a
filesystem all nodes share, and a worker that cannot see one fails with a line naming it.

collect: each domain is one task; one writer actor, on the driver's node, writes the blocks
into the zarr store (a chunk may hold the rows of two domains, so one writer keeps writes
to it in order). Every domain has its own seeds, so the arrays are byte-identical to
``--backend local`` whatever the number of workers.

finetune: a run's seeds are cut into groups of ``--seeds-per-task``; each group is a Ray task
that trains its seeds side by side as ``--backend local`` does and commits a run of its own
under ``.<run>.partial/groups/``, checkpointing after every evaluation. Seeds are independent
(docs/finetune.md, "Independence tolerance"), so the merged run, with the local run's id, has the
local run's curves. Ray retries a group whose worker died; the retry resumes from the
group's last checkpoint, and the manifest counts the attempts. A killed driver leaves only
partial directories; the same command with ``--resume`` goes on.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from esc_cli.base.artifacts import Artifact, open_artifact
from esc_cli.base.console import progress
from esc_cli.base.raysession import (
    MAX_RETRIES,
    check_backend,
    need,
    ray_session,
    wait_all,
)

GROUPS_DIR = "groups"
ATTEMPTS_FILE = "attempts.jsonl"


# -- finetune --------------------------------------------------------------------------------
class ProgressBoard:
    """An actor the groups report their step to; the driver reads it for the bars."""

    def __init__(self):
        self.steps: dict[str, int] = {}

    def report(self, key: str, step: int) -> None:
        self.steps[key] = step

    def snapshot(self) -> dict[str, int]:
        return dict(self.steps)


def group_seeds(seed: int, seeds: int, per_task: int) -> list[tuple[int, int]]:
    """(first seed, count) of each group: seeds seed ... seed+seeds-1 cut ``per_task`` apiece."""
    return [(seed + start, min(per_task, seeds - start)) for start in range(0, seeds, per_task)]


def _group_name(first: int, count: int) -> str:
    return f"seeds-{first}-{first + count - 1}"


def _train_group(config, set_path: str | None, out: str, key: str, board,
                 tensorboard: bool, command_id: str) -> str:
    """A Ray task: one group's seeds trained side by side, committed as a run at ``out``;
    a retry resumes from the group's last checkpoint."""
    from esc_cli.downstream.finetune import finetune

    if set_path is not None:
        need(Path(set_path))
    need(Path(out).parent)
    with open(Path(out).parent / f"{Path(out).name}.{ATTEMPTS_FILE}", "a") as file:
        file.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                               "time": time.time(), "command": command_id}) + "\n")
    finetune(config, set_path=Path(set_path) if set_path else None, out=Path(out), quiet=True,
             threads=1, resume=True, tensorboard=tensorboard,
             on_progress=lambda step, _text: board.report.remote(key, step))
    return out


def attempts(group_out: Path) -> list[dict]:
    path = group_out.parent / f"{group_out.name}.{ATTEMPTS_FILE}"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def merge_groups(writer, config, groups: list[Path], seconds: float, per_task: int,
                 address: str | None, command_id: str) -> Artifact:
    """One run artifact from the groups' runs: curves and stacked weights in seed order."""
    from esc_cli.downstream.finetune import commit_run, curves_file, read_curves, run_epsilons

    runs = [open_artifact(path, kind="run") for path in groups]
    rows, parts, seeds = [], [], []
    epsilons = run_epsilons(writer.config)
    extra_rows = {eps: [] for eps in epsilons[1:]}
    for run in runs:
        rows += read_curves(run.path / "curves.csv")
        for eps, eps_rows in extra_rows.items():
            eps_rows += read_curves(run.path / curves_file(eps, epsilons[0]))
        parts.append(load_file(str(run.path / "model.safetensors")))
        seeds += list(range(run.config["seed"], run.config["seed"] + run.config["seeds"]))
    weights = {name: torch.cat([part[name] for part in parts]).contiguous() for name in parts[0]}
    env_steps = sum(run.metrics.get("env_steps", 0) for run in runs)
    # retries: Ray's, after a worker died, in this command; attempts: all, earlier commands'
    # (a driver stopped and resumed with --resume) included
    tries = {path.name: attempts(path) for path in groups}
    retries = {name: max(0, sum(a.get("command") == command_id for a in found) - 1)
               for name, found in tries.items()}
    weight = np.array([run.config["seeds"] for run in runs], dtype=float)
    losses = {k: round(float(np.average([run.metrics[k] for run in runs], weights=weight)), 6)
              for k in runs[0].metrics if k.startswith("final_") and k != "final_success_mean"
              and all(k in run.metrics for run in runs)}
    metrics = {
        "seconds": round(seconds, 3),
        "env_steps": env_steps,
        "env_steps_per_s": round(env_steps / seconds, 1) if seconds > 0 else None,
        "group_env_steps_per_s": [run.metrics.get("env_steps_per_s") for run in runs],
        "distinct_views": max(run.metrics.get("distinct_views", 0) for run in runs),
        "groups": len(runs),
        "retries": sum(retries.values()),
        **losses,
    }
    writer.runtime |= {"backend": "ray", "ray_address": address or "local",
                       "seeds_per_task": per_task, "retries": retries,
                       "attempts": {name: len(found) for name, found in tries.items()},
                       "groups": [path.name for path in groups]}
    partial = writer.partial
    board = partial / "tensorboard"
    for path in groups:  # each group's event files, under the merged run's tensorboard/
        if (path / "tensorboard").is_dir():
            board.mkdir(exist_ok=True)
            os.replace(path / "tensorboard", board / path.name)
    for path in groups:
        for extra in path.parent.glob(f"{path.name}.*"):
            extra.unlink()
    shutil.rmtree(partial / GROUPS_DIR)
    return commit_run(writer, rows, weights, seeds, metrics, extra_rows)


def _submit_groups(prepared: list[tuple], task, board, seeds_per_task: int, resume: bool,
                   tensorboard: bool, command_id: str) -> tuple[dict, dict, dict]:
    """Begin each run's partial directory and submit its seed groups as Ray tasks: the refs
    (-> (run index, group key)), each run's group directories, each group's seed count."""
    refs, groups, totals = {}, {}, {}
    for index, config, set_path, writer in prepared:
        can_resume = resume and writer.resumable() and not writer.force
        partial = writer.begin()
        if not can_resume:
            shutil.rmtree(partial / GROUPS_DIR, ignore_errors=True)
        (partial / GROUPS_DIR).mkdir(exist_ok=True)
        groups[index] = []
        for first, count in group_seeds(config.seed, config.seeds, seeds_per_task):
            out = (partial / GROUPS_DIR / _group_name(first, count)).resolve()
            groups[index].append(out)
            key = f"{index}/{out.name}"
            totals[key] = count
            sub = replace(config, seed=first, seeds=count)
            path = str(Path(set_path).resolve()) if set_path is not None else None
            refs[task.remote(sub, path, str(out), key, board, tensorboard,
                             command_id)] = (index, key)
    return refs, groups, totals


def finetune_runs(jobs: list[tuple], seeds_per_task: int = 16, resume: bool = False,
                  address: str | None = None, quiet: bool = False, tensorboard: bool = True,
                  force: bool = False, workers: int | None = None) -> list[tuple[Artifact, bool]]:
    """Train every ``(config, set_path, out)`` in ``jobs`` at once on Ray: all groups of all
    runs are submitted together. Returns each run's (artifact, skipped)."""
    from esc_cli.downstream.finetune import prepare_run

    check_backend("ray", seeds_per_task)
    prepared, results = [], {}
    for index, (config, set_path, out) in enumerate(jobs):
        *_, writer = prepare_run(config, set_path, out, force, {"device": "cpu",
                                                                "threads": 1})
        if (existing := writer.existing()) is not None:
            results[index] = (existing, True)
        else:
            prepared.append((index, config, set_path, writer))
    if not prepared:
        return [results[i] for i in range(len(jobs))]
    with ray_session(address, num_cpus=workers) as ray, progress(quiet) as bar:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        # on the driver's node: a board on a node that is lost would take the command with it
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(),
                                              soft=False)
        board = ray.remote(num_cpus=0)(ProgressBoard).options(scheduling_strategy=here).remote()
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_train_group)
        command_id = uuid.uuid4().hex  # tells this command's attempts from an earlier one's
        start = time.perf_counter()
        refs, groups, totals = _submit_groups(prepared, task, board, seeds_per_task, resume,
                                              tensorboard, command_id)
        bars = {index: bar.add_task(f"finetune {config.method}", total=config.steps,
                                    status=f"0/{len(groups[index])} groups")
                for index, config, *_ in prepared}
        done = {index: 0 for index, *_ in prepared}
        first_seen: dict[str, int] = {}

        def poll() -> None:
            steps = ray.get(board.snapshot.remote())
            for index, *_ in prepared:
                keys = [f"{index}/{g.name}" for g in groups[index]]
                mean = np.mean([steps.get(k, 0) for k in keys])
                elapsed = time.perf_counter() - start
                rate = sum((steps.get(k, 0) - first_seen.setdefault(k, steps.get(k, 0)))
                           * totals[k] for k in keys) / max(elapsed, 1e-9)
                bar.update(bars[index], completed=mean,
                           status=f"{done[index]}/{len(keys)} groups, {rate:,.0f} env steps/s")

        def on_ready(item, _out) -> None:
            done[item[0]] += 1

        wait_all(ray, refs, on_ready, poll)
        seconds = time.perf_counter() - start
        for index, config, _set_path, writer in prepared:
            results[index] = (merge_groups(writer, config, groups[index], seconds,
                                           seeds_per_task, address, command_id), False)
    return [results[i] for i in range(len(jobs))]
