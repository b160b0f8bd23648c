"""The side-by-side run (:class:`Runner`): N seeds' envs, view and text tables, replay
buffers, agent and count bonus, stepped together, CleanRL-style; each seed keeps its own
weights, buffer, exploration and env seeds, so its curve is the same alone or among others.
The loop that drives it is :func:`esc_cli.downstream.finetune.train`."""

from __future__ import annotations

import numpy as np
import torch

from esc_cli.base.seeding import ENV_RESET, EXPLORE, REPLAY_SAMPLE, seed_rng, stream_seed
from esc_cli.downstream.evaluation import score_episodes
from esc_cli.downstream.pretrained import Pretrained
from esc_cli.downstream.runconfig import FinetuneConfig
from esc_cli.envs import TaskEnv, TaskSpec
from esc_cli.methods.core import Setup
from esc_cli.methods.registry import get_method
from esc_cli.pretrain.domains import N_ACTIONS, VIEW
from esc_cli.rl.bonus import CountBonus, needs_counts_set
from esc_cli.rl.e3b import EllipticalBonus, is_e3b
from esc_cli.rl.e3b import encoder as e3b_encoder
from esc_cli.rl.prior import needs_prior
from esc_cli.rl.replay import Replay
from esc_cli.rl.schedules import epsilon
from esc_cli.rl.tables import ViewTable, sf_projector
from esc_cli.rl.text import TextTable


class Runner:
    """Everything one side-by-side run holds: envs, tables, replay, agent; step by step."""

    def __init__(self, config: FinetuneConfig, spec: TaskSpec, hyper, pretrained: Pretrained):
        self.config, self.spec, self.hyper = config, spec, hyper
        self.seeds = [config.seed + i for i in range(config.seeds)]
        n = len(self.seeds)
        method = get_method(config.method)
        features = method.features(hyper, pretrained)
        if needs_counts_set(hyper) and hyper.bonus_over == "prototype":
            features["protos"] = sf_projector(pretrained.sf, pretrained.projection)
        if is_e3b(hyper):
            features["e3b"] = e3b_encoder(hyper, pretrained)
        self.views = ViewTable(features)
        self.texts = TextTable() if method.text else None
        self.envs = [TaskEnv(spec) for _ in range(n)]
        mission = ""  # the task's mission, for pre-training data that has no text of its own
        if "dataset" in method.needs or needs_prior(hyper):
            mission = self.envs[0].reset(seed=0)[1].rsplit(" and I have ", 1)[0]
        self.views.ids(np.zeros((1, VIEW, VIEW, 3), np.uint8))  # featurise once: sizes known
        self.bonus = None
        if is_e3b(hyper):  # E3B's elliptical episodic bonus (esc_cli.rl.e3b)
            self.bonus = EllipticalBonus(hyper, self.seeds, lambda: self.views.values["e3b"],
                                         int(self.views.values["e3b"].shape[1]))
        elif hyper.bonus > 0:  # a variant of ours: the count bonus (esc_cli.rl.bonus)
            groups = (len(pretrained.projection.prototypes) if needs_counts_set(hyper)
                      else None)
            self.bonus = CountBonus(hyper, self.seeds, groups)
        self.agent = method(hyper, Setup(self.seeds, self.views, self.texts, pretrained,
                                         config.precision, mission))
        self.learns_returns = method.replay_returns(hyper)
        self.replay = Replay(n, min(hyper.buffer_size, config.steps),
                             returns=self.learns_returns)
        # each seed's own streams: exploration coins and random actions, replay sampling
        explore_rngs = [seed_rng(s, EXPLORE) for s in self.seeds]
        self.coin = np.stack([r.random(config.steps) for r in explore_rngs])  # (N, steps)
        self.random_action = np.stack([r.integers(0, N_ACTIONS, config.steps)
                                       for r in explore_rngs])  # (N, steps)
        self.sample_rngs = [seed_rng(s, REPLAY_SAMPLE) for s in self.seeds]
        first = [env.reset(seed=stream_seed(s, ENV_RESET)) for env, s in zip(self.envs, self.seeds,
                                                                 strict=True)]
        self.obs = np.stack([view for view, _ in first])  # (N, 7, 7, 3)
        self.text = [text for _, text in first]
        self.eval_envs = [[TaskEnv(spec) for _ in range(config.eval_episodes)] for _ in self.seeds]
        self.step = 0  # env steps done (per seed)
        self.rows: list[tuple] = []  # curve rows so far: (seed, step, success, mean return)
        # the rows of each further evaluation epsilon (--eval-epsilon e1,e2,...)
        self.extra_rows: dict[float, list[tuple]] = {e: [] for e in config.eval_epsilons[1:]}
        self.losses: dict[str, float] = {}
        self.episode_return = np.zeros(n)  # (N,) return of each seed's training episode so far
        self.ended_bonus: list[int] = []  # seeds whose episode ended at this step
        self.ended_returns: list[float] = []  # returns of the episodes ended since last taken
        self.eval_seconds = 0.0  # spent evaluating, all told

    def checkpoint(self) -> dict:
        """Everything the run's future depends on, so :meth:`restore` continues it exactly
        (the exploration coins and random actions are redrawn from the seeds)."""
        return {"step": self.step, "rows": self.rows, "extra_rows": self.extra_rows,
                "losses": self.losses,
                "agent": self.agent.state(), "replay": self.replay.state(),
                "views": self.views.state(),
                "texts": None if self.texts is None else self.texts.state(),
                "sample_rngs": [r.bit_generator.state for r in self.sample_rngs],
                "envs": [env.snapshot() for env in self.envs],
                "episode_return": self.episode_return.copy(),
                "bonus": None if self.bonus is None else self.bonus.state()}

    def restore(self, saved: dict) -> None:
        self.step, self.rows, self.losses = saved["step"], saved["rows"], saved["losses"]
        self.extra_rows = saved.get("extra_rows", self.extra_rows)
        self.agent.load_state(saved["agent"])
        self.replay.load_state(saved["replay"])
        self.views.load_state(saved["views"])
        if self.texts is not None:
            self.texts.load_state(saved["texts"])
        for rng, state in zip(self.sample_rngs, saved["sample_rngs"], strict=True):
            rng.bit_generator.state = state
        current = [env.restore(snap) for env, snap in zip(self.envs, saved["envs"],
                                                             strict=True)]
        self.episode_return = saved.get("episode_return", np.zeros(len(self.envs))).copy()
        if self.bonus is not None:
            self.bonus.load_state(saved["bonus"])
        self.obs = np.stack([view for view, _ in current])
        self.text = [text for _, text in current]

    def _text_ids(self, texts: list[str]) -> np.ndarray:
        return self.texts.ids(texts) if self.texts is not None else np.zeros(len(texts), np.int64)

    @torch.no_grad()
    def act(self, t: int) -> np.ndarray:
        """epsilon-greedy actions (N,) at global step t, one forward for all seeds."""
        h = self.hyper
        eps = epsilon(h, self.config.steps, t)
        self.obs_ids, self.text_ids = self.views.ids(self.obs), self._text_ids(self.text)  # (N,)
        obs_ids = torch.from_numpy(self.obs_ids)[:, None]  # (N, 1)
        text_ids = torch.from_numpy(self.text_ids)[:, None]
        q = self.agent.q_values(self.agent.inputs(None, obs_ids, text_ids))  # (N, 1, 6)
        greedy = q[:, 0].argmax(dim=-1).numpy()
        return np.where(self.coin[:, t] < eps, self.random_action[:, t], greedy)

    def env_step(self, actions: np.ndarray) -> None:
        """Step every seed's env, store the transitions, reset the envs that ended.

        Follows :meth:`act`, which looked up the current views' and texts' ids."""
        n = len(self.envs)
        next_obs = np.empty_like(self.obs)  # x' of the transitions
        obs_after = np.empty_like(self.obs)  # x of the next step (a reset view if it ended)
        next_text, text_after = [""] * n, [""] * n
        rewards, terminated, ended = np.zeros(n), np.zeros(n), np.zeros(n)
        for i, env in enumerate(self.envs):
            view, text, reward, term, trunc, _ = env.step(int(actions[i]))
            next_obs[i], next_text[i], rewards[i], terminated[i] = view, text, reward, term
            ended[i] = term or trunc
            self.episode_return[i] += reward
            if term or trunc:
                self.ended_bonus.append(i)
                view, text = env.reset()
                self.ended_returns.append(float(self.episode_return[i]))
                self.episode_return[i] = 0.0
            obs_after[i], text_after[i] = view, text
        next_ids = self.views.ids(next_obs)
        self.agent.observe(self.step, next_ids, rewards)  # the task's reward, before a bonus
        if self.bonus is not None:  # training reward only: evaluation never sees it
            rewards = rewards + self.bonus_rewards(actions)
        self.ended_bonus = []
        self.replay.add(obs=self.obs_ids, next_obs=next_ids, action=actions,
                        reward=rewards, terminated=terminated, text=self.text_ids,
                        next_text=self._text_ids(next_text), ended=ended)
        if self.learns_returns:  # v_target=return: the ended episodes' returns-to-go
            for i in np.flatnonzero(ended):
                self.replay.close_episode(int(i), self.hyper.gamma)
        self.obs, self.text = obs_after, text_after

    def bonus_rewards(self, actions: np.ndarray) -> np.ndarray:
        """The count bonus (N,) of this step's transitions (x, a); then the counts of the
        seeds whose episode just ended restart, if ``bonus_scope=episode``."""
        protos = self.views.values.get("protos")
        keys = [self.bonus.key(i, self.obs[i], int(self.obs_ids[i]),
                               None if protos is None else protos[self.obs_ids[i]].numpy(),
                               int(actions[i])) for i in range(len(self.seeds))]
        bonus = self.bonus.rewards(self.step, keys)
        for i in self.ended_bonus:
            self.bonus.episode_ended(i)
        return bonus

    def sample(self) -> dict:
        """One batch (N, B) per seed, as the method draws it (its own replay, er's dataset)."""
        return self.agent.sample(self.replay, self.sample_rngs)

    @torch.no_grad()
    def evaluate(self, round_: int, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Success rate and mean return (N,) over each seed's K fresh episodes of the round,
        greedy or epsilon-greedy at ``eps``
        (:func:`esc_cli.downstream.evaluation.score_episodes`)."""
        n, k = len(self.seeds), self.config.eval_episodes

        def greedy(views: np.ndarray, texts: list[str]) -> np.ndarray:
            obs_ids = torch.from_numpy(self.views.ids(views.reshape(-1, VIEW, VIEW, 3)))
            text_ids = torch.from_numpy(self._text_ids(texts))
            inputs = self.agent.inputs(None, obs_ids.view(n, k), text_ids.view(n, k))
            return self.agent.q_values(inputs).argmax(-1).numpy()  # (N, K)

        return score_episodes(self.seeds, self.eval_envs, round_, eps, greedy)


def curve_rows(runner: Runner, success: np.ndarray, returns: np.ndarray) -> list[tuple]:
    """One evaluation's curve rows (seed, step, success, mean return), a row per seed."""
    return [(s, runner.step, float(sr), float(mr))
            for s, sr, mr in zip(runner.seeds, success, returns, strict=True)]
