"""`esc finetune`: downstream DQN runs, many seeds side by side (Sec. 3.3, Sec. 5, App. A.2).

Methods (``--method``): ``dqn-embodied`` (Algorithm 2), ``dqn`` on [x, z], ``er`` (DQN whose
replay also holds the whole pre-training dataset), ``dqn-vae`` (DQN on [phi_VAE(x), z],
VAE frozen) and ``dqn-no-text`` (DQN on x alone).

N seeds train in one process, CleanRL-style, as one loop over a vector of N envs: one
forward picks every seed's action, one batched update trains every seed's networks
(:mod:`esc_cli.rl.qnets`), replay buffers are (N, capacity) tensors. Each seed keeps its own
weights, buffer, exploration and env seeds, so its curve is the same alone or among others.

Views are stored once in a shared :class:`ViewTable` (distinct 7x7x3 views -> row id) and
buffers hold row ids. Frozen per-view features (phi_VAE(x), and the 6 nearest prototypes
Pi(x, a) of dqn-embodied) are computed once per distinct view, in fixed blocks of 8 views,
so a value never depends on which other views were new at the same step; likewise each
distinct text is embedded once (:class:`esc_cli.rl.text.TextTable`).

After each evaluation the whole run state is checkpointed (:meth:`Runner.checkpoint`), so
``resume`` continues an interrupted run exactly.

Its pieces: :mod:`esc_cli.downstream.runconfig` (the config and what a run records),
:mod:`esc_cli.downstream.pretrained` (the inputs from ``--set``),
:mod:`esc_cli.downstream.runner` (the side-by-side state), :mod:`esc_cli.methods` (each
method's networks, batch, targets and update), :mod:`esc_cli.downstream.evaluation`
(scoring, and ``random``); here the loop (:func:`train`) and the stage around it.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.console import console
from esc_cli.base.device import torch_threads
from esc_cli.base.stage import Stage
from esc_cli.base.writer import ArtifactWriter
from esc_cli.downstream.evaluation import eval_steps, random_curve_rows
from esc_cli.downstream.pretrained import Pretrained, open_pretrained
from esc_cli.downstream.runconfig import (
    CURVE_COLUMNS,
    FinetuneConfig,
    curves_file,
    run_config,
    run_epsilons,
)
from esc_cli.downstream.runlog import RunLog
from esc_cli.downstream.runner import Runner, curve_rows
from esc_cli.envs import TaskSpec, resolve_task
from esc_cli.methods.registry import get_method, make_hyper


def train(runner: Runner, on_eval=None, on_step=None, on_checkpoint=None
          ) -> tuple[list[tuple], dict]:
    """The CleanRL-style loop over all seeds at once, from ``runner.step`` on; returns the
    curve rows and metrics. ``on_eval(step, success, returns)`` hears each evaluation
    ((N,) arrays), ``on_step(step, losses)`` every step; ``on_checkpoint()`` is called after
    each evaluation but the last (the moment a checkpoint is worth taking)."""
    config, hyper, agent = runner.config, runner.hyper, runner.agent
    evals = set(eval_steps(config.steps, config.eval_every))
    resumed_from = runner.step
    t0 = time.perf_counter()
    eval_seconds = 0.0
    for global_step in range(runner.step, config.steps):
        actions = runner.act(global_step)
        runner.env_step(actions)
        if global_step >= hyper.learning_starts and global_step % hyper.train_frequency == 0:
            runner.losses = agent.update(runner.sample(), global_step)
        if global_step % hyper.target_network_frequency == 0:
            agent.sync_targets()
        runner.step = global_step + 1
        if runner.step in evals:
            e0 = time.perf_counter()
            round_ = len(runner.rows) // len(runner.seeds)
            primary, *others = config.eval_epsilons
            for eps in others:
                runner.extra_rows[eps] += curve_rows(runner, *runner.evaluate(round_, eps))
            success, returns = runner.evaluate(round_, primary)
            eval_seconds += time.perf_counter() - e0
            runner.eval_seconds += time.perf_counter() - e0
            runner.rows += curve_rows(runner, success, returns)
            if on_eval is not None:
                on_eval(runner.step, success, returns)
            if on_checkpoint is not None and runner.step < config.steps:
                on_checkpoint()
        if on_step is not None:
            on_step(runner.step, runner.losses)
    seconds = time.perf_counter() - t0
    env_steps = (config.steps - resumed_from) * config.seeds
    metrics = {
        "seconds": round(seconds, 3),
        "eval_seconds": round(eval_seconds, 3),
        "env_steps": env_steps,
        "env_steps_per_s": round(env_steps / max(seconds - eval_seconds, 1e-9), 1),
        "steps_resumed_from": resumed_from,
        "distinct_views": len(runner.views),
        "distinct_texts": len(runner.texts) if runner.texts is not None else 0,
        **runner.agent.metrics(),
        **{f"final_{k}": round(v, 6) for k, v in runner.losses.items()},
    }
    return runner.rows, metrics


def write_curves(path: Path, rows: list[tuple]) -> None:
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(CURVE_COLUMNS)
        for seed, step, success, mean_return in sorted(rows, key=lambda r: (r[0], r[1])):
            writer.writerow([seed, step, f"{success:.6g}", f"{mean_return:.6g}"])


def read_curves(path: Path) -> list[tuple]:
    """A ``curves.csv`` back as rows (seed, step, success_rate, mean_return)."""
    with path.open(newline="") as file:
        return [(int(r["seed"]), int(r["step"]), float(r["success_rate"]),
                 float(r["mean_return"])) for r in csv.DictReader(file)]


def finetune(config: FinetuneConfig, set_path: Path | None = None, out: Path | None = None,
             force: bool = False, quiet: bool = False, threads: int = 1, resume: bool = False,
             on_progress=None, tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the run artifact and whether it already existed (skipped).

    A checkpoint (:meth:`Runner.checkpoint`) is written into the partial directory after
    every evaluation but the last; ``resume`` continues an interrupted run from it, with
    the same numbers as a run never interrupted. Without one, an interrupt leaves nothing.

    ``on_progress(step, status)``, if given, hears what the progress bar shows (the
    pipeline uses it to show runs trained in other processes).

    ``threads``: torch intra-op threads while training. One by default: the networks are
    small, so a second thread buys little and, on a busy machine, its spin-waits can slow
    a run down many times over.

    ``tensorboard``: write TensorBoard event files into the run (not part of its id).
    """
    if threads < 1:
        raise EscError(f"--threads {threads}: must be at least 1")
    spec, hyper, pretrained, writer = prepare_run(config, set_path, out, force,
                                                  {"device": "cpu", "threads": threads,
                                                   "tensorboard": tensorboard})
    if (existing := writer.existing()) is not None:
        return existing, True
    if not get_method(config.method).learns:
        return _run_random(config, spec, writer, quiet), False
    with torch_threads(threads):
        return _run(config, spec, hyper, pretrained, writer, quiet, resume, on_progress,
                    tensorboard)


def _run_random(config: FinetuneConfig, spec: TaskSpec, writer: ArtifactWriter,
                quiet: bool) -> Artifact:
    """``random``: the uniform policy scored in the rounds of a ``--steps`` run (no training,
    no network, no checkpoint: it takes minutes)."""
    seeds = [config.seed + i for i in range(config.seeds)]
    stage = Stage(writer, "finetune random", config.steps, quiet=quiet, tensorboard=False)
    stage.begin(resume=False)
    t0 = time.perf_counter()
    with stage.running(0, f"{config.seeds} seeds, uniform over the 6 actions"):
        rows = random_curve_rows(spec, seeds, config.steps, config.eval_every,
                                 config.eval_episodes,
                                 lambda step, success: stage.show(
                                     step, f"success {np.mean(success):.2f}"))
    seconds = time.perf_counter() - t0
    metrics = {"seconds": round(seconds, 3), "eval_seconds": round(seconds, 3),
               "env_steps": 0}
    return commit_run(writer, rows, None, seeds, metrics, commit=stage.commit)


def prepare_run(config: FinetuneConfig, set_path: Path | None, out: Path | None, force: bool,
                runtime: dict) -> tuple[TaskSpec, object, Pretrained, ArtifactWriter]:
    """Check the config, open the pre-trained inputs, and make the run's writer (its id)."""
    config.validate()
    spec = resolve_task(config.task, config.room_size, config.boxes, config.max_episode_steps)
    hyper = make_hyper(config.method, config.hyper)
    method = get_method(config.method)
    if not method.learns and set_path is not None:
        console.print(f"[yellow]note:[/yellow] --method {method.name} has no network: it ignores "
                      f"--set {set_path}", highlight=False, soft_wrap=True)
        set_path = None
    pretrained = open_pretrained(config.method, set_path, hyper, config.fb, config.idm)
    if config.protocol is not None:
        runtime = {**runtime, "protocol": config.protocol}
    writer = ArtifactWriter("run", run_config(config, spec, hyper, pretrained.inputs),
                            inputs=pretrained.inputs,
                            out=out, force=force, runtime=runtime)
    return spec, hyper, pretrained, writer


def commit_run(writer: ArtifactWriter, rows: list[tuple], weights: dict[str, torch.Tensor],
               seeds: list[int], metrics: dict, extra_rows: dict | None = None,
               commit=None) -> Artifact:
    """Write ``curves.csv`` (and each further epsilon's ``curves-eps<e>.csv``) and, unless
    ``weights`` is None (``random`` has none), ``model.safetensors`` into the partial
    directory, then the manifest (``commit``: the writer's, or the stage's, which first
    drops the checkpoint): the run is complete."""
    partial, config = writer.partial, writer.config
    epsilons = run_epsilons(config)
    curves = {epsilons[0]: rows, **(extra_rows or {})}
    writer.shapes, writer.dtypes = {}, {}
    for eps, eps_rows in curves.items():
        name = curves_file(eps, epsilons[0])
        write_curves(partial / name, eps_rows)
        writer.shapes[name] = [len(eps_rows), len(CURVE_COLUMNS)]
        writer.dtypes[name] = "csv"
    if weights is not None:
        save_file(weights, str(partial / "model.safetensors"),
                  metadata={"seeds": ",".join(map(str, seeds)), "method": config["method"]})
        writer.shapes |= {k: list(v.shape) for k, v in weights.items()}
        writer.dtypes |= {k: str(v.dtype).removeprefix("torch.") for k, v in weights.items()}
    final = {s: sr for s, step, sr, _ in rows if step == config["steps"]}
    metrics["final_success_mean"] = round(float(np.mean(list(final.values()))), 6)
    for eps, eps_rows in (extra_rows or {}).items():
        final = [sr for _, step, sr, _ in eps_rows if step == config["steps"]]
        metrics[f"final_success_mean_eps{eps:g}"] = round(float(np.mean(final)), 6)
    writer.metrics = metrics
    return (commit or writer.commit)()


def _run(config: FinetuneConfig, spec: TaskSpec, hyper, pretrained: Pretrained,
         writer: ArtifactWriter, quiet: bool, resume: bool, on_progress=None,
         tensorboard: bool = True) -> tuple[Artifact, bool]:
    """The run inside the stage skeleton (:class:`esc_cli.base.stage.Stage`): a checkpoint
    after every evaluation but the last, resumed exactly by ``resume``."""
    runner = Runner(config, spec, hyper, pretrained)
    stage = Stage(writer, f"finetune {config.method}", config.steps, quiet=quiet,
                  tensorboard=tensorboard, on_progress=on_progress)
    saved = stage.begin(resume)
    if saved is not None:
        runner.restore(saved)
    resumed = f", resumed at step {runner.step}" if runner.step else ""
    with stage.running(runner.step, f"{config.seeds} seeds{resumed}"):
        run_log = RunLog(runner, stage.log)
        latest = {"success": float(np.mean([r[2] for r in runner.rows[-config.seeds:]]))
                  if runner.rows else None}

        def on_eval(step, success, returns):
            latest["success"] = float(np.mean(success))
            run_log.on_eval(step, success, returns)

        def on_step(step, losses):
            run_log.on_step(step, losses)
            if step % 200 == 0 or step == config.steps:
                sr = latest["success"]
                text = f"success {sr:.2f}" if sr is not None else "success -"
                if "q_loss" in losses:
                    text += f"  q_loss {losses['q_loss']:.4f}"
                stage.show(step, text)

        rows, metrics = train(runner, on_eval, on_step,
                              lambda: stage.save(runner.step, runner.checkpoint()))
        weights = runner.agent.weights()
    return commit_run(writer, rows, weights, runner.seeds, metrics, runner.extra_rows,
                      commit=stage.commit), False
