"""finetune's hyperparameters: one dataclass per method (``--hp NAME=VALUE`` overrides).

The defaults are DESIGN.md's measured DQN setup; ``dqn-embodied`` adds V_proj's network and
two ablations of ours (``v_input``, ``q_target_mix``) whose defaults are Algorithm 2 exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from esc_cli.base.artifacts import EscError
from esc_cli.base.configfields import added, recorded

LOSSES = ("mse", "huber")
OBS_ENCODINGS = ("raw", "scaled", "onehot")
V_ROLES = ("bootstrap", "shaping", "none")
V_TARGETS = ("bootstrap", "return")  # what V_proj regresses onto (return: v_role=shaping only)
BONUS_OVER = ("prototype", "random", "view")  # prototype and random need --set
BONUS_SCOPES = ("run", "episode")
# the variants of ours (issue 23): their fields, labelled "ours" wherever they are set
VARIANT_FIELDS = ("q_target_mix_steps", "v_role", "v_target", "bonus", "bonus_steps",
                  "bonus_over", "bonus_scope")


# -- hyperparameters: one dataclass per method ----------------------------------------------
@dataclass(frozen=True)
class DQNHyper:
    """``dqn``: DQN on [x, z] (DESIGN.md's measured setup: MLP 2x256, Adam 2.5e-4, ...)."""

    hidden: tuple[int, ...] = (256, 256)
    learning_rate: float = 2.5e-4
    gamma: float = 0.99
    buffer_size: int = 100_000
    batch_size: int = 64
    train_frequency: int = 2  # one update every 2 env steps
    target_network_frequency: int = 1000  # env steps between hard target copies
    start_e: float = 1.0
    end_e: float = 0.05
    exploration_fraction: float = 0.4  # of --steps (60k of 150k), epsilon decays linearly
    learning_starts: int = 1000
    # the field's DQN options (the protocol issue); each default is the paper protocol's
    n_step: int = added(1)  # uncorrected n-step returns, cut exactly at an episode's end
    double: bool = added(False)  # Double DQN: a* from the online net, its value from the target
    loss: str = added("mse")  # mse, or huber (smooth L1 with delta 1, as SB3 and Dopamine)
    max_grad_norm: float = added(0.0)  # per seed; 0 = no clipping
    obs_encoding: str = added("raw")  # raw: the 147 cell values; scaled: each / its max;
    # onehot: MiniGrid's one-hot
    # a variant of ours, for every method: a count bonus kappa_t / sqrt(1 + N(key)) added to
    # the training reward (evaluation never sees it); 0 = off
    bonus: float = added(0.0)  # kappa
    bonus_steps: int = added(0)  # kappa falls linearly to 0 by this env step (0: constant)
    bonus_over: str = added("prototype")  # what N counts: prototype, random or view
    bonus_scope: str = added("run")  # N over the whole run, or restarted every episode


@dataclass(frozen=True)
class DQNNoTextHyper(DQNHyper):
    """``dqn-no-text``: the same DQN on x alone."""


@dataclass(frozen=True)
class ERHyper(DQNHyper):
    """``er``: DQN sampling uniformly from its own transitions plus the whole dataset."""


@dataclass(frozen=True)
class DQNVAEHyper(DQNHyper):
    """``dqn-vae``: DQN on [phi_VAE(x), z], the VAE frozen."""


@dataclass(frozen=True)
class EmbodiedHyper(DQNHyper):
    """``dqn-embodied``: Q(x, z) plus V_proj(e) on the nearest prototype e = Pi(x, a)."""

    v_hidden: tuple[int, ...] = (256, 256)
    v_learning_rate: float = 2.5e-4
    # ablations (ours, not the paper's); the defaults are Algorithm 2 exactly
    v_input: str = "prototype"  # V_proj's input: Pi(x, a) (prototype) or psi(x, a) itself
    q_target_mix: float = 1.0  # beta: Q bootstraps beta * V_proj + (1 - beta) * max Q
    # variants of ours (the defaults are Algorithm 2 exactly)
    q_target_mix_steps: int = added(0)  # beta falls linearly to 0 by this step (0: constant)
    v_role: str = added("bootstrap")  # where V_proj enters Q's target: bootstrap, shaping, none
    # what V_proj regresses onto: bootstrap (its target from the target nets), or return (the
    # observed discounted return-to-go of the pair's own training episode; v_role=shaping only)
    v_target: str = added("bootstrap")


@dataclass(frozen=True)
class RandomHyper:
    """``random``: the uniform policy over the 6 actions; no network, no hyperparameters."""


V_INPUTS = ("prototype", "psi")
HYPER = {"dqn-embodied": EmbodiedHyper, "dqn": DQNHyper, "er": ERHyper,
         "dqn-vae": DQNVAEHyper, "dqn-no-text": DQNNoTextHyper, "random": RandomHyper}


def make_hyper(method: str, overrides: dict | None = None):
    """The method's hyperparameters with ``overrides`` (name -> value or string) applied."""
    cls = HYPER[method]
    hyper = cls()
    for name, value in (overrides or {}).items():
        known = {f.name: f for f in fields(cls)}
        if name not in known:
            raise EscError(f"--hp {name}: not a hyperparameter of {method}; "
                           f"known: {', '.join(known) or 'none'}")
        default = getattr(hyper, name)
        try:
            if isinstance(default, bool):
                parsed = parse_bool(value)
            elif isinstance(default, tuple):
                parsed = tuple(int(v) for v in str(value).split(",") if v.strip()) if (
                    isinstance(value, str)) else tuple(value)
            else:
                parsed = type(default)(value)
        except ValueError:
            raise EscError(f"--hp {name}={value}: expected a {type(default).__name__}") from None
        hyper = replace(hyper, **{name: parsed})
    if isinstance(hyper, DQNHyper):
        _check_hyper(hyper)
    return hyper


def parse_bool(value) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(value)


def hyper_config(hyper: DQNHyper) -> dict:
    """The hyperparameters as the run's config records them: every field, except the fields
    added later (:func:`esc_cli.base.configfields.added`) that hold their default."""
    return recorded(hyper)


def _check_hyper(h: DQNHyper) -> None:
    for name in ("buffer_size", "batch_size", "train_frequency", "target_network_frequency"):
        if getattr(h, name) < 1:
            raise EscError(f"--hp {name}={getattr(h, name)}: must be at least 1")
    if h.buffer_size < h.batch_size:
        raise EscError(f"--hp buffer_size={h.buffer_size}: must hold at least one batch "
                       f"(batch_size={h.batch_size})")
    if not h.hidden or (isinstance(h, EmbodiedHyper) and not h.v_hidden):
        raise EscError("--hp hidden: give at least one layer width, e.g. hidden=128,128")
    if h.learning_starts < 0 or not 0 <= h.gamma <= 1 or h.learning_rate <= 0:
        raise EscError("--hp: learning_starts >= 0, 0 <= gamma <= 1 and learning_rate > 0")
    if not 0 < h.exploration_fraction <= 1:
        raise EscError(f"--hp exploration_fraction={h.exploration_fraction}: must be in (0, 1]")
    if any(w < 1 for w in h.hidden + getattr(h, "v_hidden", ())):
        raise EscError("--hp hidden sizes must be at least 1")
    if h.n_step < 1:
        raise EscError(f"--hp n_step={h.n_step}: must be at least 1 (1 is the one-step target)")
    if h.loss not in LOSSES:
        raise EscError(f"--hp loss={h.loss}: must be one of {', '.join(LOSSES)}")
    if not (math.isfinite(h.max_grad_norm) and h.max_grad_norm >= 0):
        raise EscError(f"--hp max_grad_norm={h.max_grad_norm}: must be 0 (off) or more")
    if h.obs_encoding not in OBS_ENCODINGS:
        raise EscError(f"--hp obs_encoding={h.obs_encoding}: must be one of "
                       f"{', '.join(OBS_ENCODINGS)}")
    for name in ("bonus", "bonus_steps"):
        value = getattr(h, name)
        if not (math.isfinite(value) and value >= 0):
            raise EscError(f"--hp {name}={value}: must be 0 (off) or more")
    if h.bonus_over not in BONUS_OVER:
        raise EscError(f"--hp bonus_over={h.bonus_over}: must be one of {', '.join(BONUS_OVER)}")
    if h.bonus_scope not in BONUS_SCOPES:
        raise EscError(f"--hp bonus_scope={h.bonus_scope}: must be one of "
                       f"{', '.join(BONUS_SCOPES)}")
    if isinstance(h, EmbodiedHyper):
        if h.q_target_mix_steps < 0:
            raise EscError(f"--hp q_target_mix_steps={h.q_target_mix_steps}: must be 0 "
                           "(constant beta) or more")
        if h.v_role not in V_ROLES:
            raise EscError(f"--hp v_role={h.v_role}: must be one of {', '.join(V_ROLES)}")
        if h.v_role == "shaping" and (h.q_target_mix != 1.0 or h.q_target_mix_steps):
            raise EscError("--hp v_role=shaping: Q's target is DQN's plus the shaping term, "
                           "so q_target_mix and q_target_mix_steps do not apply")
        if h.v_target not in V_TARGETS:
            raise EscError(f"--hp v_target={h.v_target}: must be one of {', '.join(V_TARGETS)}")
        if h.v_target == "return" and h.v_role != "shaping":
            raise EscError("--hp v_target=return: only the shaping potential learns from "
                           "returns; add --hp v_role=shaping")
        if h.v_input not in V_INPUTS:
            raise EscError(f"--hp v_input={h.v_input}: must be one of {', '.join(V_INPUTS)}")
        if not 0.0 <= h.q_target_mix <= 1.0:
            raise EscError(f"--hp q_target_mix={h.q_target_mix}: must be in [0, 1] (1 is "
                           "Algorithm 2, 0 is DQN's target)")


def needs_counts_set(h) -> bool:
    """The bonus counts over the set's prototypes (or as many random groups): it needs --set."""
    return getattr(h, "bonus", 0.0) > 0 and h.bonus_over in ("prototype", "random")


def annealed(start: float, steps: int, t: int) -> float:
    """``start`` falling linearly to 0 by env step ``steps`` (0 ``steps``: constant)."""
    if steps == 0:
        return start
    return start * max(0.0, 1.0 - t / steps)


def linear_schedule(start_e: float, end_e: float, duration: int, t: int) -> float:
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def epsilon(hyper: DQNHyper, steps: int, t: int) -> float:
    """The exploration rate at global step ``t`` of a run of ``steps``."""
    return linear_schedule(hyper.start_e, hyper.end_e,
                           max(1, int(hyper.exploration_fraction * steps)), t)
