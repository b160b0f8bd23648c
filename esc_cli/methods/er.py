"""``er``: experience replay over the pre-training data (the paper's baseline): DQN whose
batches draw uniformly from the union of the whole reward-free dataset and the seed's own
transitions. A dataset sample has reward 0 and is one-step; its text is the task's mission
with the status its view shows (:class:`esc_cli.rl.tables.PretrainData`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from esc_cli.methods.core import Setup
from esc_cli.methods.dqn import DQN, DQNHyper
from esc_cli.rl.replay import Replay
from esc_cli.rl.tables import PretrainData


@dataclass(frozen=True)
class ERHyper(DQNHyper):
    """``er``: DQN sampling uniformly from its own transitions plus the whole dataset."""


class ER(DQN):
    name = "er"
    rate = 1020
    in_paper = True
    Hyper = ERHyper
    needs = ("dataset",)
    cite = "Jin, Zhang & Luo (the paper's experience-replay baseline)"
    summary = "DQN replaying the whole pre-training dataset beside its own transitions"

    def __init__(self, hyper: ERHyper, setup: Setup):
        super().__init__(hyper, setup)
        self.pretrain = (self.prior.data if self.prior is not None else
                         PretrainData(setup.pretrained.dataset, setup.mission, setup.texts))

    def sample(self, replay: Replay, rngs: list[np.random.Generator]) -> dict:
        """One batch (N, B) per seed: rows [0, m) are the dataset's, the rest the seed's own
        (with ``prior_ratio`` above 0, that fixed share instead: DQN's mix)."""
        if self.prior is not None:
            return super().sample(replay, rngs)
        pre, m = self.pretrain, len(self.pretrain)
        rows = torch.from_numpy(np.stack([r.integers(0, replay.size + m, self.hyper.batch_size)
                                          for r in rngs]))  # (N, B)
        from_pre = rows < m
        own = self.transitions(replay, (rows - m).clamp(0, max(replay.size - 1, 0)))
        dataset = pre.sample(rows.clamp(max=m - 1))
        mask5 = from_pre[..., None, None, None]

        def pick(pre_value, own_value):
            return torch.where(from_pre, pre_value, own_value)

        obs = torch.where(mask5, dataset["obs"], self.views.views[own["obs"]])
        next_obs = torch.where(mask5, dataset["next_obs"], self.views.views[own["next_obs"]])
        batch = {"input": self.inputs(obs, None, pick(dataset["text"], own["text"])),
                 "next_input": self.inputs(next_obs, None,
                                           pick(dataset["next_text"], own["next_text"])),
                 "reward": pick(torch.zeros(()), own["reward"]),
                 "terminated": pick(dataset["terminated"], own["terminated"]),
                 "action": pick(dataset["action"], own["action"])}
        if "discount" in own:  # the dataset's samples stay one-step (their reward is 0)
            batch["discount"] = pick(torch.full((), self.hyper.gamma), own["discount"])
        return batch

    def metrics(self) -> dict:
        return {"pretrain_samples": len(self.pretrain),
                "pretrain_distinct_views": len(self.pretrain.views)}
