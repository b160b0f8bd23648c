"""Forward-backward representations (Touati & Ollivier, NeurIPS 2021; Touati, Rapin &
Ollivier, ICLR 2023), discrete actions, as ``facebookresearch/controllable_agent``'s
``discrete_fb`` learns them, with the value-conservative penalty of VC-FB (Jeen, Bewley &
Cullen, NeurIPS 2024) as an option.

F(x, a, z) in R^d (two heads, F1 and F2) and B(x') in R^d (scaled to norm sqrt(d)) model
the successor measure of the policy pi_z greedy on Q_z(x, a) = F(x, a, z)^T z:

    M^{pi_z}(x, a, dx') ~ F(x, a, z)^T B(x') rho(dx')

where rho is the data's distribution of x'. One step on a batch (x_i, a_i, x'_i), with z
drawn half from the sphere of radius sqrt(d), half from B of the batch's views:

    target  M-_ij = min_k F-_k(x'_i, a*_i, z_i)^T B-(x'_j),  a* = argmax min_k F-_k(x', ., z)^T z
    L_FB    = sum_k 1/2 mean_{i!=j} (F_k(x_i, a_i, z_i)^T B(x'_j) - gamma (1 - d_i) M-_ij)^2
                    - mean_i F_k(x_i, a_i, z_i)^T B(x'_i)
    L_ortho = mean_{i!=j} (B_i^T B_j)^2 - 2 mean_i B_i^T B_i        (B's covariance -> I)
    L_VC    = alpha sum_k mean_i (logsumexp_a Q_k(x_i, a, z_i) - Q_k(x_i, a_i, z_i))

The targets F- and B- follow by Polyak averaging. A task's z is inferred from reward
samples: z = sqrt(d) normalize(sum_i r_i B(x'_i)). The networks take feature vectors, so the
same code learns from MiniGrid views (their one-hot codes) and from a hand-built chain.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F


def trunk(inputs: int, hidden: int) -> list[nn.Module]:
    """Linear, LayerNorm, tanh: the first layer of controllable_agent's maps."""
    return [nn.Linear(inputs, hidden), nn.LayerNorm(hidden), nn.Tanh()]


class ForwardMap(nn.Module):
    """F(x, a, z): features (B, n) and z (B, d) -> two heads (B, A, d) each."""

    def __init__(self, obs_dim: int, n_actions: int, z_dim: int, hidden: int):
        super().__init__()
        self.n_actions, self.z_dim = n_actions, z_dim
        self.body = nn.Sequential(*trunk(obs_dim + z_dim, hidden), nn.Linear(hidden, hidden),
                                  nn.ReLU())
        self.heads = nn.ModuleList(
            nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, n_actions * z_dim)) for _ in range(2))

    def forward(self, obs: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(torch.cat([obs, z], dim=-1))
        f1, f2 = (head(h).view(*h.shape[:-1], self.n_actions, self.z_dim) for head in self.heads)
        return f1, f2


class BackwardMap(nn.Module):
    """B(x'): features (B, n) -> (B, d), each of norm sqrt(d)."""

    def __init__(self, obs_dim: int, z_dim: int, hidden: int):
        super().__init__()
        self.z_dim = z_dim
        self.net = nn.Sequential(*trunk(obs_dim, hidden), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, z_dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return math.sqrt(self.z_dim) * F.normalize(self.net(obs), dim=-1)


class FB(nn.Module):
    """F and B together (one state dict: what an fb artifact keeps)."""

    def __init__(self, obs_dim: int, n_actions: int, z_dim: int, hidden: int,
                 backward_hidden: int):
        super().__init__()
        self.z_dim = z_dim
        self.forward_map = ForwardMap(obs_dim, n_actions, z_dim, hidden)
        self.backward_map = BackwardMap(obs_dim, z_dim, backward_hidden)

    def q(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Q_z(x, .) = min_k F_k(x, ., z)^T z: (B, n), (B, d) -> (B, A)."""
        f1, f2 = self.forward_map(obs, z)
        return torch.minimum(torch.einsum("bad,bd->ba", f1, z), torch.einsum("bad,bd->ba", f2, z))


class FoldedQ:
    """Q_z(x, .) of frozen maps for one fixed z, with z folded in: F's first layer on [x, z]
    is W_x x + (W_z z + b), and x a one-hot code, so W_x x is a sum of the rows its ones
    pick (``positions``: :func:`esc_cli.pretrain.networks.one_hot_positions`); each head's
    last layer contracted with z gives (hidden, A) weights, so F_k(x, ., z)^T z costs A
    outputs, not A * d. Equal to :meth:`FB.q` up to float rounding (the sums run in
    another order); each row is computed on its own, whatever the batch."""

    def __init__(self, fb: FB, z: torch.Tensor):
        body, forward = fb.forward_map.body, fb.forward_map
        with torch.no_grad():
            first = body[0].weight  # (hidden, n + d)
            n = first.shape[1] - fb.z_dim
            self.rows = first[:, :n].T.contiguous()  # (n, hidden): one row per one-hot slot
            self.shift = body[0].bias + first[:, n:] @ z  # (hidden,)
            self.heads = [(head[0], torch.einsum("adh,d->ha", head[2].weight.view(
                forward.n_actions, fb.z_dim, -1), z).contiguous(),
                head[2].bias.view(forward.n_actions, fb.z_dim) @ z) for head in forward.heads]
        self.norm, self.second = body[1], body[3]

    def __call__(self, positions: torch.Tensor) -> torch.Tensor:  # (B, 147) -> (B, A)
        with torch.no_grad():
            h = F.embedding_bag(positions, self.rows, mode="sum") + self.shift
            h = torch.relu(self.second(torch.tanh(self.norm(h))))
            first, second = (torch.relu(layer(h)) @ w + b for layer, w, b in self.heads)
            return torch.minimum(first, second)


def sphere(n: int, d: int, gen: torch.Generator) -> torch.Tensor:
    """n points drawn uniformly from the sphere of radius sqrt(d) in R^d."""
    return math.sqrt(d) * F.normalize(torch.randn(n, d, generator=gen), dim=-1)


def sample_z(fb: FB, next_obs: torch.Tensor, mix: float, gen: torch.Generator) -> torch.Tensor:
    """One z per row (B, d): from the sphere, or with probability ``mix`` B of another row's
    next view (so the policies trained are those of the data's own goals)."""
    n, d = len(next_obs), fb.z_dim
    z = sphere(n, d, gen)
    use_b = torch.rand(n, generator=gen) < mix
    perm = torch.randperm(n, generator=gen)
    with torch.no_grad():
        z_b = fb.backward_map(next_obs[perm])
    return torch.where(use_b[:, None], z_b, z)


def infer_z(b_next: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
    """z = sqrt(d) normalize(sum_i r_i B(x'_i)) from (n, d) B values and (n,) rewards; 0 while
    no reward is non-zero (no task to point at yet)."""
    return task_vector((reward[:, None] * b_next).sum(dim=0))


def task_vector(weighted: torch.Tensor) -> torch.Tensor:
    """sqrt(d) normalize(w) of sums w = sum_i r_i B(x'_i) (..., d), row by row; a row that is
    all 0 stays 0."""
    norm = weighted.norm(dim=-1, keepdim=True)
    scaled = math.sqrt(weighted.shape[-1]) * weighted / norm.clamp_min(1e-12)
    return torch.where(norm > 0, scaled, torch.zeros_like(weighted))


class Losses(NamedTuple):
    fb: torch.Tensor
    ortho: torch.Tensor
    conservative: torch.Tensor


def fb_losses(fb: FB, target: FB, batch: dict, z: torch.Tensor, gamma: float,
              alpha: float = 0.0) -> Losses:
    """The three losses of one step on ``batch`` (features ``obs``, ``next_obs`` (B, n);
    ``action`` (B,); ``terminated`` (B,)) with z (B, d); ``alpha`` > 0 adds VC-FB's penalty."""
    obs, next_obs, action = batch["obs"], batch["next_obs"], batch["action"].long()
    discount = gamma * (1.0 - batch["terminated"].float())[:, None]  # (B, 1)
    with torch.no_grad():
        t1, t2 = target.forward_map(next_obs, z)  # (B, A, d)
        q_next = torch.minimum(torch.einsum("bad,bd->ba", t1, z),
                               torch.einsum("bad,bd->ba", t2, z))
        best = q_next.argmax(dim=-1)[:, None, None].expand(-1, 1, z.shape[-1])
        b_target = target.backward_map(next_obs)  # (B, d)
        m_target = torch.minimum(t1.gather(1, best).squeeze(1) @ b_target.T,
                                 t2.gather(1, best).squeeze(1) @ b_target.T)  # (B, B)
    f1, f2 = fb.forward_map(obs, z)
    taken = action[:, None, None].expand(-1, 1, z.shape[-1])
    b = fb.backward_map(next_obs)
    off = ~torch.eye(len(obs), dtype=torch.bool)
    fb_loss = torch.zeros(())
    conservative = torch.zeros(())
    for f in (f1, f2):
        m = f.gather(1, taken).squeeze(1) @ b.T  # (B, B): F(x_i, a_i, z_i)^T B(x'_j)
        fb_loss = fb_loss + 0.5 * (m - discount * m_target)[off].pow(2).mean() - m.diag().mean()
        if alpha > 0:
            q = torch.einsum("bad,bd->ba", f, z)  # (B, A)
            conservative = conservative + (torch.logsumexp(q, dim=-1)
                                           - q.gather(1, action[:, None]).squeeze(1)).mean()
    cov = b @ b.T
    ortho = cov[off].pow(2).mean() - 2 * cov.diag().mean()
    return Losses(fb_loss, ortho, alpha * conservative)
