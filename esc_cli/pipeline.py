"""`esc pipeline`: collect -> train-vae -> train-sf -> build-set -> finetune (5 methods) -> eval.

Each stage writes its own artifact under the pipeline's directory and is skipped when the
artifact with the same id is already there, so a rerun after an interrupt goes on where it
stopped (the training stages also resume from their checkpoints). The five finetune runs go
through :mod:`esc_cli.scheduler`, the scheduler ``esc study`` uses. The sizes of every scale
live in :data:`SCALES`, each with the reason it is that size.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from esc_cli.artifacts import Artifact, EscError
from esc_cli.collect import CollectConfig, collect
from esc_cli.console import console
from esc_cli.embodied_set import BuildSetConfig, build_set
from esc_cli.finetune import METHODS, FinetuneConfig
from esc_cli.raybackend import check_backend, import_ray
from esc_cli.report import EvalConfig, evaluate, read_summary, summary_markdown
from esc_cli.scheduler import Job, run_local, run_ray
from esc_cli.sf import SFConfig, train_sf
from esc_cli.vae import VAEConfig, train_vae


@dataclass(frozen=True)
class Scale:
    collect: CollectConfig
    vae: VAEConfig
    sf: SFConfig
    build_set: BuildSetConfig
    seeds: int
    steps: int
    eval_every: int
    eval_episodes: int
    task_options: dict = field(default_factory=dict)  # room size, boxes, episode length
    hyper: dict = field(default_factory=dict)  # the same overrides for every method


SCALES: dict[str, Scale] = {
    # smoke: every stage on tiny real data, to prove the chain works end to end (the test
    # suite runs it). 3 domains x 700 samples, a few hundred training steps, K = 16,
    # 2 seeds x 2,000 steps: the numbers mean nothing, the plumbing is what is tested.
    "smoke": Scale(
        collect=CollectConfig(domains=3, samples_per_domain=700, episode_length=50),
        vae=VAEConfig(steps=150, batch_size=128, eval_per_domain=50),
        sf=SFConfig(steps=150, batch_size=128, eval_per_domain=50),
        build_set=BuildSetConfig(k=16),
        seeds=2,
        steps=2_000,
        eval_every=1_000,
        eval_episodes=5,
        task_options={"room_size": 6, "boxes": 1, "max_episode_steps": 50},
    ),
    # small: about 15-20 minutes on 2 cores. All 15 layouts x 2 placements (30 domains) x
    # 10,000 samples keeps pre-training to a few minutes yet covers every layout; K = 1,000
    # prototypes for 300k samples (~100k distinct (x, a) pairs). Downstream: put-near in a
    # 6x6 room with 1 box, the smallest room DESIGN.md measured DQN learning in (50 % greedy
    # success after 70k-150k steps). What fits the rest of the budget is 5 methods x 4 seeds
    # x 80k steps with an update every 4th step (all methods alike: it halves the update
    # cost), two methods at a time: enough to see learning start, not to reach the paper's
    # asymptote, and 4 seeds give wide bootstrap bands. The README says what that shows.
    "small": Scale(
        collect=CollectConfig(domains=30, samples_per_domain=10_000, episode_length=100),
        vae=VAEConfig(steps=3_000),
        sf=SFConfig(steps=3_000),
        build_set=BuildSetConfig(k=1_000),
        seeds=4,
        steps=80_000,
        eval_every=10_000,
        eval_episodes=20,
        task_options={"room_size": 6, "boxes": 1, "max_episode_steps": 100},
        hyper={"train_frequency": 4},
    ),
    # paper: Sec. 4-5 of the paper: 150 domains x 1M samples, K = 10,000, 100 seeds,
    # success every 10k steps. The paper gives no step budget for put-near; 300k steps is
    # twice what DESIGN.md measured DQN needs on 6x6. The README states the time and disk.
    "paper": Scale(
        collect=CollectConfig(domains=150, samples_per_domain=1_000_000, episode_length=100),
        vae=VAEConfig(steps=100_000),
        sf=SFConfig(steps=100_000),
        build_set=BuildSetConfig(k=10_000),
        seeds=100,
        steps=300_000,
        eval_every=10_000,
        eval_episodes=50,
        task_options={"room_size": 6, "boxes": 1, "max_episode_steps": 100},
    ),
}


def _stage(name: str, run) -> Artifact:
    """Run one stage with a header line and a closing line saying what happened."""
    console.rule(f"[bold]{name}")
    start = time.perf_counter()
    artifact, skipped = run()
    took = time.perf_counter() - start
    what = "reused" if skipped else f"done in {took:.1f} s"
    console.print(f"[green]{name}[/green] {what}: {artifact.path} ({artifact.id[:12]})")
    return artifact


def pipeline(scale: str, task: str = "put-near", out: Path | None = None, workers: int = 1,
             device: str = "cpu", quiet: bool = False, tensorboard: bool = True,
             backend: str = "local", ray_address: str | None = None) -> Artifact:
    """Run the whole chain at ``scale``; returns the report artifact.

    ``workers``: collect's processes, and how many finetune methods train at once;
    ``tensorboard``: the training stages write TensorBoard event files;
    ``backend="ray"``: collect's domains and the five methods' seed groups are Ray tasks,
    all five methods' groups submitted together (the training stages run on the driver).
    """
    if scale not in SCALES:
        raise EscError(f"--scale {scale}: unknown; choose one of {', '.join(SCALES)}")
    check_backend(backend)
    if backend == "ray":
        import_ray()
    s = SCALES[scale]
    root = Path(out) if out is not None else Path("artifacts") / f"pipeline-{scale}"
    task_options = s.task_options if task in ("goal", "pickup-grey-box", "put-near") else {}
    if task != "put-near":
        task_options = {k: v for k, v in task_options.items() if k != "boxes"}

    dataset = _stage("collect", lambda: collect(s.collect, workers=workers, out=root / "dataset",
                                                quiet=quiet, backend=backend,
                                                ray_address=ray_address))
    vae = _stage("train-vae", lambda: train_vae(s.vae, dataset.path, out=root / "vae",
                                                device=device, resume=True, quiet=quiet,
                                                threads=1, tensorboard=tensorboard))
    sf = _stage("train-sf", lambda: train_sf(s.sf, dataset.path, vae.path, out=root / "sf",
                                             device=device, resume=True, quiet=quiet,
                                             threads=1, tensorboard=tensorboard))
    embodied_set = _stage("build-set", lambda: build_set(
        s.build_set, dataset.path, sf.path, out=root / "set", device=device, quiet=quiet))
    configs = [
        FinetuneConfig(task=task, method=method, seeds=s.seeds, steps=s.steps,
                       eval_every=s.eval_every, eval_episodes=s.eval_episodes,
                       hyper=s.hyper, **task_options)
        for method in METHODS
    ]
    # the five methods through esc study's scheduler: `workers` processes, or Ray
    jobs = [Job(c.method, c, embodied_set.path, root / "runs" / c.method) for c in configs]
    if backend == "ray":
        results = run_ray(jobs, ray_address, quiet=quiet, tensorboard=tensorboard)
    else:
        results = run_local(jobs, workers, quiet, tensorboard)
    runs = [artifact for artifact, _ in results]
    report = _stage("eval", lambda: evaluate(EvalConfig(), [r.path for r in runs],
                                             out=root / "report"))
    summary = read_summary(report)
    console.rule("[bold]result")
    console.print(summary_markdown(summary), markup=False, highlight=False, soft_wrap=True)
    return report
