"""The Typer app: argument handling only; each stage lives in its own module."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from esc_cli.base import stopping
from esc_cli.base.artifacts import EscError, open_artifact
from esc_cli.base.console import console, summary_table, verify_table
from esc_cli.base.raysession import check_backend
from esc_cli.clicommon import (
    Backend,
    CheckpointEvery,
    DatasetIn,
    Device,
    Json,
    Output,
    RayAddress,
    Resume,
    Tensorboard,
    Threads,
    config_option,
    config_options,
    user_errors,
    writes_artifact,
)
from esc_cli.climinari import export_app, import_app
from esc_cli.clistudy import study_app
from esc_cli.clitrain import train_fb, train_idm
from esc_cli.downstream.protocol import DEFAULT_PROTOCOL, expand, parse_epsilons
from esc_cli.downstream.runconfig import FinetuneConfig
from esc_cli.pretrain.embodied_set import BuildSetConfig
from esc_cli.pretrain.rollout import CollectConfig
from esc_cli.pretrain.sf import SFConfig
from esc_cli.pretrain.vae import VAEConfig
from esc_cli.runners.raybackend import finetune_runs

app = typer.Typer(
    help="esc: pre-train an embodied set on MiniGrid and reuse it to learn new tasks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

app.add_typer(export_app, name="export")
app.add_typer(import_app, name="import")
app.add_typer(study_app, name="study")
app.command("train-fb")(train_fb)
app.command("train-idm")(train_idm)


@app.command()
@user_errors
def info(
    path: Annotated[Path, typer.Argument(help="An artifact directory.")],
    as_json: Json = False,
) -> None:
    """Show an artifact's manifest: kind, id, config, inputs, metrics, sizes."""
    artifact = open_artifact(path)
    if as_json:
        sys.stdout.write(json.dumps(artifact.manifest, indent=2, default=str) + "\n")
    else:
        console.print(summary_table(artifact))


@app.command("ls")
@user_errors
def ls(
    directory: Annotated[Path, typer.Argument(help="Where to look (default: artifacts/).")] = (
        Path("artifacts")),
    kind: Annotated[str | None, typer.Option(
        help="Only this kind (dataset, vae, sf, set, run, report, diagnosis); with --tree, "
             "the subtrees that start at it.")] = None,
    tree: Annotated[bool, typer.Option("--tree", help="Show the lineage as a tree.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the rows as a JSON list.")] = (
        False),
) -> None:
    """List every artifact under a directory: kind, id, path, created, config, headline."""
    from rich.console import Console

    from esc_cli.base import listing

    listing.check_kind(kind)
    entries = listing.find(directory)
    if as_json:
        sys.stdout.write(json.dumps(listing.rows(entries, directory, kind), indent=2,
                                    ensure_ascii=False) + "\n")
        return
    shown = [e for e in entries if kind is None or e.kind == kind]
    if not shown:
        console.print(f"no {kind + ' ' if kind else ''}artifacts under {directory}",
                      highlight=False)
        return
    # the listing is the output: stdout; a tree line is never cut (the table folds instead)
    out = Console(width=10_000) if tree else Console()
    if tree:
        out.print(listing.tree(entries, directory, kind))
    else:
        out.print(listing.table(shown, directory))


@app.command()
@user_errors
def verify(
    path: Annotated[Path, typer.Argument(help="An artifact directory.")],
    inputs: Annotated[bool, typer.Option(
        "--inputs", help="Also every artifact upstream of it, through its lineage.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Re-hash an artifact's files against its manifest: ok, missing, changed, unexpected."""
    from esc_cli.base.verify import verify as run_verify

    results = run_verify(path, inputs=inputs)
    if as_json:
        sys.stdout.write(json.dumps({"ok": all(r.ok for r in results),
                                     "artifacts": [r.as_json() for r in results]},
                                    indent=2) + "\n")
    else:
        console.print(verify_table(results))
    if not all(r.ok for r in results):
        raise typer.Exit(1)


@app.command()
@user_errors
@writes_artifact()
@config_options(CollectConfig)
def collect(
    config: CollectConfig,
    workers: Annotated[int, typer.Option(help="Worker processes (default: all cores).")] = 0,
    backend: Backend = "local",
    ray_address: RayAddress = None,
    *,
    output: Output,
) -> None:
    """Collect reward-free uniform-random experience in the pre-training domains."""
    from esc_cli.pretrain import collect as stage

    artifact, skipped = stage.collect(
        config, workers=workers or os.cpu_count() or 1, out=output.out, force=output.force,
        quiet=output.as_json, backend=backend, ray_address=ray_address,
    )
    output.report(artifact, skipped)


@app.command("train-vae")
@user_errors
@writes_artifact("dataset")
@config_options(VAEConfig)
def train_vae(
    dataset: DatasetIn,
    config: VAEConfig,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    *,
    output: Output,
) -> None:
    """Train the VAE that maps a view x to features phi (Sec. 3.1)."""
    from esc_cli.pretrain import vae as stage

    artifact, skipped = stage.train_vae(
        config, dataset, out=output.out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=output.force, quiet=output.as_json, threads=threads,
        tensorboard=tensorboard,
    )
    output.report(artifact, skipped)


@app.command("train-sf")
@user_errors
@writes_artifact("dataset", "vae")
@config_options(SFConfig)
def train_sf(
    dataset: DatasetIn,
    vae: Annotated[Path, typer.Option(help="A vae artifact (esc train-vae): phi.")],
    config: SFConfig,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    *,
    output: Output,
) -> None:
    """Train domain-invariant successor features psi(x, a) (Sec. 3.2, App. A)."""
    from esc_cli.pretrain import sf as stage

    artifact, skipped = stage.train_sf(
        config, dataset, vae, out=output.out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=output.force, quiet=output.as_json, threads=threads,
        tensorboard=tensorboard,
    )
    output.report(artifact, skipped)


@app.command("build-set")
@user_errors
@writes_artifact("dataset", "sf")
@config_options(BuildSetConfig)
def build_set(
    dataset: Annotated[Path, typer.Option(help="A dataset artifact (esc collect).")],
    sf: Annotated[Path, typer.Option(help="An sf artifact trained on that dataset.")],
    config: BuildSetConfig,
    device: Device = "cpu",
    *,
    output: Output,
) -> None:
    """Cluster successor features into the embodied set of prototypes (Algorithm 1)."""
    from esc_cli.pretrain import embodied_set as stage

    artifact, skipped = stage.build_set(config, dataset, sf, out=output.out, device=device,
                                        force=output.force, quiet=output.as_json)
    output.report(artifact, skipped)


def finetune_config(hyper: list[str] | None, eval_epsilon: str | None, protocol: str | None,
                    **values) -> FinetuneConfig:
    """finetune's config from its options: ``--hp NAME=VALUE`` items, ``--eval-epsilon``'s
    text, and ``--protocol`` expanded into the epsilons and DQN options it names."""
    overrides = {}
    for item in hyper or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise EscError(f"--hp {item}: expected NAME=VALUE, e.g. --hp learning_rate=1e-3")
        overrides[name.strip()] = value.strip()
    epsilons = None if eval_epsilon is None else parse_epsilons(eval_epsilon)
    epsilons, overrides = expand(protocol, values["method"], epsilons, overrides)
    return FinetuneConfig(**values, hyper=overrides, protocol=protocol or DEFAULT_PROTOCOL,
                          eval_epsilon=epsilons[0] if len(epsilons) == 1 else epsilons)


@app.command()
@user_errors
@writes_artifact("set_")
@config_options(FinetuneConfig, build=finetune_config)
def finetune(
    config: FinetuneConfig,
    set_: Annotated[Path | None, typer.Option(
        "--set", help="A set artifact (esc build-set); needed by dqn-embodied, er, dqn-vae.")]
    = None,
    threads: Annotated[int, typer.Option(help="Torch threads (small nets: 1 is fastest).")] = 1,
    resume: Annotated[bool, typer.Option(
        help="Continue an interrupted run from its last evaluation's checkpoint.")] = False,
    backend: Backend = "local",
    ray_address: RayAddress = None,
    seeds_per_task: Annotated[int, typer.Option(
        help="--backend ray: seeds trained side by side in one Ray task.")] = 16,
    tensorboard: Tensorboard = True,
    *,
    output: Output,
) -> None:
    """Train downstream agents: dqn-embodied (Algorithm 2) and the baselines."""
    from esc_cli.downstream import finetune as stage

    check_backend(backend, seeds_per_task)
    if backend == "ray":
        config.validate()  # bad input is refused before Ray starts
        (artifact, skipped), = finetune_runs([(config, set_, output.out)], seeds_per_task,
                                             resume, ray_address, output.as_json, tensorboard,
                                             output.force)
    else:
        artifact, skipped = stage.finetune(config, set_, out=output.out, force=output.force,
                                           quiet=output.as_json, threads=threads,
                                           resume=resume, tensorboard=tensorboard)
    output.report(artifact, skipped)


# diagnose takes finetune's task options as they are
Task, RoomSize, Boxes, MaxEpisodeSteps = (
    config_option(FinetuneConfig, name)
    for name in ("task", "room_size", "boxes", "max_episode_steps"))


@app.command()
@user_errors
@writes_artifact("set_", "fb")
def diagnose(
    set_: Annotated[Path, typer.Option("--set", help="A set artifact (esc build-set); its sf "
                                       "and vae are found through its lineage.")],
    task: Task,
    room_size: RoomSize = None,
    boxes: Boxes = None,
    max_episode_steps: MaxEpisodeSteps = None,
    episodes: Annotated[int, typer.Option(
        help="Fresh greedy episodes per offline policy.")] = 400,
    replay_episodes: Annotated[int, typer.Option(
        help="Uniform-random episodes of the fixed replay.")] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the replay, the episodes and the random "
                                      "groups.")] = 0,
    threads: Annotated[int, typer.Option(help="Torch threads.")] = 1,
    fb: Annotated[Path | None, typer.Option(
        "--fb", help="An fb artifact (esc train-fb): also score its zero-shot policy, z from "
        "the replay's first 20 rewarded episodes (fb_zero_shot).")] = None,
    *,
    output: Output,
) -> None:
    """Can this set carry value for this task? Coverage, value alignment, offline Algorithm 2
    (and, with --fb, forward-backward's zero-shot policy)."""
    from esc_cli.analysis import diagnose as stage

    config = stage.DiagnoseConfig(task=task, episodes=episodes, replay_episodes=replay_episodes,
                                  seed=seed, room_size=room_size, boxes=boxes,
                                  max_episode_steps=max_episode_steps)
    if threads < 1:
        raise EscError(f"--threads {threads}: must be at least 1")
    artifact, skipped = stage.diagnose(config, set_, out=output.out, force=output.force,
                                       quiet=output.as_json, threads=threads, fb_path=fb)
    output.report(artifact, skipped)
    if not output.as_json:
        console.print(stage.read_report(artifact), markup=False, highlight=False,
                      soft_wrap=True)


@app.command("eval")
@user_errors
@writes_artifact("runs")
def eval_(
    runs: Annotated[
        list[Path] | None,
        typer.Argument(help="Run artifacts of one task, any methods.", show_default=False),
    ] = None,
    runs_follow: Annotated[
        bool,
        typer.Option("--runs", help="Marks the run list, as in: esc eval --runs R1 R2 ... "
                     "(optional; the runs may also be given without it)."),
    ] = False,
    threshold: Annotated[
        float, typer.Option(help="Success rate whose first crossing is steps_to_threshold.")
    ] = 0.5,
    bootstrap_samples: Annotated[
        int, typer.Option(help="Bootstrap resamples of the seeds (B).")
    ] = 2000,
    seed: Annotated[int, typer.Option(help="Seed of the bootstrap resampling.")] = 0,
    min_seeds: Annotated[int, typer.Option(
        help="Seeds per method below which no verdict (ahead/behind) is given.")] = 10,
    eval_epsilon: Annotated[float | None, typer.Option(
        help="Read each run's curve scored at this epsilon (runs scored at several have one "
        "each). Default: each run's first.", show_default=False)] = None,
    *,
    output: Output,
) -> None:
    """Compare runs of one task: curves with bootstrap bands and a summary table."""
    from esc_cli.analysis import report as stage

    config = stage.EvalConfig(
        threshold=threshold, bootstrap_samples=bootstrap_samples, seed=seed,
        min_seeds=min_seeds, eval_epsilon=eval_epsilon,
    )
    artifact, skipped = stage.evaluate(config, list(runs or []), out=output.out,
                                       force=output.force)
    output.report(artifact, skipped)
    if not output.as_json:
        summary = stage.read_summary(artifact)
        console.print(stage.summary_markdown(summary), markup=False, highlight=False,
                      soft_wrap=True)


@app.command()
@user_errors
def pipeline(
    scale: Annotated[str, typer.Option(help="smoke (tests, ~1 min), small (~15-20 min on "
                                       "2 cores) or paper (the paper's sizes).")] = "small",
    task: Annotated[str | None, typer.Option(
        help="Downstream task, in place of the scale's study's (studies/pipeline-<scale>.toml: "
             "put-near).")] = None,
    out: Annotated[Path | None, typer.Option(help="Directory of the stages' artifacts "
                                             "(default: artifacts/pipeline-<scale>).")] = None,
    workers: Annotated[int, typer.Option(help="Processes for collect, and finetune methods "
                                         "trained at once (0: all cores).")] = 0,
    device: Device = "cpu",
    backend: Backend = "local",
    ray_address: RayAddress = None,
    tensorboard: Tensorboard = True,
) -> None:
    """Run the whole chain, reusing finished stages: pre-training (collect to build-set),
    the scale's study (studies/pipeline-<scale>.toml) on the set it built, and eval."""
    from esc_cli.runners import pipeline as stage

    stage.pipeline(scale, task=task, out=out, workers=workers or os.cpu_count() or 1,
                   device=device, tensorboard=tensorboard, backend=backend,
                   ray_address=ray_address)


def main() -> None:
    from esc_cli.base.artifacts import COMMAND_ENV

    # recorded in partial directories, so esc ls can say how to resume (workers inherit it)
    os.environ[COMMAND_ENV] = json.dumps(["esc", *sys.argv[1:]])
    stopping.install()  # SIGTERM, like Ctrl-C, stops every worker and keeps what resumes
    app()
