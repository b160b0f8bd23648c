"""Offline learning on one fixed replay, for `esc diagnose`: the task's own transitions under a
uniform random policy, tabular Q-iteration and offline Algorithm 2 over them (with exactly
finetune's targets, :mod:`esc_cli.methods.dqn_embodied`), tabular shaping by a potential over the
set's groups, and greedy success of a table on fresh episodes.

A *state* is the view with its text; on the built-in tasks the text is read from the view,
so states are views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from esc_cli.base.seeding import (
    OFFLINE,
    OFFLINE_BEHAVIOUR,
    OFFLINE_GREEDY,
    OFFLINE_GREEDY_RESET,
    OFFLINE_RESET,
    seed_rng,
    stream_seed,
)
from esc_cli.envs import TaskEnv, TaskSpec
from esc_cli.methods.dqn import dqn_target
from esc_cli.methods.dqn_embodied import embodied_q_target, embodied_v_target, shaping_term
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.rl import replay as replay_buffers
from esc_cli.rl.tables import ViewTable

# shaping from the set (a variant of ours), offline: tabular Q-iteration from zero for a few
# sweeps, plain or shaped by a potential (the set's V_proj, or the oracle's), then greedy
# success: how much sooner a potential points the greedy policy the right way. At
# convergence shaping changes no greedy action (Ng et al. 1999), so only early sweeps differ.
SHAPING_SWEEPS = (5, 20)


# -- the fixed replay ------------------------------------------------------------------------
@dataclass
class FixedReplay:
    """The random-policy transitions as state ids, with the tables behind them."""

    state: np.ndarray  # (T,) int64: x's state
    action: np.ndarray  # (T,) int64
    reward: np.ndarray  # (T,) float64
    next_state: np.ndarray  # (T,) int64
    terminated: np.ndarray  # (T,) float64: 1 where the episode ended by the task (no bootstrap)
    state_view: np.ndarray  # (S,) int64: each state's row in ``views``
    state_index: dict  # (view row, text) -> state id
    views: ViewTable  # distinct views with psi (V, 6, d) and Pi (V, 6) per view
    episodes: int
    successes: int  # episodes the uniform-random policy ended with the task's success
    ended: np.ndarray | None = None  # (T,) float64: 1 where the episode ended (also timed out)

    @property
    def n_states(self) -> int:
        return len(self.state_view)

    def pair(self) -> np.ndarray:
        """(T,) the transitions' pair ids, state * 6 + action."""
        return self.state * N_ACTIONS + self.action


def collect_replay(spec: TaskSpec, episodes: int, seed: int, views: ViewTable,
                   on_episode=None) -> FixedReplay:
    """Uniform-random episodes of the task; each reset has a seed of its own."""
    env = TaskEnv(spec)
    rng = seed_rng(seed, OFFLINE, OFFLINE_BEHAVIOUR)
    obs, next_obs, texts, next_texts = [], [], [], []
    actions, rewards, terminals, ends = [], [], [], []
    successes = 0
    for episode in range(episodes):
        view, text = env.reset(seed=stream_seed(seed, OFFLINE, OFFLINE_RESET, episode))
        done = False
        while not done:
            action = int(rng.integers(N_ACTIONS))
            view2, text2, reward, term, trunc, info = env.step(action)
            successes += bool(info["success"])
            obs.append(view)
            texts.append(text)
            actions.append(action)
            rewards.append(reward)
            terminals.append(term)
            ends.append(term or trunc)
            next_obs.append(view2)
            next_texts.append(text2)
            view, text, done = view2, text2, term or trunc
        if on_episode:
            on_episode()
    t = len(actions)
    rows = views.ids(np.stack(obs + next_obs))  # (2T,): all new views featurised in blocks
    text_names = {s: i for i, s in enumerate(dict.fromkeys(texts + next_texts))}
    text_ids = np.array([text_names[s] for s in texts + next_texts], dtype=np.int64)
    keys = rows * len(text_names) + text_ids  # (2T,) one number per (view, text)
    distinct, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    all_texts = texts + next_texts
    index = {(int(rows[i]), all_texts[i]): s for s, i in enumerate(first)}
    return FixedReplay(state=inverse[:t], action=np.array(actions, np.int64),
                  reward=np.array(rewards, np.float64), next_state=inverse[t:],
                  terminated=np.array(terminals, np.float64), state_view=rows[first],
                  state_index=index, views=views, episodes=episodes, successes=successes,
                  ended=np.array(ends, np.float64))


# -- tabular iterations --------------------------------------------------------------------
def scatter_mean(groups: torch.Tensor, values: torch.Tensor, counts: torch.Tensor,
                 previous: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (T,) per group id ``groups`` (T,); groups without a value keep
    ``previous`` (their initial 0)."""
    sums = torch.zeros_like(previous).index_add_(0, groups, values)
    return torch.where(counts > 0, sums / counts.clamp_min(1), previous)


@dataclass
class Solved:
    q: torch.Tensor  # (S, 6) float64
    iterations: int
    converged: bool
    last_change: float  # the largest change of a table entry in the last sweep
    v: torch.Tensor | None = None  # (G,) float64, Algorithm 2's V_proj table


class Tabular:
    """The replay as torch tensors, and the two tabular solvers on it."""

    def __init__(self, replay: FixedReplay, gamma: float, max_iterations: int, tol: float,
                 q_max_iterations: int | None = None):
        self.s, self.a = torch.from_numpy(replay.state), torch.from_numpy(replay.action)
        self.r, self.term = torch.from_numpy(replay.reward), torch.from_numpy(replay.terminated)
        self.s2 = torch.from_numpy(replay.next_state)
        self.pair = torch.from_numpy(replay.pair())  # (T,)
        self.n_pairs = replay.n_states * N_ACTIONS
        self.pair_counts = torch.bincount(self.pair, minlength=self.n_pairs).double()
        self.n_states, self.gamma = replay.n_states, gamma
        self.max_iterations, self.tol = max_iterations, tol
        self.q_max_iterations = q_max_iterations or max_iterations

    def q_learning(self) -> Solved:
        """Tabular Q-learning to its fixed point on the replay: each sweep sets every seen
        Q(x, a) to the mean over its transitions of r + gamma * max_a' Q(x', a')."""
        q = torch.zeros(self.n_pairs, dtype=torch.float64)
        for iteration in range(1, self.q_max_iterations + 1):  # noqa: B007 (kept after)
            y = dqn_target(self.r, self.term, q.view(-1, N_ACTIONS)[self.s2], self.gamma)
            new = scatter_mean(self.pair, y, self.pair_counts, q)
            delta, q = float((new - q).abs().max()), new
            if delta <= self.tol:
                break
        return Solved(q.view(-1, N_ACTIONS), iteration, delta <= self.tol, delta)

    def algorithm2(self, groups: torch.Tensor, n_groups: int) -> Solved:
        """Algorithm 2 with tables: Q over (x, a), V_proj over groups (S, 6) of every state's
        6 pairs. Each sweep computes both targets from the previous sweep's tables,
        y = r + gamma * V(g(x', argmax Q(x'))) and y_proj = r + gamma * max Q(x'), then sets
        Q(x, a) to the mean of y over its transitions, V(g) to the mean of y_proj over the
        transitions whose (x, a) is in g."""
        q = torch.zeros(self.n_pairs, dtype=torch.float64)
        v = torch.zeros(n_groups, dtype=torch.float64)
        taken = groups.reshape(-1)[self.pair]  # (T,): the group of each transition's (x, a)
        group_counts = torch.bincount(taken, minlength=n_groups).double()
        next_groups = groups[self.s2]  # (T, 6): g(x', a') for every a'
        for iteration in range(1, self.max_iterations + 1):  # noqa: B007 (kept after)
            q_next = q.view(-1, N_ACTIONS)[self.s2]  # (T, 6)
            y = embodied_q_target(self.r, self.term, q_next, next_groups, v.__getitem__,
                                  self.gamma)
            y_proj = embodied_v_target(self.r, self.term, q_next, self.gamma)
            new_q = scatter_mean(self.pair, y, self.pair_counts, q)
            new_v = scatter_mean(taken, y_proj, group_counts, v)
            delta = max(float((new_q - q).abs().max()), float((new_v - v).abs().max()))
            q, v = new_q, new_v
            if delta <= self.tol:
                break
        return Solved(q.view(-1, N_ACTIONS), iteration, delta <= self.tol, delta, v)

    def shaped_sweeps(self, sweeps: int, potential: torch.Tensor | None) -> torch.Tensor:
        """Q (S, 6) after ``sweeps`` sweeps of tabular Q-iteration from zero, with each
        target shaped by F = gamma Phi(x') - Phi(x) for a state ``potential`` Phi (S,)
        (Phi(x') = 0 at a termination; None: unshaped)."""
        q = torch.zeros(self.n_pairs, dtype=torch.float64)
        for _ in range(sweeps):
            y = dqn_target(self.r, self.term, q.view(-1, N_ACTIONS)[self.s2], self.gamma)
            if potential is not None:
                y = y + shaping_term(self.term, potential[self.s], potential[self.s2],
                                     self.gamma)
            q = scatter_mean(self.pair, y, self.pair_counts, q)
        return q.view(-1, N_ACTIONS)

    def transition_values(self, q: torch.Tensor) -> torch.Tensor:
        """(T,) each transition's one-step value under ``q``: r + gamma * max_a' q(x', a')."""
        return dqn_target(self.r, self.term, q[self.s2], self.gamma)


def potentials(groups: torch.Tensor, group_values: torch.Tensor) -> torch.Tensor:
    """Phi(x) = max_a value(g(x, a)) (S,) from each state's 6 groups (S, 6)."""
    return group_values[groups].max(dim=1).values


def group_means(tab: Tabular, groups: torch.Tensor, n_groups: int,
                values: torch.Tensor) -> torch.Tensor:
    """Each group's mean (G,) of ``values`` (T,) over the transitions whose (x, a) it holds."""
    taken = groups.reshape(-1)[tab.pair]  # (T,)
    counts = torch.bincount(taken, minlength=n_groups).double()
    return scatter_mean(taken, values, counts, torch.zeros(n_groups, dtype=torch.float64))


def oracle_group_values(tab: Tabular, reference: Solved, groups: torch.Tensor,
                        n_groups: int) -> torch.Tensor:
    """The ceiling of a potential over the set: each group's mean of Q*(x, a) over the
    transitions whose (x, a) it holds (the best a table over prototypes can know)."""
    return group_means(tab, groups, n_groups, reference.q.reshape(-1)[tab.pair])


def returns_to_go(reward: np.ndarray, ended: np.ndarray, gamma: float) -> torch.Tensor:
    """(T,) each transition's discounted return to its episode's end, the replay in episode
    order: G_t = r_t + gamma (1 - ended_t) G_{t+1} (finetune's ``v_target=return`` target)."""
    return torch.from_numpy(replay_buffers.returns_to_go(reward, gamma, ended))


def shaping_offline(spec: TaskSpec, tab: Tabular, replay: FixedReplay, reference: Solved,
                    embodied: Solved, groups: torch.Tensor, config) -> dict:
    """Greedy success after ``SHAPING_SWEEPS`` sweeps: unshaped, shaped by the set's V_proj
    (offline Algorithm 2's table), by each group's mean return-to-go of the random policy
    (``v_target=return``'s potential), and by the oracle potential over the same set."""
    n_groups = len(embodied.v)
    phis = {"q": None, "shaping": potentials(groups, embodied.v),
            "oracle_shaping": potentials(groups, oracle_group_values(tab, reference, groups,
                                                                     n_groups))}
    if replay.ended is not None:
        returns = returns_to_go(replay.reward, replay.ended, tab.gamma)
        phis["return_shaping"] = potentials(groups, group_means(tab, groups, n_groups, returns))
    out = {}
    for sweeps in SHAPING_SWEEPS:
        for name, phi in phis.items():
            q = tab.shaped_sweeps(sweeps, phi)
            out[f"offline_success_{name}_k{sweeps}"] = round(greedy_success(
                spec, q, replay, config.episodes, config.seed), 6)
    return out


def split_groups(groups: torch.Tensor, n_groups: int, tab: Tabular,
                 pair_values: torch.Tensor) -> torch.Tensor:
    """Each group split in two at the median of its seen pairs' ``pair_values`` (S * 6,):
    a seen pair above its group's median moves to group ``n_groups + g``; unseen pairs, and
    every pair of a group whose seen values are all equal, stay. Returns (S, 6) groups
    numbered below 2 * n_groups."""
    flat = groups.reshape(-1)  # (P,)
    seen = torch.nonzero(tab.pair_counts > 0).flatten()  # (P',)
    g, v = flat[seen].numpy(), pair_values[seen].numpy()
    order = np.lexsort((v, g))  # by group, then value
    g_sorted, v_sorted = g[order], v[order]
    starts = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1]])
    sizes = np.diff(np.r_[starts, len(g_sorted)])
    medians = np.full(n_groups, np.inf)
    medians[g_sorted[starts]] = v_sorted[starts + (sizes - 1) // 2]  # the lower median
    above = torch.from_numpy(v > medians[g])
    out = flat.clone()
    out[seen[above]] = flat[seen[above]] + n_groups
    return out.view_as(groups)


def split_offline(spec: TaskSpec, tab: Tabular, replay: FixedReplay, reference: Solved,
                  values: torch.Tensor, embodied: Solved, groups: torch.Tensor,
                  n_groups: int, generator: torch.Generator, config) -> dict:
    """Splitting the set's prototypes where their V_proj targets disagree (a variant of
    ours, screened offline): each prototype split once at the median of its pairs' mean
    V_proj target (r + gamma max_a' Q(x', a') under offline Algorithm 2), then Algorithm 2
    again on the finer groups; beside a random split of the same groups (as many groups,
    knowing no value) and the ceiling, a split at the median of Q*(x, a). ``values`` (T,)
    are the transitions' reference values, for the explained share."""
    targets = tab.transition_values(embodied.q)  # (T,) V_proj's targets at the fixed point
    pair_targets = scatter_mean(tab.pair, targets, tab.pair_counts,
                                torch.zeros(tab.n_pairs, dtype=torch.float64))
    splits = {
        "split": pair_targets,
        "split_random": torch.rand(tab.n_pairs, generator=generator, dtype=torch.float64),
        "split_oracle": reference.q.reshape(-1),
    }
    out = {}
    for name, pair_values in splits.items():
        finer = split_groups(groups, n_groups, tab, pair_values)
        solved = tab.algorithm2(finer, 2 * n_groups)
        taken = finer.reshape(-1)[tab.pair]  # (T,) each transition's finer group
        out[f"offline_success_{name}"] = round(greedy_success(
            spec, solved.q, replay, config.episodes, config.seed), 6)
        out[f"value_r2_{name}"] = round(explained_share(values, taken), 6)
        out[f"groups_hit_{name}"] = int(torch.unique(taken).numel())
    return out


def explained_share(values: torch.Tensor, groups: torch.Tensor) -> float:
    """Between-group share of the variance of ``values`` (T,) grouped by ``groups`` (T,):
    1 - sum (v - group mean)^2 / sum (v - mean)^2; 0 if the values do not vary."""
    total = float(((values - values.mean()) ** 2).sum())
    if total == 0.0:
        return 0.0
    _, g = torch.unique(groups, return_inverse=True)
    counts = torch.bincount(g).double()
    means = torch.zeros(len(counts), dtype=torch.float64).index_add_(0, g, values) / counts
    within = float(((values - means[g]) ** 2).sum())
    return max(0.0, 1.0 - within / total)


# -- greedy evaluation -------------------------------------------------------------------
def greedy_success(spec: TaskSpec, q: torch.Tensor, replay: FixedReplay, episodes: int,
                   seed: int) -> float:
    """Success rate of the greedy policy of a tabular ``q`` (S, 6) on ``episodes`` fresh
    episodes (their own reset seeds). A state the replay never saw has Q = 0 for every
    action; ties are broken uniformly at random from one seeded stream, the same for every
    policy, so two equal tables act alike."""
    q = q.numpy()
    zeros = np.zeros(N_ACTIONS)
    index, view_rows = replay.state_index, replay.views.index

    def values(view: np.ndarray, text: str) -> np.ndarray:
        row = view_rows.get(view.tobytes())
        state = index.get((row, text)) if row is not None else None
        return q[state] if state is not None else zeros

    return policy_success(spec, values, episodes, seed)


def policy_success(spec: TaskSpec, values, episodes: int, seed: int) -> float:
    """Success rate of the policy greedy on ``values(view, text)`` (6,) on ``episodes`` fresh
    episodes (their own reset seeds); ties broken uniformly at random from one seeded
    stream, the same for every policy."""
    env = TaskEnv(spec)
    rng = seed_rng(seed, OFFLINE, OFFLINE_GREEDY)
    successes = 0
    for episode in range(episodes):
        view, text = env.reset(seed=stream_seed(seed, OFFLINE, OFFLINE_GREEDY_RESET, episode))
        done, success = False, False
        while not done:
            v = values(view, text)
            best = np.flatnonzero(v == v.max())
            action = int(best[int(rng.random() * len(best))])
            view, text, _, term, trunc, info = env.step(action)
            done, success = term or trunc, bool(info["success"])
        successes += success
    return successes / episodes
