"""One pre-training domain's reward-free experience: the uniform-random rollout that both of
collect's backends run (local worker processes, :mod:`esc_cli.pretrain.collect`; Ray tasks,
:mod:`esc_cli.runners.raybackend`), its config, and the arrays it fills."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from esc_cli.base.artifacts import EscError
from esc_cli.base.options import option
from esc_cli.base.seeding import COLLECT_DOMAIN
from esc_cli.pretrain.domains import N_ACTIONS, N_DOMAINS, VIEW, DomainEnv

BLOCK = 8192  # samples a worker sends at a time (~2.4 MB of views)


@dataclass(frozen=True)
class CollectConfig:
    """collect's options (each a flag of ``esc collect``)."""

    domains: int = option(N_DOMAINS, f"Use the first N of the {N_DOMAINS} domains.")
    samples_per_domain: int = option(1_000_000, "Samples collected per domain.")
    episode_length: int = option(100, "Steps per episode before reset.")
    seed: int = option(0, "Seed of the layouts, placements and policy.")

    def validate(self) -> None:
        if not 1 <= self.domains <= N_DOMAINS:
            raise EscError(f"--domains {self.domains}: must be 1 to {N_DOMAINS}")
        if self.samples_per_domain < 1:
            raise EscError(f"--samples-per-domain {self.samples_per_domain}: must be at least 1")
        if self.episode_length < 1:
            raise EscError(f"--episode-length {self.episode_length}: must be at least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")

    @property
    def samples(self) -> int:
        return self.domains * self.samples_per_domain


# name -> (per-sample shape, dtype) of every array in data.zarr
ARRAYS: dict[str, tuple[tuple[int, ...], str]] = {
    "obs": ((VIEW, VIEW, 3), "uint8"),
    "next_obs": ((VIEW, VIEW, 3), "uint8"),
    "action": ((), "uint8"),
    "domain": ((), "int16"),
    "episode": ((), "int32"),
    "step": ((), "int32"),
    "terminated": ((), "bool"),
    "truncated": ((), "bool"),
}


def domain_samples(spec: dict, config: CollectConfig, block: int = BLOCK):
    """Yield (start, arrays) blocks of one domain's samples, in episode order."""
    seeds = np.random.SeedSequence([config.seed, COLLECT_DOMAIN, spec["domain"]]).generate_state(2)
    env = DomainEnv(spec, max_steps=config.episode_length)
    actions_rng = np.random.default_rng(seeds[1])
    obs, _ = env.reset(seed=int(seeds[0]))
    image = obs["image"]
    episode, step = 0, 0
    total = config.samples_per_domain
    for start in range(0, total, block):
        n = min(block, total - start)
        out = {name: np.empty((n, *shape), dtype) for name, (shape, dtype) in ARRAYS.items()}
        actions = actions_rng.integers(0, N_ACTIONS, size=n)
        out["action"][:] = actions
        out["domain"][:] = spec["domain"]
        for t in range(n):
            out["obs"][t] = image
            out["episode"][t] = episode
            out["step"][t] = step
            obs, _, terminated, truncated, _ = env.step(int(actions[t]))
            image = obs["image"]
            out["next_obs"][t] = image
            out["terminated"][t] = terminated
            out["truncated"][t] = truncated
            step += 1
            if terminated or truncated:
                obs, _ = env.reset()
                image = obs["image"]
                episode, step = episode + 1, 0
        yield start, out
