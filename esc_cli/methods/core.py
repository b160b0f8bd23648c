"""What every downstream method shares: the :class:`Method` the loop drives, what it is
built from (:class:`Setup`), and ``--hp NAME=VALUE`` parsing into its dataclass.

A method is one class in one file of this folder, listed in :mod:`esc_cli.methods.registry`.
Its class attributes say what it is (``name``, ``Hyper``, the pre-trained pieces it ``needs``,
whether Q sees the text, what it cites); an instance holds N seeds' networks and knows how a
sampled batch becomes targets and one update (see :mod:`esc_cli.methods.dqn`).
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import TYPE_CHECKING, ClassVar, NamedTuple

from esc_cli.base.artifacts import EscError
from esc_cli.base.configfields import recorded

if TYPE_CHECKING:
    from esc_cli.rl.tables import ViewTable
    from esc_cli.rl.text import TextTable

# the pre-trained pieces a method can need, each opened through --set's lineage but
# FLAG_PIECES; "sf" also loads the set's prototypes (the projection Pi)
PIECES = ("set", "sf", "vae", "dataset", "fb", "idm")
FLAG_PIECES = ("fb", "idm")  # given by their own flags (--fb, --idm), not --set's lineage


class Setup(NamedTuple):
    """What a method's networks are built from, for one side-by-side run."""

    seeds: list[int]
    views: ViewTable
    texts: TextTable | None  # None: Q does not see the text
    pretrained: object  # esc_cli.downstream.pretrained.Pretrained
    precision: str = "fp32"
    mission: str = ""  # the task's mission, for data that has no text of its own


class Method:
    """A downstream method. Subclasses set the class attributes and, if they learn, build
    their networks in ``__init__(hyper, setup)``."""

    name: ClassVar[str]
    Hyper: ClassVar[type]  # its hyperparameter dataclass (--hp fields, checks beside them)
    needs: ClassVar[tuple[str, ...]] = ()  # the run's recorded inputs, from PIECES
    text: ClassVar[bool] = True  # Q's input holds the text embedding z
    learns: ClassVar[bool] = True  # False: no network, no training (random)
    # env steps per second of one run in one process (all its seeds side by side), measured
    # on the 2-core machine of the 16-seed paper-protocol runs: a study's time estimate for a
    # method none of its runs has measured yet
    rate: ClassVar[float] = 950
    in_paper: ClassVar[bool] = False  # one of the paper's five (the pipeline runs these)
    cite: ClassVar[str] = ""  # the paper it comes from; "ours" for a variant of ours
    summary: ClassVar[str] = ""  # one line: what it is

    @classmethod
    def features(cls, hyper, pretrained) -> dict:
        """Frozen per-view features the run's view table computes once per view."""
        return {}

    def observe(self, step: int, next_ids, rewards) -> None:
        """Hears each env step's next views' table ids (N,) and the task's rewards (N,), before
        any bonus (dqn-fb infers its task vector from them); most methods ignore them."""

    @classmethod
    def input_record(cls, inputs: dict) -> dict:
        """What the run's config records of its inputs (artifacts by piece) beyond their ids,
        so tables tell runs apart by it (dqn-fb: its F and B's training steps)."""
        return {}

    @classmethod
    def replay_returns(cls, hyper) -> bool:
        """Whether the replay keeps each row's return-to-go (closed at each episode's end)."""
        return False


def hyper_needs(hyper) -> set[str]:
    """The pre-trained pieces a run needs beyond its method's own, from its --hp values: a
    count bonus over prototypes (or as many random groups) the set and its sf, prior data
    the dataset, E3B over the VAE (or its shape) the vae, over the inverse-dynamics encoder
    the idm."""
    from esc_cli.rl.bonus import needs_counts_set
    from esc_cli.rl.e3b import is_e3b
    from esc_cli.rl.prior import needs_prior

    if hyper is None:
        return set()
    needs = {"set", "sf"} if needs_counts_set(hyper) else set()
    if needs_prior(hyper):
        needs.add("dataset")
    if is_e3b(hyper):  # e3b-random: the VAE's shape at random weights
        needs.add("idm" if hyper.bonus_over == "e3b-idm" else "vae")
    return needs


def make_hyper(cls: type, method: str, overrides: dict | None = None):
    """``cls()`` with ``overrides`` (name -> value or string) applied, then checked."""
    hyper = cls()
    known = {f.name: f for f in fields(cls)}
    for name, value in (overrides or {}).items():
        if name not in known:
            raise EscError(f"--hp {name}: not a hyperparameter of {method}; "
                           f"known: {', '.join(known) or 'none'}")
        hyper = replace(hyper, **{name: parse_value(name, value, getattr(hyper, name))})
    if hasattr(hyper, "check"):
        hyper.check()
    return hyper


def parse_value(name: str, value, default):
    """``value`` (a string from the command line, or a TOML value) as ``default``'s type."""
    try:
        if isinstance(default, bool):
            return parse_bool(value)
        if isinstance(default, tuple):
            if isinstance(value, str):
                return tuple(int(v) for v in value.split(",") if v.strip())
            return tuple(value)
        return type(default)(value)
    except ValueError:
        raise EscError(f"--hp {name}={value}: expected a {type(default).__name__}") from None


def parse_bool(value) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(value)


def hyper_config(hyper) -> dict:
    """The hyperparameters as the run's config records them: every field, except the fields
    added later (:func:`esc_cli.base.configfields.added`) that hold their default."""
    return recorded(hyper)


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise EscError(f"--hp {name}={value}: must be one of {', '.join(choices)}")


def check_at_least(hyper, names: tuple[str, ...], low: int) -> None:
    for name in names:
        if getattr(hyper, name) < low:
            raise EscError(f"--hp {name}={getattr(hyper, name)}: must be at least {low}")
