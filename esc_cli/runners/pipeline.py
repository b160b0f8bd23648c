"""`esc pipeline`: pre-training (collect -> train-vae -> train-sf -> build-set), then the
scale's study on the set just built, then eval.

Each stage writes its own artifact under the pipeline's directory and is skipped when the
artifact with the same id is already there, so a rerun after an interrupt goes on where it
stopped (the training stages also resume from their checkpoints). The sizes of the
pre-training stages live in :data:`SCALES`, each with the reason it is that size.

The downstream part is a study file (:mod:`esc_cli.runners.studyfile`) that each scale names:
``studies/pipeline-<scale>.toml`` holds the task and its options, the five methods as arms,
seeds, steps, evaluation and the ``hp`` every method shares. The pipeline runs it with
three things of its own in place of the file's: the set it has just built (the file's
``set`` is for running the same study by hand, ``esc study run studies/pipeline-small.toml``,
on a shipped set), its directory as the study's (the runs train, weights and all, in
``<out>/runs/<method>/``, as the file's ``runs = "runs/{arm}"`` lays them out) and
``--task`` (the study's one task swapped for another, with the options that apply to it).
The runs go through :mod:`esc_cli.runners.scheduler`, the scheduler ``esc study`` uses, and have
the ids ``esc finetune`` gives the same options.

The study files live in the checkout's ``studies/``, beside every other study, and are
found relative to this package, so ``esc pipeline`` works from any directory of an
editable install (``pip install -e .``, as the README installs it; the sets the files name
are in the checkout's ``pretrained/`` too).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from esc_cli.analysis.report import EvalConfig, evaluate, read_summary
from esc_cli.analysis.reportmd import summary_markdown
from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.console import console
from esc_cli.base.raysession import check_backend, import_ray
from esc_cli.envs import BUILTIN_TASKS, resolve_task
from esc_cli.pretrain.collect import CollectConfig, collect
from esc_cli.pretrain.embodied_set import BuildSetConfig, build_set
from esc_cli.pretrain.sf import SFConfig, train_sf
from esc_cli.pretrain.vae import VAEConfig, train_vae
from esc_cli.runners.scheduler import Job, run_local, run_ray
from esc_cli.runners.studyfile import TASK_OPTIONS, check_study, load_study, read_study

STUDIES = Path(__file__).resolve().parents[2] / "studies"  # the checkout's studies/


@dataclass(frozen=True)
class Scale:
    collect: CollectConfig
    vae: VAEConfig
    sf: SFConfig
    build_set: BuildSetConfig
    study: str  # the downstream part: studies/<study>.toml

    @property
    def study_file(self) -> Path:
        return STUDIES / f"{self.study}.toml"


SCALES: dict[str, Scale] = {
    # smoke: every stage on tiny real data, to prove the chain works end to end (the test
    # suite runs it). 3 domains x 700 samples, a few hundred training steps, K = 16; its
    # study: 2 seeds x 2,000 steps. The numbers mean nothing, the plumbing is what is tested.
    "smoke": Scale(
        collect=CollectConfig(domains=3, samples_per_domain=700, episode_length=50),
        vae=VAEConfig(steps=150, batch_size=128, eval_per_domain=50),
        sf=SFConfig(steps=150, batch_size=128, eval_per_domain=50),
        build_set=BuildSetConfig(k=16),
        study="pipeline-smoke",
    ),
    # small: about 15-20 minutes on 2 cores. All 15 layouts x 2 placements (30 domains) x
    # 10,000 samples keeps pre-training to a few minutes yet covers every layout; K = 1,000
    # prototypes for 300k samples (~100k distinct (x, a) pairs). Its study (put-near 6x6,
    # 5 methods x 4 seeds x 80k steps, an update every 4th step) says why it is that size.
    "small": Scale(
        collect=CollectConfig(domains=30, samples_per_domain=10_000, episode_length=100),
        vae=VAEConfig(steps=3_000),
        sf=SFConfig(steps=3_000),
        build_set=BuildSetConfig(k=1_000),
        study="pipeline-small",
    ),
    # paper: Sec. 4-5 of the paper: 150 domains x 1M samples, K = 10,000; its study: 100
    # seeds x 300k steps, success every 10k steps. docs/pipeline.md states the time and disk.
    "paper": Scale(
        collect=CollectConfig(domains=150, samples_per_domain=1_000_000, episode_length=100),
        vae=VAEConfig(steps=100_000),
        sf=SFConfig(steps=100_000),
        build_set=BuildSetConfig(k=10_000),
        study="pipeline-paper",
    ),
}


def study_tasks(file: Path, task: str | None) -> dict | None:
    """The ``[tasks]`` table ``--task`` runs the scale's study on: None for the study's own
    task; else its one task's options that apply to ``task`` (room size and episode length
    for a built-in task, boxes for put-near only, none for a registered id) under the new
    name, as the pipeline did before its downstream part was a study."""
    tasks = read_study(file).get("tasks")
    if task is None or not isinstance(tasks, dict) or task in tasks:
        return None
    resolve_task(task)  # an unknown --task is one line naming it
    if len(tasks) != 1:
        raise EscError(f"--task {task}: {file} has {len(tasks)} tasks; --task replaces the "
                       "one task of a study of one task")
    (table,) = tasks.values()
    if task not in BUILTIN_TASKS:
        drop = set(TASK_OPTIONS)
    else:
        drop = {"id"} | ({"boxes"} if task != "put-near" else set())
    return {task: {k: v for k, v in table.items() if k not in drop}}


def _stage(name: str, run) -> Artifact:
    """Run one stage with a header line and a closing line saying what happened."""
    console.rule(f"[bold]{name}")
    start = time.perf_counter()
    artifact, skipped = run()
    took = time.perf_counter() - start
    what = "reused" if skipped else f"done in {took:.1f} s"
    console.print(f"[green]{name}[/green] {what}: {artifact.path} ({artifact.id[:12]})")
    return artifact


def pipeline(scale: str, task: str | None = None, out: Path | None = None, workers: int = 1,
             device: str = "cpu", quiet: bool = False, tensorboard: bool = True,
             backend: str = "local", ray_address: str | None = None) -> Artifact:
    """Run the whole chain at ``scale``; returns the report artifact.

    ``task``: the study's task (default), or another in its place;
    ``workers``: collect's processes, and how many finetune runs train at once;
    ``tensorboard``: the training stages write TensorBoard event files;
    ``backend="ray"``: collect's domains and the study's seed groups are Ray tasks, every
    run's groups submitted together (the training stages run on the driver).
    """
    if scale not in SCALES:
        raise EscError(f"--scale {scale}: unknown; choose one of {', '.join(SCALES)}")
    check_backend(backend)
    if backend == "ray":
        import_ray()
    s = SCALES[scale]
    root = Path(out) if out is not None else Path("artifacts") / f"pipeline-{scale}"
    file = s.study_file
    if not file.is_file():
        raise EscError(f"{file}: no such study file; esc pipeline --scale {scale} runs it, "
                       "from a checkout installed with pip install -e .")
    tasks = study_tasks(file, task)
    check_study(file, dir=root, tasks=tasks)  # bad input stops here, before pre-training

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
    # the study on this set, its runs trained in place (<out>/runs/<arm>), through esc
    # study's scheduler: `workers` processes, or Ray
    study = load_study(file, set_path=embodied_set.path, dir=root, tasks=tasks)
    console.print(f"study {study.name} ({file}): {len(study.cells)} runs", highlight=False)
    jobs = [Job(cell.arm, cell.config, cell.set_path, cell.kept) for cell in study.cells]
    if backend == "ray":
        results = run_ray(jobs, ray_address, quiet=quiet, tensorboard=tensorboard)
    else:
        results = run_local(jobs, workers, quiet, tensorboard)
    runs = [artifact for artifact, _ in results]
    for cell, run in zip(study.cells, runs, strict=True):
        if run.id != cell.id:
            raise EscError(f"{cell.key}: finetune made run {run.id[:12]}, the study file "
                           f"{cell.id[:12]}; report this as a bug in esc pipeline")
    report = _stage("eval", lambda: evaluate(EvalConfig(), [r.path for r in runs],
                                             out=root / "report"))
    summary = read_summary(report)
    console.rule("[bold]result")
    console.print(summary_markdown(summary), markup=False, highlight=False, soft_wrap=True)
    return report
