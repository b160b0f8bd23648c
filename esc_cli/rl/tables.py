"""Shared tables of distinct views (finetune and diagnose), and er's pre-training data.

:class:`ViewTable` keeps each distinct 7x7x3 view once and gives it a row id; frozen
per-view features (phi_VAE(x), the 6 nearest prototypes Pi(x, a)) are computed once per
view in fixed blocks of :data:`FEATURE_BLOCK`, so a value never depends on which other views
were new at the same time. :class:`PretrainData` is er's read-only copy of the whole
pre-training dataset (the replay buffers are in :mod:`esc_cli.rl.replay`).
"""

from __future__ import annotations

import numpy as np
import torch

from esc_cli.base.artifacts import Artifact
from esc_cli.envs import status_from_view
from esc_cli.pretrain.domains import N_ACTIONS, VIEW
from esc_cli.rl.text import TextTable

FEATURE_BLOCK = 8  # views per frozen-network call: fixed, so values never depend on batching


# -- shared tables of distinct views -------------------------------------------------------
class ViewTable:
    """Distinct views -> row ids, with frozen per-view features computed once per view.

    ``features`` maps a name to a function (B, 7, 7, 3) uint8 tensor -> (B, ...) tensor,
    always called on FEATURE_BLOCK rows (zero-padded), so each view's value is the same
    whichever views it was computed with.
    """

    def __init__(self, features: dict | None = None, capacity: int = 4096):
        self.index: dict[bytes, int] = {}
        self.views = torch.zeros((capacity, VIEW, VIEW, 3), dtype=torch.uint8)  # (V, 7, 7, 3)
        self.feature_fns = features or {}
        self.values: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return len(self.index)

    def state(self) -> dict:
        n = len(self)
        return {"views": self.views[:n].clone(), "values": {k: v[:n].clone()
                                                            for k, v in self.values.items()}}

    def load_state(self, state: dict) -> None:
        """The table as saved: the same rows in the same order, features not recomputed."""
        views = state["views"]  # (V, 7, 7, 3) uint8
        self.views = torch.zeros((max(len(views), len(self.views)), *views.shape[1:]),
                                 dtype=torch.uint8)
        self.views[: len(views)] = views
        self.index = {view.numpy().tobytes(): i for i, view in enumerate(views)}
        self.values = {}
        for name, value in state["values"].items():
            self.values[name] = torch.zeros((len(self.views), *value.shape[1:]),
                                            dtype=value.dtype)
            self.values[name][: len(value)] = value

    def ids(self, views: np.ndarray) -> np.ndarray:
        """Row ids (B,) int64 of views (B, 7, 7, 3) uint8, adding (and featurising) new ones."""
        out = np.empty(len(views), dtype=np.int64)
        new: list[int] = []
        for i, view in enumerate(views):
            key = view.tobytes()
            row = self.index.get(key)
            if row is None:
                row = self.index[key] = len(self.index)
                new.append(row)
                if row >= len(self.views):
                    self.views = torch.cat([self.views, torch.zeros_like(self.views)])
                self.views[row] = torch.from_numpy(np.ascontiguousarray(view))
            out[i] = row
        if new:
            self._featurise(new)
        return out

    @torch.no_grad()
    def _featurise(self, rows: list[int]) -> None:
        for name, fn in self.feature_fns.items():
            for start in range(0, len(rows), FEATURE_BLOCK):
                block = rows[start:start + FEATURE_BLOCK]
                batch = torch.zeros((FEATURE_BLOCK, VIEW, VIEW, 3), dtype=torch.uint8)
                batch[: len(block)] = self.views[block]
                value = fn(batch)[: len(block)]  # (b, ...)
                table = self.values.get(name)
                if table is None:
                    table = torch.zeros((len(self.views), *value.shape[1:]), dtype=value.dtype)
                if len(table) < len(self.views):
                    grown = torch.zeros((len(self.views), *table.shape[1:]), dtype=table.dtype)
                    grown[: len(table)] = table
                    table = grown
                table[block] = value
                self.values[name] = table


def sf_projector(sf, projection):
    """Pi for every action: views (B, 7, 7, 3) -> nearest prototype index (B, 6), x alone."""

    def protos(views: torch.Tensor) -> torch.Tensor:
        psi = sf(views)  # (B, 6, d): psi(x, a) for each action, from the view x only
        index, _ = projection.nearest(psi.reshape(-1, psi.shape[-1]))  # (B * 6,)
        return index.reshape(len(views), N_ACTIONS)

    return protos


class PretrainData:
    """er: the whole pre-training dataset, shared read-only by every seed's replay.

    Reward 0 (the dataset is reward-free), terminated as stored (never true: episodes only
    time out). Its z is the task's own mission followed by the status read from the view's
    carried-object cell, i.e. the text the agent's text sensor would have produced there.

    Held compactly: a random walk sees the same views again and again, so the samples are
    kept as the dataset's distinct views ``views`` (V, 7, 7, 3) plus, per sample, two int32
    rows of it, the action and the terminal flag: 10 bytes a sample (plus 147 per distinct
    view) instead of the 294 of two raw views, so the paper's 150M samples fit in memory.
    The dataset is read chunk by chunk; nothing the size of the raw views is ever held.
    """

    READ_ROWS = 1 << 16  # rows read and deduplicated at a time

    def __init__(self, dataset: Artifact, mission: str, texts: TextTable | None):
        from esc_cli.base.data import iter_batches, open_dataset

        group = open_dataset(dataset)
        m = group["action"].shape[0]
        obs, next_obs = np.empty(m, np.int32), np.empty(m, np.int32)  # rows of self.views
        action, terminated = np.empty(m, np.uint8), np.empty(m, bool)
        index: dict[bytes, int] = {}  # a distinct view's bytes -> its row
        new_views: list[np.ndarray] = []  # (v, 147) uint8 blocks, in row order
        start = 0
        for rows in iter_batches(group, self.READ_ROWS,
                                 fields=("obs", "next_obs", "action", "terminated")):
            b = len(rows["action"])
            both = np.concatenate([rows["obs"], rows["next_obs"]]).reshape(2 * b, -1)
            ids, fresh = _distinct_rows(both, index)
            obs[start:start + b], next_obs[start:start + b] = ids[:b], ids[b:]
            action[start:start + b], terminated[start:start + b] = rows["action"], rows[
                "terminated"]
            new_views.append(fresh)
            start += b
        self.views = torch.from_numpy(
            np.concatenate(new_views).reshape(-1, VIEW, VIEW, 3))  # (V, 7, 7, 3) uint8
        self.obs, self.next_obs = torch.from_numpy(obs), torch.from_numpy(next_obs)  # (M,)
        self.action = torch.from_numpy(action)  # (M,) uint8
        self.terminated = torch.from_numpy(terminated)  # (M,) bool
        self.view_text = self._texts(self.views, mission, texts)  # (V,) int64 TextTable ids

    @staticmethod
    def _texts(views: torch.Tensor, mission: str, texts: TextTable | None) -> torch.Tensor:
        if texts is None:  # a method without the text sensor: no text to give
            return torch.zeros(len(views), dtype=torch.int64)
        carried = views[:, VIEW // 2, VIEW - 1, :2].numpy()  # (V, 2) object, colour
        codes, inverse = np.unique(carried, axis=0, return_inverse=True)
        strings = [f"{mission} {status_from_view(_cell_view(c))}" for c in codes]
        return torch.from_numpy(texts.ids(strings)[inverse.reshape(-1)])

    def __len__(self) -> int:
        return len(self.obs)

    def sample(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        """Samples ``rows`` (N, B): views (N, B, 7, 7, 3) and the rest (N, B)."""
        obs, next_obs = self.obs[rows].long(), self.next_obs[rows].long()
        return {"obs": self.views[obs], "next_obs": self.views[next_obs],
                "text": self.view_text[obs], "next_text": self.view_text[next_obs],
                "action": self.action[rows].long(),
                "terminated": self.terminated[rows].float()}


def _distinct_rows(rows: np.ndarray, index: dict[bytes, int]) -> tuple[np.ndarray, np.ndarray]:
    """Ids (n,) int32 of ``rows`` (n, w) uint8 in ``index`` (grown in place), and the rows
    seen for the first time, in id order (k, w). Duplicates are merged with one numpy sort
    first, so the Python dictionary sees each distinct row of the block once."""
    width = rows.shape[1]
    keys = np.ascontiguousarray(rows).view(f"V{width}").ravel()
    distinct, inverse = np.unique(keys, return_inverse=True)
    raw = distinct.tobytes()
    ids = np.empty(len(distinct), np.int32)
    fresh = []
    for i in range(len(distinct)):
        key = raw[i * width:(i + 1) * width]
        row = index.get(key)
        if row is None:
            row = index[key] = len(index)
            fresh.append(i)
        ids[i] = row
    new_rows = distinct[fresh].view(np.uint8).reshape(-1, width)
    return ids[inverse.reshape(-1)], new_rows


def _cell_view(code: np.ndarray) -> np.ndarray:
    view = np.zeros((VIEW, VIEW, 3), np.uint8)
    view[VIEW // 2, VIEW - 1, :2] = code
    return view
