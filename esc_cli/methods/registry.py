"""The methods by name: the CLI, studies, labels and eval read them here. Adding a method is
one file in this folder and one line below."""

from __future__ import annotations

from esc_cli.base.artifacts import EscError
from esc_cli.methods import core
from esc_cli.methods.core import Method
from esc_cli.methods.dqn import DQN
from esc_cli.methods.dqn_embodied import DQNEmbodied
from esc_cli.methods.dqn_fb import DQNFB
from esc_cli.methods.dqn_no_text import DQNNoText
from esc_cli.methods.dqn_vae import DQNVAE
from esc_cli.methods.er import ER
from esc_cli.methods.random_policy import Random

# in the order tables show them: the paper's method, then its baselines, then the floor
METHODS: dict[str, type[Method]] = {m.name: m for m in (
    DQNEmbodied,
    DQN,
    ER,
    DQNVAE,
    DQNNoText,
    DQNFB,
    Random,
)}
PAPER_METHODS = tuple(name for name, m in METHODS.items() if m.in_paper)  # the paper's five
PAPER_METHOD = DQNEmbodied.name  # the method the report's sentences compare with each baseline
BASELINE = DQN.name  # a task is "on the floor" when this method is not ahead of random
RANDOM = Random.name  # the uniform policy: each method is judged against it (vs_random)
# the --hp fields of our variants, labelled "ours" wherever a run sets them
VARIANT_FIELDS = ("q_target_mix_steps", "v_role", "v_target", "bonus", "bonus_steps",
                  "bonus_over", "bonus_scope")


def get_method(name: str) -> type[Method]:
    if name not in METHODS:
        raise EscError(f"--method {name}: unknown; known methods: {', '.join(METHODS)}")
    return METHODS[name]


def make_hyper(method: str, overrides: dict | None = None):
    """The method's hyperparameters with ``overrides`` (name -> value or string) applied."""
    return core.make_hyper(get_method(method).Hyper, method, overrides)


def needs_set(name: str) -> bool:
    """Whether method ``name`` needs pre-trained pieces (found through --set); False for a
    name that is not a method (the caller refuses it with :func:`get_method`)."""
    return name in METHODS and bool(set(METHODS[name].needs) - {"fb"})  # fb: from --fb
