"""Scoring a policy: K fresh evaluation episodes per seed, the same for every method.

:func:`score_episodes` plays each seed's K episodes of one evaluation round side by side:
episode j of seed s in round r starts from the layout ``stream_seed(s, 4, r, j)``, and the
epsilon-greedy coins and random actions come from the seed's own stream for the round,
``default_rng([s, 5, r])``, drawn for every episode at every step (ended or not). So a
seed's score never depends on which other seeds are scored with it, and every method (and
every evaluation epsilon of one run) plays the same episodes.

``random`` (:func:`random_curve_rows`) is the uniform policy over the 6 actions: the same
rounds at epsilon 1, with no network, no replay and no training steps.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from esc_cli.base.seeding import EVAL_EXPLORE, EVAL_RESET, seed_rng, stream_seed
from esc_cli.envs import TaskEnv, TaskSpec
from esc_cli.pretrain.domains import N_ACTIONS, VIEW


def eval_steps(steps: int, every: int) -> list[int]:
    """Steps after which the policy is evaluated: every ``every`` and the last one."""
    return sorted({*range(every, steps + 1, every), steps})


def score_episodes(seeds: list[int], envs: list[list[TaskEnv]], round_: int, eps: float,
                   greedy: Callable[[np.ndarray, list[str]], np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Success rate and mean return (N,) over each seed's K episodes of round ``round_``.

    ``envs[i]`` are seed i's K evaluation envs; ``greedy(views (N, K, 7, 7, 3), texts
    (N * K,))`` gives the greedy actions (N, K); with ``eps`` > 0 each is replaced by a
    random action with probability ``eps``."""
    n, k = len(seeds), len(envs[0])
    explore = [seed_rng(s, EVAL_EXPLORE, round_) for s in seeds]  # used if eps > 0
    obs = np.zeros((n, k, VIEW, VIEW, 3), np.uint8)
    texts = [[""] * k for _ in range(n)]
    for i, s in enumerate(seeds):
        for j, env in enumerate(envs[i]):
            obs[i, j], texts[i][j] = env.reset(seed=stream_seed(s, EVAL_RESET, round_, j))
    active = np.ones((n, k), bool)
    success = np.zeros((n, k))
    returns = np.zeros((n, k))
    while active.any():
        actions = greedy(obs, sum(texts, []))  # (N, K)
        if eps > 0:  # (N, K): every episode draws at every step, ended or not
            coin = np.stack([r.random(k) for r in explore])
            random_action = np.stack([r.integers(0, N_ACTIONS, k) for r in explore])
            actions = np.where(coin < eps, random_action, actions)
        for i, j in zip(*np.nonzero(active), strict=True):
            view, text, reward, term, trunc, info = envs[i][j].step(int(actions[i, j]))
            obs[i, j], texts[i][j] = view, text
            returns[i, j] += reward
            if term or trunc:
                active[i, j] = False
                success[i, j] = info["success"]
    return success.mean(axis=1), returns.mean(axis=1)


def random_curve_rows(spec: TaskSpec, seeds: list[int], steps: int, every: int, episodes: int,
                      on_eval: Callable[[int, np.ndarray], None] | None = None) -> list[tuple]:
    """The uniform random policy's curve rows (seed, step, success, mean return), scored in
    the rounds a learning method of ``steps`` would be scored in."""
    envs = [[TaskEnv(spec) for _ in range(episodes)] for _ in seeds]

    def no_preference(views: np.ndarray, _texts: list[str]) -> np.ndarray:
        return np.zeros(views.shape[:2], np.int64)  # never used: epsilon 1 replaces them all

    rows = []
    for round_, step in enumerate(eval_steps(steps, every)):
        success, returns = score_episodes(seeds, envs, round_, 1.0, no_preference)
        rows += [(s, step, float(sr), float(mr))
                 for s, sr, mr in zip(seeds, success, returns, strict=True)]
        if on_eval is not None:
            on_eval(step, success)
    return rows
