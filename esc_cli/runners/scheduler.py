"""Many finetune runs at once: ``workers`` processes on this machine, or seed groups on Ray.

``esc study`` and ``esc pipeline`` hand their runs here as :class:`Job`\\ s. Locally each run
trains in its own process with one torch thread (a run depends only on its config and
seeds, so the numbers are the same however many run at once); the progress comes back
through a queue to one bar per run: env steps, steps/s, last success, ETA. An interrupt
(SIGINT, SIGTERM) ends every worker; each run resumes from its last checkpoint when the
same command runs again. On Ray, :func:`esc_cli.runners.raybackend.finetune_runs` submits every
run's seed groups at once and retries a group whose worker died.
"""

from __future__ import annotations

import multiprocessing
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from esc_cli.base import stopping
from esc_cli.base.artifacts import Artifact
from esc_cli.base.console import console, progress
from esc_cli.downstream.finetune import FinetuneConfig, finetune
from esc_cli.runners.raybackend import finetune_runs


@dataclass(frozen=True)
class Job:
    label: str  # its bar and its lines: the method, or task/arm
    config: FinetuneConfig
    set_path: Path | None
    out: Path


_UPDATES = None  # in a worker process: the queue its progress goes to


def _init_worker(updates) -> None:
    global _UPDATES
    stopping.worker_defaults()  # the parent stops us with SIGTERM; Ctrl-C is the parent's
    _UPDATES = updates


def _run_job(job: Job, tensorboard: bool) -> tuple[Artifact, bool]:
    """One run in a worker process; its progress goes to the worker's queue."""
    return finetune(job.config, set_path=job.set_path, out=job.out, quiet=True, threads=1,
                    resume=True, tensorboard=tensorboard,
                    on_progress=lambda step, text: _UPDATES.put((job.label, step, text)))


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """End a pool's worker processes now (interrupt or failure): ``shutdown`` alone would
    wait for every running job. A finetune killed here resumes from its last checkpoint."""
    processes = list((pool._processes or {}).values())  # noqa: SLF001 - no public way in 3.11
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join()


def done_line(label: str, artifact: Artifact, what: str) -> None:
    success = artifact.metrics.get("final_success_mean")
    tail = f", final success {success:.2f}" if success is not None else ""
    console.print(f"[green]finetune {label}[/green] {what}: {artifact.path} "
                  f"({artifact.id[:12]}){tail}", highlight=False)


class Rates:
    """Env steps per second of each running job, from the steps it reported and when."""

    def __init__(self):
        self.first: dict[str, tuple[int, float]] = {}

    def status(self, job: Job, step: int, text: str) -> str:
        now = time.perf_counter()
        first_step, first_time = self.first.setdefault(job.label, (step, now))
        seeds = job.config.seeds
        rate = (step - first_step) * seeds / max(now - first_time, 1e-9)
        rate_text = f"{rate:,.0f} steps/s" if now - first_time > 1 else "- steps/s"
        return f"{step * seeds:,} env steps, {rate_text}, {text}"


def run_local(jobs: list[Job], workers: int, quiet: bool = False, tensorboard: bool = True,
              on_done=None) -> list[tuple[Artifact, bool]]:
    """Every job, ``workers`` at a time (one after another in this process if 1); returns
    each job's (artifact, skipped) in order. ``on_done(job, artifact, skipped)`` hears each
    run as it ends, in this process."""
    results: dict[str, tuple[Artifact, bool]] = {}
    start = time.perf_counter()

    def finished(job: Job, artifact: Artifact, skipped: bool) -> None:
        results[job.label] = (artifact, skipped)
        done_line(job.label, artifact, "reused" if skipped
                  else f"done at {time.perf_counter() - start:.1f} s")
        if on_done is not None:
            on_done(job, artifact, skipped)

    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            console.rule(f"[bold]finetune {job.label}")
            finished(job, *finetune(job.config, set_path=job.set_path, out=job.out,
                                    quiet=quiet, resume=True, tensorboard=tensorboard))
        return [results[job.label] for job in jobs]
    console.rule(f"[bold]finetune: {len(jobs)} runs, {min(workers, len(jobs))} at a time")
    context = multiprocessing.get_context("spawn")  # torch and fork do not mix
    updates = context.Queue()
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                               initializer=_init_worker, initargs=(updates,))
    by_label = {job.label: job for job in jobs}
    rates = Rates()
    try:
        with progress(quiet) as bar:
            bars = {job.label: bar.add_task(f"finetune {job.label}", total=job.config.steps,
                                            status="queued")
                    for job in jobs}
            futures = {pool.submit(_run_job, job, tensorboard): job for job in jobs}
            pending = set(futures)
            while pending:
                ended, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                while not updates.empty():
                    label, step, text = updates.get()
                    bar.update(bars[label], completed=step,
                               status=rates.status(by_label[label], step, text))
                for future in ended:
                    job = futures[future]
                    artifact, skipped = future.result()
                    bar.update(bars[job.label], completed=job.config.steps,
                               status="reused" if skipped else "done")
                    finished(job, artifact, skipped)
    except BaseException:
        stop_pool(pool)
        raise
    finally:
        pool.shutdown(wait=True)
        updates.cancel_join_thread()
    return [results[job.label] for job in jobs]


def run_ray(jobs: list[Job], address: str | None = None, seeds_per_task: int = 16,
            quiet: bool = False, tensorboard: bool = True, workers: int | None = None,
            on_done=None) -> list[tuple[Artifact, bool]]:
    """Every job's seed groups as Ray tasks, all submitted together; returns each job's
    (artifact, skipped) in order, and tells ``on_done`` of each once all have ended."""
    console.rule(f"[bold]finetune: {len(jobs)} runs on Ray")
    start = time.perf_counter()
    results = finetune_runs([(job.config, job.set_path, job.out) for job in jobs],
                            seeds_per_task=seeds_per_task, resume=True, address=address,
                            quiet=quiet, tensorboard=tensorboard, workers=workers)
    for job, (artifact, skipped) in zip(jobs, results, strict=True):
        done_line(job.label, artifact, "reused" if skipped
                  else f"done at {time.perf_counter() - start:.1f} s")
        if on_done is not None:
            on_done(job, artifact, skipped)
    return results
