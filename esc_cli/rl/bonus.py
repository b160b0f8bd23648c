"""The count bonus (a variant of ours): exploration counts over the set's prototypes.

A transition (x, a) at env step t earns kappa_t / sqrt(1 + N(key)) on top of the task's
reward, in training only (evaluation never sees it), where N counts the seed's own visits
of the key so far, this one included (Tang et al. 2017, counts over a learned discrete code).
kappa_t falls linearly from ``bonus`` to 0 by ``bonus_steps`` (0: constant). The key
(``bonus_over``):

- ``prototype``: Pi(x, a), the set's nearest prototype to psi(x, a);
- ``random``: the control with the same number of groups: (x, a) hashed, per seed, into
  one of as many groups as the set has prototypes, so a partition of the same coarseness
  that knows nothing of the pre-training;
- ``view``: the control without the set: the exact view x.

``bonus_scope`` ``episode`` restarts a seed's counts at each of its episodes. Each seed
holds its own counts, so a seed's curve is the same alone or among others.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from esc_cli.rl.e3b import E3B_OVER
from esc_cli.rl.schedules import annealed

# prototype and random need --set; the e3b family is E3B's elliptical bonus (esc_cli.rl.e3b)
BONUS_OVER = ("prototype", "random", "view", *E3B_OVER)
BONUS_SCOPES = ("run", "episode")


def needs_counts_set(hyper) -> bool:
    """The bonus counts over the set's prototypes (or as many random groups): it needs --set."""
    return getattr(hyper, "bonus", 0.0) > 0 and hyper.bonus_over in ("prototype", "random")


class CountBonus:
    def __init__(self, hyper, seeds: list[int], groups: int | None):
        self.hyper, self.seeds, self.groups = hyper, seeds, groups
        self.counts: list[dict] = [{} for _ in seeds]  # per seed: key -> visits

    def key(self, i: int, view: np.ndarray, view_id: int, protos: np.ndarray | None,
            action: int):
        """Seed i's key of (x, a); ``protos`` (6,) are x's prototype indices, if known."""
        over = self.hyper.bonus_over
        if over == "prototype":
            return int(protos[action])
        if over == "random":
            digest = hashlib.blake2b(view.tobytes() + bytes([action]), digest_size=8,
                                     key=self.seeds[i].to_bytes(8, "little")).digest()
            return int.from_bytes(digest, "little") % self.groups
        return view_id

    def rewards(self, step: int, keys: list) -> np.ndarray:
        """The bonus (N,) of each seed's transition at env step ``step``; counts them."""
        kappa = annealed(self.hyper.bonus, self.hyper.bonus_steps, step)
        out = np.zeros(len(keys))
        for i, key in enumerate(keys):
            visits = self.counts[i].get(key, 0) + 1
            self.counts[i][key] = visits
            out[i] = kappa / math.sqrt(1.0 + visits)
        return out

    def episode_ended(self, i: int) -> None:
        if self.hyper.bonus_scope == "episode":
            self.counts[i].clear()

    def state(self) -> list[dict]:
        return [dict(c) for c in self.counts]

    def load_state(self, state: list[dict]) -> None:
        self.counts = [dict(c) for c in state]
