"""diagnose's offline check of forward-backward representations (``esc diagnose --fb``):
the zero-shot success of pi_z, greedy on min_k F_k(x, ., z)^T z, with the task vector z
inferred from the rewarded transitions of the first ``REWARDED_EPISODES`` rewarded episodes
of diagnose's uniform-random replay, before any online run:

    z = sqrt(d) normalize(sum_t r_t B(x'_t))

scored on the same fresh episodes (and tie-breaking stream) as every offline policy of
diagnose, so it sits beside ``random_policy_success``. With no rewarded episode z is 0,
every action ties, and pi_z is the uniform policy.
"""

from __future__ import annotations

import numpy as np
import torch

from esc_cli.analysis.offline import FixedReplay, policy_success
from esc_cli.envs import TaskSpec
from esc_cli.pretrain.fbnets import FB, task_vector
from esc_cli.pretrain.networks import one_hot_view

REWARDED_EPISODES = 20


def episode_of(replay: FixedReplay) -> np.ndarray:
    """(T,) each transition's episode (0, 1, ...), from where episodes ended."""
    ended = replay.ended
    return np.concatenate([[0], np.cumsum(ended[:-1])]).astype(np.int64)


@torch.no_grad()
def infer_task(fb: FB, replay: FixedReplay, episodes: int = REWARDED_EPISODES
               ) -> tuple[torch.Tensor, int]:
    """z from the rewarded transitions of the replay's first ``episodes`` rewarded episodes,
    and how many such episodes there were (at most ``episodes``)."""
    episode = episode_of(replay)
    rewarded = np.flatnonzero(replay.reward != 0)
    chosen = np.unique(episode[rewarded])[:episodes]
    rows = rewarded[np.isin(episode[rewarded], chosen)]
    if len(rows) == 0:
        return torch.zeros(fb.z_dim), 0
    views = replay.views.views[torch.from_numpy(replay.state_view[replay.next_state[rows]])]
    b = fb.backward_map(one_hot_view(views))  # (n, d)
    weights = torch.from_numpy(replay.reward[rows]).float()
    return task_vector((weights[:, None] * b).sum(dim=0)), len(chosen)


def fb_zero_shot(fb: FB, spec: TaskSpec, replay: FixedReplay, episodes: int, seed: int
                 ) -> dict:
    """``fb_zero_shot`` (pi_z's success on ``episodes`` fresh episodes) and
    ``fb_zero_shot_rewarded_episodes`` (the rewarded episodes z was inferred from)."""
    z, used = infer_task(fb, replay)
    cache: dict[bytes, np.ndarray] = {}

    @torch.no_grad()
    def values(view: np.ndarray, text: str) -> np.ndarray:
        key = view.tobytes()
        if key not in cache:
            x = one_hot_view(torch.from_numpy(view)[None])
            cache[key] = fb.q(x, z[None])[0].numpy()
        return cache[key]

    return {"fb_zero_shot": policy_success(spec, values, episodes, seed),
            "fb_zero_shot_rewarded_episodes": used}
