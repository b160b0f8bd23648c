"""finetune's run config: the methods, :class:`FinetuneConfig`, and the config a run
records in its manifest (hashed into its id), with the evaluation epsilons' curve files."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from esc_cli.base.artifacts import EscError
from esc_cli.downstream.hyper import DQNHyper, hyper_config
from esc_cli.downstream.qnets import PRECISIONS
from esc_cli.downstream.text import TEXT_DIM
from esc_cli.envs import TaskSpec

METHODS = ("dqn-embodied", "dqn", "er", "dqn-vae", "dqn-no-text")  # the paper's five
RANDOM = "random"  # the uniform policy: the floor every report shows
KNOWN_METHODS = (*METHODS, RANDOM)
CURVE_COLUMNS = ("seed", "step", "success_rate", "mean_return")


@dataclass(frozen=True)
class FinetuneConfig:
    task: str
    method: str
    seeds: int = 1
    steps: int = 150_000
    eval_every: int = 10_000
    eval_episodes: int = 50
    seed: int = 0
    room_size: int | None = None
    boxes: int | None = None
    max_episode_steps: int | None = None
    hyper: dict = field(default_factory=dict)  # overrides of the method's defaults
    precision: str = "fp32"  # the networks' matmuls: fp32, or bf16 (esc_cli.downstream.qnets)
    # the evaluation policy's epsilon: 0 is DESIGN.md's greedy evaluation; a tuple scores
    # several policies in the same rounds, the first into curves.csv, each other into
    # curves-eps<e>.csv (curves_file)
    eval_epsilon: float | tuple[float, ...] = 0.0
    # the --protocol name the options were expanded from: recorded in the manifest's
    # runtime, not in the config (the id follows the values, not the name)
    protocol: str | None = None

    @property
    def eval_epsilons(self) -> tuple[float, ...]:
        eps = self.eval_epsilon
        return tuple(float(e) for e in eps) if isinstance(eps, tuple | list) else (float(eps),)

    def validate(self) -> None:
        if self.method not in KNOWN_METHODS:
            raise EscError(f"--method {self.method}: unknown; known methods: "
                           f"{', '.join(KNOWN_METHODS)}")
        if self.precision not in PRECISIONS:
            raise EscError(f"--precision {self.precision}: unknown; choose one of "
                           f"{', '.join(PRECISIONS)}")
        for name in ("seeds", "steps", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: "
                               "must be at least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")
        for eps in self.eval_epsilons:
            if not (math.isfinite(eps) and 0.0 <= eps <= 1.0):
                raise EscError(f"--eval-epsilon {eps:g}: must be a probability in 0..1 "
                               "(0: greedy)")
        if len(set(self.eval_epsilons)) != len(self.eval_epsilons):
            raise EscError(f"--eval-epsilon {','.join(f'{e:g}' for e in self.eval_epsilons)}"
                           ": each epsilon once")


def curves_file(eps: float, primary: float) -> str:
    """The file of the curve scored at ``eps`` in a run whose first epsilon is ``primary``."""
    return "curves.csv" if eps == primary else f"curves-eps{eps:g}.csv"


def run_config(config: FinetuneConfig, spec: TaskSpec, hyper: DQNHyper) -> dict:
    """The manifest config: every option, defaults resolved (hashed into the run's id).

    ``random`` records no evaluation epsilon: the uniform policy is the same at any."""
    if config.method == RANDOM:
        return {"method": RANDOM, "task": config.task, "task_params": spec.params(),
                "seeds": config.seeds, "seed": config.seed, "steps": config.steps,
                "eval_every": config.eval_every, "eval_episodes": config.eval_episodes}
    return {
        "method": config.method,
        "task": config.task,
        "task_params": spec.params(),
        "text_dim": 0 if config.method == "dqn-no-text" else TEXT_DIM,
        "seeds": config.seeds,
        "seed": config.seed,
        "steps": config.steps,
        "eval_every": config.eval_every,
        "eval_episodes": config.eval_episodes,
        "precision": config.precision,
        "hyper": hyper_config(hyper),
        # absent means 0 (greedy), so the runs made before the option keep their ids
        **eval_epsilon_config(config.eval_epsilons),
    }


def eval_epsilon_config(epsilons: tuple[float, ...]) -> dict:
    """The run config's ``eval_epsilon``: absent for greedy alone, so the runs made before
    the option keep their ids; one number for one epsilon; a list for several."""
    if epsilons == (0.0,):
        return {}
    return {"eval_epsilon": epsilons[0] if len(epsilons) == 1 else list(epsilons)}


def run_epsilons(config: dict) -> tuple[float, ...]:
    """The evaluation epsilons a run config records, the curves.csv one first."""
    eps = config.get("eval_epsilon", 0.0)
    return tuple(float(e) for e in eps) if isinstance(eps, list) else (float(eps),)
