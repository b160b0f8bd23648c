"""finetune's run config: the methods, :class:`FinetuneConfig`, and the config a run
records in its manifest (hashed into its id), with the evaluation epsilons' curve files."""

from __future__ import annotations

import math
from dataclasses import dataclass

from esc_cli.base.artifacts import EscError
from esc_cli.base.options import option
from esc_cli.envs import TaskSpec
from esc_cli.methods.core import hyper_config
from esc_cli.methods.registry import METHODS, get_method
from esc_cli.rl.qnets import PRECISIONS
from esc_cli.rl.text import TEXT_DIM

CURVE_COLUMNS = ("seed", "step", "success_rate", "mean_return")


@dataclass(frozen=True)
class FinetuneConfig:
    """finetune's options: each field is a flag of ``esc finetune``; in a study file the
    task's fields are a task's keys, ``method`` an arm's, and the others its run options."""

    task: str = option(help="goal, pickup-grey-box, put-near, or a registered MiniGrid/BabyAI "
                            "id.")
    method: str = option(help=f"{', '.join(METHODS)} (esc_cli/methods/, docs/methods/).")
    seeds: int = option(1, "Independent runs, trained side by side.")
    steps: int = option(150_000, "Env steps per seed.")
    eval_every: int = option(10_000, "Env steps between greedy evaluations.")
    eval_episodes: int = option(50, "Episodes per evaluation and seed.")
    seed: int = option(0, "First seed: runs use seed ... seed+seeds-1.")
    room_size: int | None = option(None, "Grid size with walls, for goal / pickup-grey-box / "
                                         "put-near (default 8/6/6).")
    boxes: int | None = option(None, "put-near: coloured boxes (default 1).")
    max_episode_steps: int | None = option(None, "Built-in tasks: steps per episode (default "
                                                 "100).")
    # dqn-fb's pre-trained F and B; recorded as the run's input (its id), not as a path
    fb: str | None = option(None, "An fb artifact (esc train-fb): the F and B dqn-fb reuses.",
                            show_default=False)
    # E3B's pre-trained inverse-dynamics encoder (bonus_over=e3b-idm); an input, as fb
    idm: str | None = option(None, "An idm artifact (esc train-idm): the encoder "
                                   "bonus_over=e3b-idm reads.", show_default=False)
    # overrides of the method's defaults, given as --hp NAME=VALUE
    hyper: dict = option(
        help="Override a hyperparameter, NAME=VALUE (repeatable; see docs/methods/).",
        default_factory=dict, flag="--hp", cli_type=list[str] | None, cli_default=None)
    # the networks' matmuls (esc_cli.rl.qnets)
    precision: str = option(
        "fp32", "The networks' matmuls: fp32, or bf16 (weights, Adam and loss stay float32).")
    # the evaluation policy's epsilon: 0 is a greedy evaluation; a tuple scores several
    # policies in the same rounds, the first into curves.csv, each other into
    # curves-eps<e>.csv (curves_file); given as text, none: the protocol's
    eval_epsilon: float | tuple[float, ...] = option(
        0.0, "The evaluation policy's epsilon (0: greedy); several, comma-separated (0,0.05), "
             "score each policy in the same rounds. Default: the protocol's.",
        cli_type=str | None, cli_default=None, show_default=False)
    # the --protocol name the options were expanded from: recorded in the manifest's
    # runtime, not in the config (the id follows the values, not the name)
    protocol: str | None = option(
        None, "A named protocol (paper, field, tuned: docs/protocol/) for the evaluation "
              "epsilon and the DQN options; --hp and --eval-epsilon given explicitly win. "
              "Default: field.",
        show_default=False)

    @property
    def eval_epsilons(self) -> tuple[float, ...]:
        eps = self.eval_epsilon
        return tuple(float(e) for e in eps) if isinstance(eps, tuple | list) else (float(eps),)

    def validate(self) -> None:
        get_method(self.method)  # one line naming the known methods if it is not one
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


def run_config(config: FinetuneConfig, spec: TaskSpec, hyper, inputs: dict | None = None
               ) -> dict:
    """The manifest config: every option, defaults resolved (hashed into the run's id), and
    what the method records of its ``inputs`` (:meth:`Method.input_record`).

    A method that does not learn (``random``) records no evaluation epsilon: the uniform
    policy is the same at any."""
    method = get_method(config.method)
    if not method.learns:
        return {"method": config.method, "task": config.task, "task_params": spec.params(),
                "seeds": config.seeds, "seed": config.seed, "steps": config.steps,
                "eval_every": config.eval_every, "eval_episodes": config.eval_episodes}
    return {
        "method": config.method,
        "task": config.task,
        "task_params": spec.params(),
        "text_dim": TEXT_DIM if method.text else 0,
        "seeds": config.seeds,
        "seed": config.seed,
        "steps": config.steps,
        "eval_every": config.eval_every,
        "eval_episodes": config.eval_episodes,
        "precision": config.precision,
        "hyper": hyper_config(hyper),
        # absent means 0 (greedy), so the runs made before the option keep their ids
        **eval_epsilon_config(config.eval_epsilons),
        **method.input_record(inputs or {}),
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
