"""Replay: N seeds' buffers as (N, capacity) tensors of view and text row ids, filled in
lockstep, with uncorrected n-step sums cut at an episode's end, and (for a return-regressing
V_proj) each row's discounted return-to-go once its episode has ended."""

from __future__ import annotations

import numpy as np
import torch


def returns_to_go(reward: np.ndarray, gamma: float, ended: np.ndarray | None = None
                  ) -> np.ndarray:
    """(T,) each step's discounted return to its episode's end, steps in episode order:
    G_t = r_t + gamma (1 - ended_t) G_{t+1}; without ``ended``, one episode ending at T."""
    out = np.empty(len(reward))
    running = 0.0
    for t in range(len(reward) - 1, -1, -1):  # back from the end
        alive = 1.0 if ended is None else 1.0 - ended[t]
        running = reward[t] + gamma * alive * running
        out[t] = running
    return out


class Replay:
    """N seeds' replay buffers as (N, capacity) tensors; all seeds fill in lockstep."""

    FIELDS = {"obs": torch.int64, "next_obs": torch.int64, "action": torch.int64,
              "reward": torch.float32, "terminated": torch.float32, "text": torch.int64,
              "next_text": torch.int64, "ended": torch.float32}
    # what an n-step transition takes from its last step (the rest from its first)
    LAST_STEP = ("next_obs", "next_text", "terminated")

    def __init__(self, n: int, capacity: int, returns: bool = False):
        self.n, self.capacity, self.size, self.pos = n, capacity, 0, 0
        self.data = {k: torch.zeros((n, capacity), dtype=t) for k, t in self.FIELDS.items()}
        # with ``returns``: each row's discounted return-to-go, known once its episode ended
        self.episode_steps = np.zeros(n, np.int64) if returns else None  # (N,) rows so far
        if returns:
            self.data["return_to_go"] = torch.zeros((n, capacity))
            self.data["return_known"] = torch.zeros((n, capacity))

    def add(self, **values: np.ndarray) -> None:  # each (N,)
        for k, v in values.items():
            self.data[k][:, self.pos] = torch.as_tensor(v, dtype=self.FIELDS[k])
        if self.episode_steps is not None:  # the row overwritten is not known until it ends
            self.data["return_known"][:, self.pos] = 0.0
            self.episode_steps += 1
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def close_episode(self, seed: int, gamma: float) -> None:
        """Seed ``seed``'s episode ended at the row just added: write each of its rows'
        discounted return-to-go sum_k gamma^k r_{t+k} (to the episode's end, terminated or
        timed out) and mark them known. Rows already overwritten (an episode longer than the
        buffer) are skipped."""
        length = int(min(self.episode_steps[seed], self.capacity))
        rows = (self.pos - length + torch.arange(length)) % self.capacity  # (L,) oldest first
        returns = returns_to_go(self.data["reward"][seed, rows].double().numpy(), gamma)
        self.data["return_to_go"][seed, rows] = torch.from_numpy(returns).float()
        self.data["return_known"][seed, rows] = 1.0
        self.episode_steps[seed] = 0

    def sample(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """rows (N, B) int64 in [0, size) -> each field (N, B)."""
        return {k: v.gather(1, rows) for k, v in self.data.items()}

    def sample_n_step(self, rows: torch.Tensor, n: int, gamma: float) -> dict[str, torch.Tensor]:
        """Uncorrected n-step transitions starting at ``rows`` (N, B): each field as
        :meth:`sample`, with ``reward`` = sum_{k<K} gamma^k r_{t+k} and ``discount`` =
        gamma^K (N, B), where K <= n stops at the first step whose episode ended
        (terminated or timed out: that step is summed, nothing after it) or at the newest
        step stored. ``next_obs``, ``next_text`` and ``terminated`` are the K-th step's, so
        a termination does not bootstrap and a time-out bootstraps from its last view."""
        first = self.sample(rows)
        ahead = (self.pos - 1 - rows) % self.capacity  # (N, B) steps stored after each row
        reward = torch.zeros(rows.shape)
        discount = torch.ones(rows.shape)  # gamma^k before step k
        alive = torch.ones(rows.shape, dtype=torch.bool)  # the window has not ended yet
        last = rows.clone()
        for k in range(n):
            index = (rows + k) % self.capacity
            take = alive & (k <= ahead)  # (N, B): step k is part of the window
            reward = torch.where(take, reward + discount * self.data["reward"].gather(1, index),
                                 reward)
            discount = torch.where(take, discount * gamma, discount)
            last = torch.where(take, index, last)
            alive = take & (self.data["ended"].gather(1, index) == 0)
        out = {**first, "reward": reward, "discount": discount}
        out.update({k: self.data[k].gather(1, last) for k in self.LAST_STEP})
        return out

    def state(self) -> dict:
        return {"data": self.data, "size": self.size, "pos": self.pos,
                "episode_steps": self.episode_steps}

    def load_state(self, state: dict) -> None:
        self.data, self.size, self.pos = dict(state["data"]), state["size"], state["pos"]
        self.episode_steps = state.get("episode_steps")
        if "ended" not in self.data:  # a checkpoint from before n-step returns
            self.data["ended"] = torch.zeros_like(self.data["reward"])


