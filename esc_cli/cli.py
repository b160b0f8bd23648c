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
from esc_cli.base.console import console, report, summary_table, verify_table
from esc_cli.base.raysession import check_backend
from esc_cli.clicommon import (
    Backend,
    BatchSize,
    Boxes,
    CheckpointEvery,
    DatasetIn,
    Device,
    Force,
    Holdout,
    Json,
    MaxEpisodeSteps,
    Out,
    RayAddress,
    Resume,
    RoomSize,
    Steps,
    Task,
    Tensorboard,
    Threads,
    VerifyInputs,
    user_errors,
    verifies,
)
from esc_cli.climinari import export_app, import_app
from esc_cli.clistudy import study_app
from esc_cli.downstream.protocol import DEFAULT_PROTOCOL, expand, parse_epsilons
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
def collect(
    domains: Annotated[int, typer.Option(help="Use the first N of the 150 domains.")] = 150,
    samples_per_domain: Annotated[int, typer.Option(help="Samples collected per domain.")] = (
        1_000_000
    ),
    episode_length: Annotated[int, typer.Option(help="Steps per episode before reset.")] = 100,
    seed: Annotated[int, typer.Option(help="Seed of the layouts, placements and policy.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes (default: all cores).")] = 0,
    backend: Backend = "local",
    ray_address: RayAddress = None,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Collect reward-free uniform-random experience in the pre-training domains."""
    from esc_cli.pretrain import collect as stage

    config = stage.CollectConfig(
        domains=domains,
        samples_per_domain=samples_per_domain,
        episode_length=episode_length,
        seed=seed,
    )
    artifact, skipped = stage.collect(
        config, workers=workers or os.cpu_count() or 1, out=out, force=force, quiet=as_json,
        backend=backend, ray_address=ray_address,
    )
    report(artifact, as_json, skipped)


@app.command("train-vae")
@user_errors
@verifies("dataset")
def train_vae(
    dataset: DatasetIn,
    latent_dim: Annotated[int, typer.Option(help="Size d of the latent phi.")] = 32,
    steps: Steps = 3000,
    batch_size: BatchSize = 256,
    lr: Annotated[float, typer.Option(help="Adam learning rate.")] = 1e-3,
    beta: Annotated[float, typer.Option(help="Weight of the KL term (1 = ELBO).")] = 1.0,
    hidden: Annotated[int, typer.Option(help="Width of the MLP layers.")] = 256,
    holdout: Holdout = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of init, batches and sampling.")] = 0,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Train the VAE that maps a view x to features phi (Sec. 3.1)."""
    from esc_cli.pretrain import vae as stage

    config = stage.VAEConfig(latent_dim=latent_dim, hidden=hidden, steps=steps,
                             batch_size=batch_size, lr=lr, beta=beta, seed=seed,
                             holdout=holdout)
    artifact, skipped = stage.train_vae(
        config, dataset, out=out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=force, quiet=as_json, threads=threads, tensorboard=tensorboard,
    )
    report(artifact, as_json, skipped)


@app.command("train-sf")
@user_errors
@verifies("dataset", "vae")
def train_sf(
    dataset: DatasetIn,
    vae: Annotated[Path, typer.Option(help="A vae artifact (esc train-vae): phi.")],
    gamma: Annotated[float, typer.Option(help="Discount of the successor features.")] = 0.95,
    cumulant: Annotated[str, typer.Option(
        help="TD cumulant: current = phi(x) (Eq. 2-3), next = phi(x') (Eq. 1).")] = "current",
    lambda_u: Annotated[float, typer.Option(help="Weight of the adversarial domain term.")] = (
        1.0
    ),
    lambda_l: Annotated[float, typer.Option(help="Weight of the JSD MI lower bound.")] = 1.0,
    steps: Steps = 3000,
    batch_size: BatchSize = 256,
    lr: Annotated[float, typer.Option(help="Adam learning rate of psi.")] = 3e-4,
    head_lr: Annotated[float, typer.Option(help="Learning rate of q(Y|psi) and T(x, psi).")] = (
        1e-3
    ),
    tau: Annotated[float, typer.Option(help="Polyak rate of the target network.")] = 0.01,
    hidden: Annotated[int, typer.Option(help="Width of the psi MLP layers.")] = 256,
    adversary_norm: Annotated[bool, typer.Option(
        help="Ours: the adversary sees psi standardised (BatchNorm), as a domain probe.")
    ] = False,
    adversary_steps: Annotated[int, typer.Option(
        help="Ours: the adversary's own steps per psi step (1: the paper's joint step).")
    ] = 1,
    holdout: Holdout = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of init, batches and shuffles.")] = 0,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Train domain-invariant successor features psi(x, a) (Sec. 3.2, App. A)."""
    from esc_cli.pretrain import sf as stage

    config = stage.SFConfig(gamma=gamma, cumulant=cumulant, lambda_u=lambda_u,
                            lambda_l=lambda_l, steps=steps,
                            batch_size=batch_size, lr=lr, head_lr=head_lr, tau=tau,
                            hidden=hidden, adversary_norm=adversary_norm,
                            adversary_steps=adversary_steps, holdout=holdout, seed=seed)
    artifact, skipped = stage.train_sf(
        config, dataset, vae, out=out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=force, quiet=as_json, threads=threads, tensorboard=tensorboard,
    )
    report(artifact, as_json, skipped)


@app.command("build-set")
@user_errors
@verifies("dataset", "sf")
def build_set(
    dataset: Annotated[Path, typer.Option(help="A dataset artifact (esc collect).")],
    sf: Annotated[Path, typer.Option(help="An sf artifact trained on that dataset.")],
    k: Annotated[int, typer.Option(help="N, the number of prototypes.")] = 10_000,
    fit_samples: Annotated[int, typer.Option(
        help="Samples the clustering is fitted on, spread over all domains (0: all, at most "
             "1,000,000); every sample is assigned afterwards.")] = 0,
    seed: Annotated[int, typer.Option(help="Seed of the k-means start.")] = 0,
    max_iter: Annotated[int, typer.Option(help="Lloyd updates at most.")] = 50,
    tol: Annotated[float, typer.Option(help="Stop when inertia improves by less than this "
                                            "fraction.")] = 1e-3,
    init: Annotated[str, typer.Option(help="Start: auto (k-means++ while cheap, else random "
                                           "pairs by count), k-means++ or random.")] = "auto",
    device: Device = "cpu",
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Cluster successor features into the embodied set of prototypes (Algorithm 1)."""
    from esc_cli.pretrain import embodied_set as stage

    config = stage.BuildSetConfig(k=k, fit_samples=fit_samples, seed=seed, max_iter=max_iter,
                                  tol=tol, init=init)
    artifact, skipped = stage.build_set(config, dataset, sf, out=out, device=device,
                                        force=force, quiet=as_json)
    report(artifact, as_json, skipped)


@app.command()
@user_errors
@verifies("set_")
def finetune(
    task: Task,
    method: Annotated[str, typer.Option(
        help="dqn-embodied, dqn, er, dqn-vae, dqn-no-text, or random (the uniform policy).")],
    set_: Annotated[Path | None, typer.Option(
        "--set", help="A set artifact (esc build-set); needed by dqn-embodied, er, dqn-vae.")]
    = None,
    seeds: Annotated[int, typer.Option(help="Independent runs, trained side by side.")] = 1,
    steps: Annotated[int, typer.Option(help="Env steps per seed.")] = 150_000,
    eval_every: Annotated[int, typer.Option(help="Env steps between greedy evaluations.")] = (
        10_000),
    eval_episodes: Annotated[int, typer.Option(help="Episodes per evaluation and seed.")] = 50,
    eval_epsilon: Annotated[str | None, typer.Option(
        help="The evaluation policy's epsilon (0: greedy); several, comma-separated "
        "(0,0.05), score each policy in the same rounds. Default: the protocol's.",
        show_default=False)] = None,
    protocol: Annotated[str | None, typer.Option(
        help="A named protocol (paper, field: see the README) for the evaluation epsilon and "
        "the DQN options; --hp and --eval-epsilon given explicitly win. Default: field.",
        show_default=False)] = None,
    seed: Annotated[int, typer.Option(help="First seed: runs use seed ... seed+seeds-1.")] = 0,
    room_size: RoomSize = None,
    boxes: Boxes = None,
    max_episode_steps: MaxEpisodeSteps = None,
    hp: Annotated[list[str] | None, typer.Option(
        help="Override a hyperparameter, NAME=VALUE (repeatable; see the README).")] = None,
    threads: Annotated[int, typer.Option(help="Torch threads (small nets: 1 is fastest).")] = 1,
    precision: Annotated[str, typer.Option(
        help="The networks' matmuls: fp32, or bf16 (weights, Adam and loss stay float32).")]
    = "fp32",
    resume: Annotated[bool, typer.Option(
        help="Continue an interrupted run from its last evaluation's checkpoint.")] = False,
    backend: Backend = "local",
    ray_address: RayAddress = None,
    seeds_per_task: Annotated[int, typer.Option(
        help="--backend ray: seeds trained side by side in one Ray task.")] = 16,
    tensorboard: Tensorboard = True,
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Train downstream agents: dqn-embodied (Algorithm 2) and the baselines."""
    from esc_cli.downstream import finetune as stage

    overrides = {}
    for item in hp or []:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise EscError(f"--hp {item}: expected NAME=VALUE, e.g. --hp learning_rate=1e-3")
        overrides[name.strip()] = value.strip()
    epsilons = None if eval_epsilon is None else parse_epsilons(eval_epsilon)
    epsilons, overrides = expand(protocol, method, epsilons, overrides)
    config = stage.FinetuneConfig(
        task=task, method=method, seeds=seeds, steps=steps, eval_every=eval_every,
        eval_episodes=eval_episodes, seed=seed, room_size=room_size, boxes=boxes,
        max_episode_steps=max_episode_steps, hyper=overrides, precision=precision,
        eval_epsilon=epsilons[0] if len(epsilons) == 1 else epsilons,
        protocol=protocol or DEFAULT_PROTOCOL,
    )
    check_backend(backend, seeds_per_task)
    if backend == "ray":
        config.validate()  # bad input is refused before Ray starts
        (artifact, skipped), = finetune_runs([(config, set_, out)], seeds_per_task, resume,
                                             ray_address, as_json, tensorboard, force)
    else:
        artifact, skipped = stage.finetune(config, set_, out=out, force=force, quiet=as_json,
                                           threads=threads, resume=resume,
                                           tensorboard=tensorboard)
    report(artifact, as_json, skipped)


@app.command()
@user_errors
@verifies("set_")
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
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Can this set carry value for this task? Coverage, value alignment, offline Algorithm 2."""
    from esc_cli.analysis import diagnose as stage

    config = stage.DiagnoseConfig(task=task, episodes=episodes, replay_episodes=replay_episodes,
                                  seed=seed, room_size=room_size, boxes=boxes,
                                  max_episode_steps=max_episode_steps)
    if threads < 1:
        raise EscError(f"--threads {threads}: must be at least 1")
    artifact, skipped = stage.diagnose(config, set_, out=out, force=force, quiet=as_json,
                                       threads=threads)
    report(artifact, as_json, skipped)
    if not as_json:
        console.print(stage.read_report(artifact), markup=False, highlight=False,
                      soft_wrap=True)


@app.command("eval")
@user_errors
@verifies("runs")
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
    verify_inputs_: VerifyInputs = False,
    out: Out = None,
    force: Force = False,
    as_json: Json = False,
) -> None:
    """Compare runs of one task: curves with bootstrap bands and a summary table."""
    from esc_cli.analysis import report as stage

    config = stage.EvalConfig(
        threshold=threshold, bootstrap_samples=bootstrap_samples, seed=seed,
        min_seeds=min_seeds, eval_epsilon=eval_epsilon,
    )
    artifact, skipped = stage.evaluate(config, list(runs or []), out=out, force=force)
    report(artifact, as_json, skipped)
    if not as_json:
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
