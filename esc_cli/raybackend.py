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
(README, "Independence tolerance"), so the merged run, with the local run's id, has the
local run's curves. Ray retries a group whose worker died; the retry resumes from the
group's last checkpoint, and the manifest counts the attempts. A killed driver leaves only
partial directories; the same command with ``--resume`` goes on.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
import uuid
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from esc_cli import stopping
from esc_cli.artifacts import Artifact, EscError, open_artifact
from esc_cli.console import progress
from esc_cli.rollout import ARRAYS, domain_samples

BACKENDS = ("local", "ray")
GROUPS_DIR = "groups"
ATTEMPTS_FILE = "attempts.jsonl"
MAX_RETRIES = 3  # Ray's retries of a task whose worker died


def check_backend(backend: str, seeds_per_task: int | None = None) -> None:
    if backend not in BACKENDS:
        raise EscError(f"--backend {backend}: unknown; choose one of {', '.join(BACKENDS)}")
    if seeds_per_task is not None and seeds_per_task < 1:
        raise EscError(f"--seeds-per-task {seeds_per_task}: must be at least 1")


def import_ray():
    try:
        import ray
    except ImportError:
        raise EscError("--backend ray needs Ray, an optional extra: pip install -e '.[ray]'"
                       ) from None
    return ray


@contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None):
    """Ray for one command: joins ``address`` (``auto``, ``HOST:PORT``), or starts a local
    instance; whatever this command started is stopped when it ends, however it ends."""
    ray = import_ray()
    started = False
    if not ray.is_initialized() and address not in (None, "auto"):
        _check_reachable(address)
    if not ray.is_initialized():
        env = {"HF_HUB_OFFLINE": "1"}  # workers load MiniLM from disk, never from the hub
        try:
            quiet = {"log_to_driver": False, "logging_level": logging.WARNING,
                     "runtime_env": {"env_vars": env}}
            if address is None:
                # Ray starts workers at nice 15; here they are the command's compute, so they
                # run at its priority, as --backend local's processes do
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=num_cpus, include_dashboard=False, **quiet)
            else:
                ray.init(address=address, **quiet)
        except Exception as err:  # noqa: BLE001 - Ray raises many kinds for a bad address
            ray.shutdown()
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise EscError(f"--ray-address {address}: cannot join a Ray cluster there ({first});"
                           " start one with `ray start --head`, or leave --ray-address out "
                           "for a local instance") from None
        started = True
        stopping.reinstall()  # SIGTERM must still stop this command's tasks, then Ray
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """HOST:PORT must answer; Ray itself retries an unreachable address for minutes."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise EscError(f"--ray-address {address}: expected auto or HOST:PORT, e.g. "
                       "10.0.0.1:6379")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise EscError(f"--ray-address {address}: cannot join a Ray cluster there ({err}); "
                       "start one with `ray start --head`, or leave --ray-address out for a "
                       "local instance") from None


def _wait_all(ray, refs: dict, on_ready, poll) -> None:
    """Wait for every task in ``refs`` (ref -> key), calling ``on_ready(key, result)`` as each
    ends and ``poll()`` between; on any failure or interrupt the rest are cancelled."""
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for ref in ready:
                key = refs.pop(ref)
                on_ready(key, _get(ray, ref))
            poll()
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def _get(ray, ref):
    """``ray.get``, with an EscError raised in a worker given back as itself (one line)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, EscError):
            raise EscError(str(cause)) from None
        raise


def _need(path: Path) -> None:
    """In a worker: the path the driver named must be visible here too."""
    if not Path(path).exists():
        raise EscError(f"{path}: not visible on worker {socket.gethostname()}; --out and the "
                       "inputs must lie on a filesystem every Ray node sees")


# -- collect ---------------------------------------------------------------------------------
class StoreWriter:
    """The one actor that writes blocks into the dataset's zarr store."""

    def __init__(self, store_path: str, samples_per_domain: int):
        import zarr


        group = zarr.open_group(store_path, mode="r+")
        self.arrays = {name: group[name] for name in ARRAYS}
        self.samples_per_domain = samples_per_domain
        self.written = 0

    def write(self, domain: int, start: int, block: dict) -> None:
        rows = slice(domain * self.samples_per_domain + start,
                     domain * self.samples_per_domain + start + len(block["action"]))
        for name, values in block.items():
            self.arrays[name][rows] = values
        self.written += len(block["action"])

    def samples_written(self) -> int:
        return self.written


def _collect_domain(spec: dict, config, writer, store_path: str) -> int:
    """A Ray task: one domain's samples, sent block by block to the writer (two in flight)."""
    import ray


    _need(Path(store_path))
    in_flight = []
    for start, block in domain_samples(spec, config):
        in_flight.append(writer.write.remote(spec["domain"], start, block))
        if len(in_flight) > 2:
            ray.get(in_flight.pop(0))
    ray.get(in_flight)
    return spec["domain"]


def collect_domains(specs: list[dict], config, todo: list[int], store_path: Path, on_done,
                    advance, address: str | None = None, workers: int | None = None) -> None:
    """Run ``todo``'s domains as Ray tasks; ``on_done(d)`` as each is written, ``advance(n)``
    with the samples written since last time."""
    with ray_session(address, num_cpus=workers) as ray:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(),
                                              soft=False)
        writer = ray.remote(num_cpus=0)(StoreWriter).options(scheduling_strategy=here).remote(
            str(store_path.resolve()), config.samples_per_domain)
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_collect_domain)
        refs = {task.remote(specs[d], config, writer, str(store_path.resolve())): d
                for d in todo}
        seen = [0]

        def poll() -> None:
            written = ray.get(writer.samples_written.remote())
            advance(written - seen[0])
            seen[0] = written

        _wait_all(ray, refs, lambda d, _: on_done(d), poll)
        poll()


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
                 tensorboard: bool, session: str) -> str:
    """A Ray task: one group's seeds trained side by side, committed as a run at ``out``;
    a retry resumes from the group's last checkpoint."""
    from esc_cli.finetune import finetune

    if set_path is not None:
        _need(Path(set_path))
    _need(Path(out).parent)
    with open(Path(out).parent / f"{Path(out).name}.{ATTEMPTS_FILE}", "a") as file:
        file.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                               "time": time.time(), "session": session}) + "\n")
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
                 address: str | None, session: str) -> Artifact:
    """One run artifact from the groups' runs: curves and stacked weights in seed order."""
    from esc_cli.finetune import commit_run, curves_file, read_curves, run_epsilons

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
    retries = {name: max(0, sum(a.get("session") == session for a in found) - 1)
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


def finetune_runs(jobs: list[tuple], seeds_per_task: int = 16, resume: bool = False,
                  address: str | None = None, quiet: bool = False, tensorboard: bool = True,
                  force: bool = False, workers: int | None = None) -> list[tuple[Artifact, bool]]:
    """Train every ``(config, set_path, out)`` in ``jobs`` at once on Ray: all groups of all
    runs are submitted together. Returns each run's (artifact, skipped)."""
    from esc_cli.finetune import prepare_run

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
        refs, groups, bars, totals = {}, {}, {}, {}
        session = uuid.uuid4().hex  # tells this command's attempts from an earlier one's
        start = time.perf_counter()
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
                                 session)] = (index, key)
            bars[index] = bar.add_task(f"finetune {config.method}", total=config.steps,
                                       status=f"0/{len(groups[index])} groups")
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

        _wait_all(ray, refs, on_ready, poll)
        seconds = time.perf_counter() - start
        for index, config, _set_path, writer in prepared:
            results[index] = (merge_groups(writer, config, groups[index], seconds,
                                           seeds_per_task, address, session), False)
    return [results[i] for i in range(len(jobs))]
