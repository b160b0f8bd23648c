"""Named protocols (``--protocol NAME``): how a comparison is scored and how DQN learns.

A protocol is the evaluation epsilon(s) and the field's DQN options (n-step returns, Double
DQN, loss and gradient clipping, observation encoding, learning starts), applied to every
method alike. ``--protocol NAME`` expands to those values; the run records the expanded
values in its config (so its id follows the values, never the name) and the name in its
manifest's ``runtime``. An option given explicitly (``--hp``, ``--eval-epsilon``) wins over
the protocol's value. ``random`` takes only the evaluation part (it has no network).

``paper`` is the first protocol: greedy, one-step, MSE, raw views. ``field`` is the
one the protocol screen chose on dqn (docs/protocol/README.md): scored at epsilon 0.05, as
Nature DQN and CleanRL evaluate, with 3-step returns and Double DQN; the rest as ``paper``.
``tuned`` is ``field`` with the change the baseline screen chose on dqn alone, one config
for all three tasks (docs/protocol/baseline.md): an update every 4th step, not every 2nd.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from esc_cli.base.artifacts import EscError
from esc_cli.methods.registry import get_method


@dataclass(frozen=True)
class Protocol:
    name: str
    eval_epsilon: tuple[float, ...]
    hyper: dict = field(default_factory=dict)  # --hp values every learning method takes
    why: str = ""


PAPER_HYPER = {"n_step": 1, "double": False, "loss": "mse", "max_grad_norm": 0.0,
               "obs_encoding": "raw", "learning_starts": 1000}
FIELD_HYPER = {**PAPER_HYPER, "n_step": 3, "double": True}
TUNED_CHANGES = {"train_frequency": 4}  # the baseline screen's choice (rule step 4: the
# combination with target4000 is harmful on put-near; studies/baseline-screen.toml)
PROTOCOLS = {
    "paper": Protocol("paper", (0.0,), PAPER_HYPER,
                      "the first protocol: greedy evaluation, 1-step MSE on raw views"),
    "field": Protocol("field", (0.05,), FIELD_HYPER,
                      "chosen on dqn by the screen: evaluation at epsilon 0.05, 3-step returns, "
                      "Double DQN"),
    "tuned": Protocol("tuned", (0.05,), {**FIELD_HYPER, **TUNED_CHANGES},
                      "field plus the baseline screen's choice on dqn: an update every 4th "
                      "step"),
}


DEFAULT_PROTOCOL = "field"  # finetune's (and a study's) protocol when none is named:
# the one under which dqn is ahead of random on all three tasks at 16 seeds (docs/results/)


def get_protocol(name: str) -> Protocol:
    if name not in PROTOCOLS:
        raise EscError(f"--protocol {name}: unknown; known protocols: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def expand(name: str | None, method: str, eval_epsilon: tuple[float, ...] | None,
           overrides: dict) -> tuple[tuple[float, ...], dict]:
    """The evaluation epsilons and ``--hp`` overrides a run gets: the protocol's values
    (``DEFAULT_PROTOCOL``'s when none is named), under what was given explicitly."""
    protocol = get_protocol(name if name is not None else DEFAULT_PROTOCOL)
    hyper = dict(protocol.hyper) if get_method(method).learns else {}
    return (eval_epsilon if eval_epsilon is not None else protocol.eval_epsilon,
            {**hyper, **overrides})


def parse_epsilons(text: str) -> tuple[float, ...]:
    """``--eval-epsilon 0,0.05`` -> (0.0, 0.05); one clear EscError for anything else."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise EscError(f"--eval-epsilon {text}: expected a probability, or several separated "
                       "by commas (0,0.05)") from None
    return values
