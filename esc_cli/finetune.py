"""`esc finetune`: downstream DQN runs, many seeds side by side (Sec. 3.3, Sec. 5, App. A.2).

Methods (``--method``): ``dqn-embodied`` (Algorithm 2), ``dqn`` on [x, z], ``er`` (DQN whose
replay also holds the whole pre-training dataset), ``dqn-vae`` (DQN on [phi_VAE(x), z],
VAE frozen) and ``dqn-no-text`` (DQN on x alone).

N seeds train in one process, CleanRL-style, as one loop over a vector of N envs: one
forward picks every seed's action, one batched update trains every seed's networks
(:mod:`esc_cli.qnets`), replay buffers are (N, capacity) tensors. Each seed keeps its own
weights, buffer, exploration and env seeds, so its curve is the same alone or among others.

Views are stored once in a shared :class:`ViewTable` (distinct 7x7x3 views -> row id) and
buffers hold row ids. Frozen per-view features (phi_VAE(x), and the 6 nearest prototypes
Pi(x, a) of dqn-embodied) are computed once per distinct view, in fixed blocks of 8 views,
so a value never depends on which other views were new at the same step; likewise each
distinct text is embedded once (:class:`esc_cli.text.TextTable`).

After each evaluation the whole run state is checkpointed (:meth:`Runner.checkpoint`), so
``resume`` continues an interrupted run exactly.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from esc_cli.agents import Agent
from esc_cli.artifacts import Artifact, ArtifactWriter, EscError, input_paths, open_artifact
from esc_cli.bonus import CountBonus
from esc_cli.console import console, progress
from esc_cli.domains import N_ACTIONS, VIEW
from esc_cli.evaluation import env_seed, eval_steps, random_curve_rows, score_episodes
from esc_cli.hyper import (  # noqa: F401 - re-exported: ft.make_hyper, ft.DQNHyper, ...
    HYPER,
    V_INPUTS,
    DQNHyper,
    DQNNoTextHyper,
    DQNVAEHyper,
    EmbodiedHyper,
    ERHyper,
    epsilon,
    hyper_config,
    linear_schedule,
    make_hyper,
    needs_counts_set,
)
from esc_cli.networks import torch_threads
from esc_cli.qnets import PRECISIONS
from esc_cli.runlog import RunLog
from esc_cli.tables import PretrainData, Replay, ViewTable, sf_projector
from esc_cli.tasks import TaskEnv, TaskSpec, resolve_task
from esc_cli.tblog import ScalarLog
from esc_cli.text import TEXT_DIM, TextTable
from esc_cli.vae import save_checkpoint

METHODS = ("dqn-embodied", "dqn", "er", "dqn-vae", "dqn-no-text")  # the paper's five
RANDOM = "random"  # the uniform policy: the floor every report shows
KNOWN_METHODS = (*METHODS, RANDOM)
NEEDS_SET = ("dqn-embodied", "er", "dqn-vae")
CURVE_COLUMNS = ("seed", "step", "success_rate", "mean_return")
CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class FinetuneConfig:
    task: str
    method: str
    seeds: int = 1
    steps: int = 150_000
    eval_every: int = 10_000
    eval_episodes: int = 50
    seed: int = 0
    room_size: int | None = None
    boxes: int | None = None
    max_episode_steps: int | None = None
    hyper: dict = field(default_factory=dict)  # overrides of the method's defaults
    precision: str = "fp32"  # the networks' matmuls: fp32, or bf16 (esc_cli.qnets)
    # the evaluation policy's epsilon: 0 is DESIGN.md's greedy evaluation; a tuple scores
    # several policies in the same rounds, the first into curves.csv, each other into
    # curves-eps<e>.csv (curves_file)
    eval_epsilon: float | tuple[float, ...] = 0.0
    # the --protocol name the options were expanded from: recorded in the manifest's
    # runtime, not in the config (the id follows the values, not the name)
    protocol: str | None = None

    @property
    def eval_epsilons(self) -> tuple[float, ...]:
        eps = self.eval_epsilon
        return tuple(float(e) for e in eps) if isinstance(eps, tuple | list) else (float(eps),)

    def validate(self) -> None:
        if self.method not in KNOWN_METHODS:
            raise EscError(f"--method {self.method}: unknown; known methods: "
                           f"{', '.join(KNOWN_METHODS)}")
        if self.precision not in PRECISIONS:
            raise EscError(f"--precision {self.precision}: unknown; choose one of "
                           f"{', '.join(PRECISIONS)}")
        for name in ("seeds", "steps", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: "
                               "must be at least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")
        for eps in self.eval_epsilons:
            if not (math.isfinite(eps) and 0.0 <= eps <= 1.0):
                raise EscError(f"--eval-epsilon {eps:g}: must be a probability in 0..1 "
                               "(0: greedy)")
        if len(set(self.eval_epsilons)) != len(self.eval_epsilons):
            raise EscError(f"--eval-epsilon {','.join(f'{e:g}' for e in self.eval_epsilons)}"
                           ": each epsilon once")


def curves_file(eps: float, primary: float) -> str:
    """The file of the curve scored at ``eps`` in a run whose first epsilon is ``primary``."""
    return "curves.csv" if eps == primary else f"curves-eps{eps:g}.csv"


# -- pre-trained pieces --------------------------------------------------------------------
@dataclass
class Pretrained:
    """The inputs a method needs, opened from ``--set`` through the manifests' lineage."""

    inputs: dict[str, Artifact] = field(default_factory=dict)
    vae: torch.nn.Module | None = None
    sf: torch.nn.Module | None = None
    projection: object | None = None  # esc_cli.projection.Projection
    dataset: Artifact | None = None


def open_pretrained(method: str, set_path: Path | None, hyper=None) -> Pretrained:
    """Check and open what ``method`` (with ``hyper``) needs; EscError (nothing written) on
    any problem. A count bonus over prototypes (or as many random groups) needs the set's
    sf and prototypes whatever the method."""
    counts = needs_counts_set(hyper)
    if method not in NEEDS_SET and not counts:
        return Pretrained()
    if set_path is None and method not in NEEDS_SET:
        raise EscError(f"--hp bonus_over={hyper.bonus_over} needs --set: the set whose "
                       "prototypes the bonus counts over (bonus_over=view needs none)")
    if set_path is None:
        raise EscError(f"--method {method} needs --set: the path of a set artifact "
                       "(esc build-set); the sf, vae and dataset are found through it")
    set_art = open_artifact(set_path, kind="set")
    sf_art = set_art.input_artifact("sf")
    dataset_ref = sf_art.inputs.get("dataset")
    if method != "er" and dataset_ref and not input_paths(sf_art.path, dataset_ref):
        console.print(f"[yellow]note:[/yellow] the set's dataset ({dataset_ref['id'][:12]}) is "
                      f"not here; {method} does not need it (er does)", highlight=False,
                      soft_wrap=True)
    if method == "dqn-embodied" or counts:
        from esc_cli.embodied_set import load_set
        from esc_cli.projection import Projection
        from esc_cli.sf import load_sf

        prototypes, _ = load_set(set_art)
        sf = load_sf(sf_art, "cpu").eval()
        projection = Projection(torch.as_tensor(prototypes, dtype=torch.float32))
        pieces = Pretrained({"set": set_art, "sf": sf_art}, sf=sf, projection=projection)
        if method not in NEEDS_SET or method == "dqn-embodied":
            return pieces
        other = open_pretrained(method, set_path)  # er's dataset, dqn-vae's vae, besides
        return Pretrained({**other.inputs, **pieces.inputs}, vae=other.vae, sf=sf,
                          projection=projection, dataset=other.dataset)
    if method == "dqn-vae":
        from esc_cli.vae import load_vae

        vae_art = sf_art.input_artifact("vae")
        return Pretrained({"vae": vae_art}, vae=load_vae(vae_art, "cpu").eval())
    dataset = sf_art.input_artifact("dataset")  # er
    return Pretrained({"dataset": dataset}, dataset=dataset)


# -- the side-by-side run ----------------------------------------------------------------
def seed_rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


class Runner:
    """Everything one side-by-side run holds: envs, tables, replay, agent; step by step."""

    def __init__(self, config: FinetuneConfig, spec: TaskSpec, hyper: DQNHyper,
                 pretrained: Pretrained):
        self.config, self.spec, self.hyper = config, spec, hyper
        self.seeds = [config.seed + i for i in range(config.seeds)]
        n = len(self.seeds)
        method = config.method
        features = {}
        if method == "dqn-vae":
            features["phi"] = pretrained.vae.encode_mean
        if method == "dqn-embodied" and hyper.v_input == "psi":
            features["psi"] = pretrained.sf  # (B, 6, d): V_proj's input is psi itself
        elif method == "dqn-embodied":
            features["protos"] = sf_projector(pretrained.sf, pretrained.projection)
        if needs_counts_set(hyper) and hyper.bonus_over == "prototype":
            features["protos"] = sf_projector(pretrained.sf, pretrained.projection)
        self.bonus = None
        if hyper.bonus > 0:  # a variant of ours: the count bonus (esc_cli.bonus)
            groups = (len(pretrained.projection.prototypes) if needs_counts_set(hyper)
                      else None)
            self.bonus = CountBonus(hyper, self.seeds, groups)
        self.views = ViewTable(features)
        self.texts = None if method == "dqn-no-text" else TextTable()
        self.envs = [TaskEnv(spec) for _ in range(n)]
        self.pretrain = None
        if method == "er":
            mission = self.envs[0].reset(seed=0)[1].rsplit(" and I have ", 1)[0]
            self.pretrain = PretrainData(pretrained.dataset, mission, self.texts)
        self.views.ids(np.zeros((1, VIEW, VIEW, 3), np.uint8))  # featurise once: sizes known
        self.agent = Agent(method, hyper, self.seeds, self.views, self.texts, pretrained,
                           config.precision)
        self.replay = Replay(n, min(hyper.buffer_size, config.steps))
        # each seed's own streams: exploration coins and random actions, replay sampling
        explore_rngs = [seed_rng(s, 1) for s in self.seeds]
        self.coin = np.stack([r.random(config.steps) for r in explore_rngs])  # (N, steps)
        self.random_action = np.stack([r.integers(0, N_ACTIONS, config.steps)
                                       for r in explore_rngs])  # (N, steps)
        self.sample_rngs = [seed_rng(s, 2) for s in self.seeds]
        first = [env.reset(seed=env_seed(s, 3)) for env, s in zip(self.envs, self.seeds,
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
        q = self.agent.q(self.agent.inputs(None, obs_ids, text_ids))  # (N, 1, 6)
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
        if self.bonus is not None:  # training reward only: evaluation never sees it
            rewards = rewards + self.bonus_rewards(actions)
        self.ended_bonus = []
        self.replay.add(obs=self.obs_ids, next_obs=self.views.ids(next_obs), action=actions,
                        reward=rewards, terminated=terminated, text=self.text_ids,
                        next_text=self._text_ids(next_text), ended=ended)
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
        """One batch (N, B) per seed from its own replay (er: plus the whole dataset)."""
        h, replay, agent = self.hyper, self.replay, self.agent
        total = replay.size + (len(self.pretrain) if self.pretrain is not None else 0)
        rows = torch.from_numpy(np.stack([r.integers(0, total, h.batch_size)
                                          for r in self.sample_rngs]))  # (N, B)
        if self.pretrain is None:
            b = self._own(rows)
            batch = {"input": agent.inputs(None, b["obs"], b["text"]),
                     "next_input": agent.inputs(None, b["next_obs"], b["next_text"])}
            if self.config.method == "dqn-embodied":
                batch["protos"] = self.v_keys(b["obs"]).gather(
                    -1, b["action"][..., None]).squeeze(-1)  # (N, B)
                batch["next_protos"] = self.v_keys(b["next_obs"])  # (N, B, 6)
                if self.hyper.v_role == "shaping":  # Phi(x) needs all 6 pairs of x
                    batch["protos_all"] = self.v_keys(b["obs"])  # (N, B, 6)
            if "discount" in b:
                batch["discount"] = b["discount"]
            return {**batch, "reward": b["reward"], "terminated": b["terminated"],
                    "action": b["action"]}
        return self._sample_er(rows)

    def _own(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """The seeds' own transitions at ``rows`` (N, B): one-step, or with ``n_step`` > 1
        the n-step sums and their discounts (:meth:`Replay.sample_n_step`)."""
        if self.hyper.n_step == 1:
            return self.replay.sample(rows)
        return self.replay.sample_n_step(rows, self.hyper.n_step, self.hyper.gamma)

    def v_keys(self, rows: torch.Tensor) -> torch.Tensor:
        """Keys (..., 6) into :meth:`Agent.v_vectors` of view rows (...) for each action: the
        prototype index of Pi(x, a), or with ``v_input=psi`` the psi table's row x * 6 + a."""
        if self.hyper.v_input == "psi":
            return rows[..., None] * N_ACTIONS + torch.arange(N_ACTIONS)
        return self.views.values["protos"][rows]

    def _sample_er(self, rows: torch.Tensor) -> dict:
        pre, replay, agent = self.pretrain, self.replay, self.agent
        m = len(pre)
        from_pre = rows < m  # (N, B): rows [0, m) are the dataset's, the rest the seed's own
        own = self._own((rows - m).clamp(0, max(replay.size - 1, 0)))
        dataset = pre.sample(rows.clamp(max=m - 1))
        mask5 = from_pre[..., None, None, None]

        def pick(pre_value, own_value):
            return torch.where(from_pre, pre_value, own_value)

        obs = torch.where(mask5, dataset["obs"], self.views.views[own["obs"]])
        next_obs = torch.where(mask5, dataset["next_obs"], self.views.views[own["next_obs"]])
        text = pick(dataset["text"], own["text"])
        next_text = pick(dataset["next_text"], own["next_text"])
        batch = {"input": agent.inputs(obs, None, text),
                 "next_input": agent.inputs(next_obs, None, next_text),
                 "reward": pick(torch.zeros(()), own["reward"]),
                 "terminated": pick(dataset["terminated"], own["terminated"]),
                 "action": pick(dataset["action"], own["action"])}
        if "discount" in own:  # the dataset's samples stay one-step (their reward is 0)
            batch["discount"] = pick(torch.full((), self.hyper.gamma), own["discount"])
        return batch

    @torch.no_grad()
    def evaluate(self, round_: int, eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Success rate and mean return (N,) over each seed's K fresh episodes of the round,
        greedy or epsilon-greedy at ``eps`` (:func:`esc_cli.evaluation.score_episodes`)."""
        n, k = len(self.seeds), self.config.eval_episodes

        def greedy(views: np.ndarray, texts: list[str]) -> np.ndarray:
            obs_ids = torch.from_numpy(self.views.ids(views.reshape(-1, VIEW, VIEW, 3)))
            text_ids = torch.from_numpy(self._text_ids(texts))
            inputs = self.agent.inputs(None, obs_ids.view(n, k), text_ids.view(n, k))
            return self.agent.q(inputs).argmax(-1).numpy()  # (N, K)

        return score_episodes(self.seeds, self.eval_envs, round_, eps, greedy)


def run_config(config: FinetuneConfig, spec: TaskSpec, hyper: DQNHyper) -> dict:
    """The manifest config: every option, defaults resolved (hashed into the run's id).

    ``random`` records no evaluation epsilon: the uniform policy is the same at any."""
    if config.method == RANDOM:
        return {"method": RANDOM, "task": config.task, "task_params": spec.params(),
                "seeds": config.seeds, "seed": config.seed, "steps": config.steps,
                "eval_every": config.eval_every, "eval_episodes": config.eval_episodes}
    return {
        "method": config.method,
        "task": config.task,
        "task_params": spec.params(),
        "text_dim": 0 if config.method == "dqn-no-text" else TEXT_DIM,
        "seeds": config.seeds,
        "seed": config.seed,
        "steps": config.steps,
        "eval_every": config.eval_every,
        "eval_episodes": config.eval_episodes,
        "precision": config.precision,
        "hyper": hyper_config(hyper),
        # absent means 0 (greedy), so the runs made before the option keep their ids
        **eval_epsilon_config(config.eval_epsilons),
    }


def eval_epsilon_config(epsilons: tuple[float, ...]) -> dict:
    """The run config's ``eval_epsilon``: absent for greedy alone, so the runs made before
    the option keep their ids; one number for one epsilon; a list for several."""
    if epsilons == (0.0,):
        return {}
    return {"eval_epsilon": epsilons[0] if len(epsilons) == 1 else list(epsilons)}


def train(runner: Runner, on_eval=None, on_step=None, on_checkpoint=None
          ) -> tuple[list[tuple], dict]:
    """The CleanRL-style loop over all seeds at once, from ``runner.step`` on; returns the
    curve rows and metrics. ``on_eval(step, success, returns)`` hears each evaluation
    ((N,) arrays), ``on_step(step, losses)`` every step; ``on_checkpoint()`` is called after
    each evaluation but the last (the moment a checkpoint is worth taking)."""
    config, hyper, agent = runner.config, runner.hyper, runner.agent
    evals = set(eval_steps(config.steps, config.eval_every))
    resumed_from = runner.step
    t0 = time.perf_counter()
    eval_seconds = 0.0
    for global_step in range(runner.step, config.steps):
        actions = runner.act(global_step)
        runner.env_step(actions)
        if global_step >= hyper.learning_starts and global_step % hyper.train_frequency == 0:
            runner.losses = agent.update(runner.sample(), global_step)
        if global_step % hyper.target_network_frequency == 0:
            agent.sync_targets()
        runner.step = global_step + 1
        if runner.step in evals:
            e0 = time.perf_counter()
            round_ = len(runner.rows) // len(runner.seeds)
            primary, *others = config.eval_epsilons
            for eps in others:
                runner.extra_rows[eps] += curve_rows(runner, *runner.evaluate(round_, eps))
            success, returns = runner.evaluate(round_, primary)
            eval_seconds += time.perf_counter() - e0
            runner.eval_seconds += time.perf_counter() - e0
            runner.rows += curve_rows(runner, success, returns)
            if on_eval is not None:
                on_eval(runner.step, success, returns)
            if on_checkpoint is not None and runner.step < config.steps:
                on_checkpoint()
        if on_step is not None:
            on_step(runner.step, runner.losses)
    seconds = time.perf_counter() - t0
    env_steps = (config.steps - resumed_from) * config.seeds
    metrics = {
        "seconds": round(seconds, 3),
        "eval_seconds": round(eval_seconds, 3),
        "env_steps": env_steps,
        "env_steps_per_s": round(env_steps / max(seconds - eval_seconds, 1e-9), 1),
        "steps_resumed_from": resumed_from,
        "distinct_views": len(runner.views),
        "distinct_texts": len(runner.texts) if runner.texts is not None else 0,
        **({"pretrain_samples": len(runner.pretrain),
            "pretrain_distinct_views": len(runner.pretrain.views)}
           if runner.pretrain is not None else {}),
        **{f"final_{k}": round(v, 6) for k, v in runner.losses.items()},
    }
    return runner.rows, metrics


def curve_rows(runner: Runner, success: np.ndarray, returns: np.ndarray) -> list[tuple]:
    """One evaluation's curve rows (seed, step, success, mean return), a row per seed."""
    return [(s, runner.step, float(sr), float(mr))
            for s, sr, mr in zip(runner.seeds, success, returns, strict=True)]


def write_curves(path: Path, rows: list[tuple]) -> None:
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(CURVE_COLUMNS)
        for seed, step, success, mean_return in sorted(rows, key=lambda r: (r[0], r[1])):
            writer.writerow([seed, step, f"{success:.6g}", f"{mean_return:.6g}"])


def read_curves(path: Path) -> list[tuple]:
    """A ``curves.csv`` back as rows (seed, step, success_rate, mean_return)."""
    with path.open(newline="") as file:
        return [(int(r["seed"]), int(r["step"]), float(r["success_rate"]),
                 float(r["mean_return"])) for r in csv.DictReader(file)]


def finetune(config: FinetuneConfig, set_path: Path | None = None, out: Path | None = None,
             force: bool = False, quiet: bool = False, threads: int = 1, resume: bool = False,
             on_progress=None, tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the run artifact and whether it already existed (skipped).

    A checkpoint (:meth:`Runner.checkpoint`) is written into the partial directory after
    every evaluation but the last; ``resume`` continues an interrupted run from it, with
    the same numbers as a run never interrupted. Without one, an interrupt leaves nothing.

    ``on_progress(step, status)``, if given, hears what the progress bar shows (the
    pipeline uses it to show runs trained in other processes).

    ``threads``: torch intra-op threads while training. One by default: the networks are
    small, so a second thread buys little and, on a busy machine, its spin-waits can slow
    a run down many times over.

    ``tensorboard``: write TensorBoard event files into the run (not part of its id).
    """
    if threads < 1:
        raise EscError(f"--threads {threads}: must be at least 1")
    spec, hyper, pretrained, writer = prepare_run(config, set_path, out, force,
                                                  {"device": "cpu", "threads": threads,
                                                   "tensorboard": tensorboard})
    if (existing := writer.existing()) is not None:
        return existing, True
    if config.method == RANDOM:
        return _run_random(config, spec, writer, quiet), False
    with torch_threads(threads):
        return _run(config, spec, hyper, pretrained, writer, quiet, resume, on_progress,
                    tensorboard)


def _run_random(config: FinetuneConfig, spec: TaskSpec, writer: ArtifactWriter,
                quiet: bool) -> Artifact:
    """``random``: the uniform policy scored in the rounds of a ``--steps`` run (no training,
    no network, no checkpoint: it takes minutes)."""
    seeds = [config.seed + i for i in range(config.seeds)]
    writer.begin()
    t0 = time.perf_counter()
    try:
        with progress(quiet) as bar:
            task = bar.add_task("finetune random", total=config.steps,
                                status=f"{config.seeds} seeds, uniform over the 6 actions")

            def on_eval(step: int, success: np.ndarray) -> None:
                bar.update(task, completed=step, status=f"success {np.mean(success):.2f}")

            rows = random_curve_rows(spec, seeds, config.steps, config.eval_every,
                                     config.eval_episodes, on_eval)
    except BaseException:
        writer.abandon()
        raise
    seconds = time.perf_counter() - t0
    metrics = {"seconds": round(seconds, 3), "eval_seconds": round(seconds, 3),
               "env_steps": 0}
    return commit_run(writer, rows, None, seeds, metrics)


def prepare_run(config: FinetuneConfig, set_path: Path | None, out: Path | None, force: bool,
                runtime: dict) -> tuple[TaskSpec, DQNHyper, Pretrained, ArtifactWriter]:
    """Check the config, open the pre-trained inputs, and make the run's writer (its id)."""
    config.validate()
    spec = resolve_task(config.task, config.room_size, config.boxes, config.max_episode_steps)
    hyper = make_hyper(config.method, config.hyper)
    if config.method == RANDOM and set_path is not None:
        console.print(f"[yellow]note:[/yellow] --method random has no network: it ignores "
                      f"--set {set_path}", highlight=False, soft_wrap=True)
        set_path = None
    pretrained = open_pretrained(config.method, set_path, hyper)
    if config.protocol is not None:
        runtime = {**runtime, "protocol": config.protocol}
    writer = ArtifactWriter("run", run_config(config, spec, hyper), inputs=pretrained.inputs,
                            out=out, force=force, runtime=runtime)
    return spec, hyper, pretrained, writer


def commit_run(writer: ArtifactWriter, rows: list[tuple], weights: dict[str, torch.Tensor],
               seeds: list[int], metrics: dict, extra_rows: dict | None = None) -> Artifact:
    """Write ``curves.csv`` (and each further epsilon's ``curves-eps<e>.csv``) and, unless
    ``weights`` is None (``random`` has none), ``model.safetensors`` into the partial
    directory, then the manifest: the run is complete."""
    partial, config = writer.partial, writer.config
    epsilons = run_epsilons(config)
    curves = {epsilons[0]: rows, **(extra_rows or {})}
    writer.shapes, writer.dtypes = {}, {}
    for eps, eps_rows in curves.items():
        name = curves_file(eps, epsilons[0])
        write_curves(partial / name, eps_rows)
        writer.shapes[name] = [len(eps_rows), len(CURVE_COLUMNS)]
        writer.dtypes[name] = "csv"
    if weights is not None:
        save_file(weights, str(partial / "model.safetensors"),
                  metadata={"seeds": ",".join(map(str, seeds)), "method": config["method"]})
        writer.shapes |= {k: list(v.shape) for k, v in weights.items()}
        writer.dtypes |= {k: str(v.dtype).removeprefix("torch.") for k, v in weights.items()}
    final = {s: sr for s, step, sr, _ in rows if step == config["steps"]}
    metrics["final_success_mean"] = round(float(np.mean(list(final.values()))), 6)
    for eps, eps_rows in (extra_rows or {}).items():
        final = [sr for _, step, sr, _ in eps_rows if step == config["steps"]]
        metrics[f"final_success_mean_eps{eps:g}"] = round(float(np.mean(final)), 6)
    writer.metrics = metrics
    return writer.commit()


def run_epsilons(config: dict) -> tuple[float, ...]:
    """The evaluation epsilons a run config records, the curves.csv one first."""
    eps = config.get("eval_epsilon", 0.0)
    return tuple(float(e) for e in eps) if isinstance(eps, list) else (float(eps),)


def _run(config: FinetuneConfig, spec: TaskSpec, hyper: DQNHyper, pretrained: Pretrained,
         writer: ArtifactWriter, quiet: bool, resume: bool, on_progress=None,
         tensorboard: bool = True) -> tuple[Artifact, bool]:
    runner = Runner(config, spec, hyper, pretrained)
    can_resume = resume and writer.resumable() and not writer.force
    partial = writer.begin()
    checkpoint = partial / CHECKPOINT
    if can_resume and checkpoint.is_file():
        runner.restore(torch.load(checkpoint, weights_only=False))
    else:
        checkpoint.unlink(missing_ok=True)  # a stale one must not be resumed later
    log = ScalarLog(partial, tensorboard, resume_step=runner.step)
    run_log = RunLog(runner, log)
    try:
        with log, progress(quiet) as bar:
            resumed = f", resumed at step {runner.step}" if runner.step else ""
            task = bar.add_task(f"finetune {config.method}", total=config.steps,
                                completed=runner.step, status=f"{config.seeds} seeds{resumed}")
            latest = {"success": float(np.mean([r[2] for r in runner.rows[-config.seeds:]]))
                      if runner.rows else None}

            def on_eval(step, success, returns):
                latest["success"] = float(np.mean(success))
                run_log.on_eval(step, success, returns)

            def on_step(step, losses):
                run_log.on_step(step, losses)
                if step % 200 == 0 or step == config.steps:
                    sr = latest["success"]
                    text = f"success {sr:.2f}" if sr is not None else "success -"
                    if "q_loss" in losses:
                        text += f"  q_loss {losses['q_loss']:.4f}"
                    bar.update(task, completed=step, status=text)
                    if on_progress is not None:
                        on_progress(step, text)

            rows, metrics = train(runner, on_eval, on_step, on_checkpoint=lambda: save_checkpoint(
                checkpoint, runner.checkpoint()))
        weights = runner.agent.weights()
    except BaseException:
        if not checkpoint.is_file():
            writer.abandon()  # nothing worth resuming: leave nothing
        raise  # a checkpoint stays in the partial directory for --resume
    checkpoint.unlink(missing_ok=True)
    return commit_run(writer, rows, weights, runner.seeds, metrics, runner.extra_rows), False
