"""Networks of the representation stages: the VAE (x -> phi), the successor-feature net
psi(x, a), the adversarial domain classifier q(Y | psi) and the Jensen-Shannon MI
discriminator T(x, psi).

Every network reads the 7x7x3 egocentric view as categories: each cell's object, colour
and state are one-hot encoded (:func:`one_hot_view`), never fed as real numbers.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX
from torch import nn

VIEW = 7
CELLS = VIEW * VIEW
N_ACTIONS = 6
# categories of the three channels of a cell: object 0..10, colour 0..5, state 0..2
CATEGORIES: tuple[int, int, int] = (len(OBJECT_TO_IDX), len(COLOR_TO_IDX), len(STATE_TO_IDX))
CHANNELS = ("object", "color", "state")
ONE_HOT_PER_CELL = sum(CATEGORIES)  # 20
CATEGORY_OFFSETS = (0, CATEGORIES[0], CATEGORIES[0] + CATEGORIES[1])  # (0, 11, 17)
ONE_HOT_DIM = CELLS * ONE_HOT_PER_CELL  # 980
LOG4 = math.log(4.0)


def one_hot_view(obs: torch.Tensor) -> torch.Tensor:
    """(B, 7, 7, 3) integer view -> (B, 980) float one-hot (per cell: object|colour|state)."""
    offsets = torch.tensor(CATEGORY_OFFSETS, device=obs.device)
    index = obs.long().flatten(1, 2) + offsets  # (B,49,3) positions in the cell's 20 slots
    out = torch.zeros(obs.shape[0], CELLS, ONE_HOT_PER_CELL, device=obs.device)
    return out.scatter_(2, index, 1.0).flatten(1)  # (B, 49*20)


def one_hot_positions(obs: torch.Tensor) -> torch.Tensor:
    """(..., 7, 7, 3) integer view -> (..., 147) long: where :func:`one_hot_view`'s ones lie
    (cell * 20 + the category's slot), the code's sparse form."""
    offsets = torch.tensor(CATEGORY_OFFSETS, device=obs.device)
    cells = torch.arange(CELLS, device=obs.device)[:, None] * ONE_HOT_PER_CELL  # (49, 1)
    return (obs.long().flatten(-3, -2) + offsets + cells).flatten(-2)


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class VAE(nn.Module):
    """MLP VAE: one-hot x in, per-cell categorical logits out, Gaussian latent of size d."""

    def __init__(self, latent_dim: int = 32, hidden: int = 256):
        super().__init__()
        self.latent_dim = latent_dim
        self.encoder = mlp([ONE_HOT_DIM, hidden, hidden, 2 * latent_dim])
        self.decoder = mlp([latent_dim, hidden, hidden, ONE_HOT_DIM])

    def encode(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,7,7,3) -> mean (B,d), log-variance (B,d)."""
        mean, logvar = self.encoder(one_hot_view(obs)).chunk(2, dim=-1)
        return mean, logvar.clamp(-10.0, 10.0)

    @torch.no_grad()
    def encode_mean(self, obs: torch.Tensor) -> torch.Tensor:
        """phi(x): the encoder mean, (B,7,7,3) -> (B,d)."""
        return self.encode(obs)[0]

    def decode(self, z: torch.Tensor) -> list[torch.Tensor]:
        """(B,d) -> logits per channel: [(B,49,11), (B,49,6), (B,49,3)]."""
        logits = self.decoder(z).view(-1, CELLS, ONE_HOT_PER_CELL)
        return list(logits.split(CATEGORIES, dim=-1))

    def loss(self, obs: torch.Tensor, beta: float = 1.0,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        """Negative ELBO (nats, mean over the batch) with one sampled z; returns
        (loss, parts)."""
        mean, logvar = self.encode(obs)  # (B,d) each
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        z = mean + noise * (0.5 * logvar).exp()
        nll = reconstruction_nll(self.decode(z), obs)  # (B,)
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)  # (B,)
        loss = (nll + beta * kl).mean()
        return loss, {"nll": nll.mean().item(), "kl": kl.mean().item()}


def reconstruction_nll(logits: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """Sum over cells and channels of the categorical NLL: (B,) nats."""
    cells = obs.long().view(-1, CELLS, 3)  # (B,49,3)
    nll = 0.0
    for c, channel_logits in enumerate(logits):  # (B,49,n_c)
        nll = nll + F.cross_entropy(
            channel_logits.transpose(1, 2), cells[..., c], reduction="none"
        ).sum(-1)
    return nll


class SFNet(nn.Module):
    """psi(x, a): MLP on the one-hot view with one d-dim output per action."""

    def __init__(self, latent_dim: int = 32, hidden: int = 256, n_actions: int = N_ACTIONS):
        super().__init__()
        self.latent_dim = latent_dim
        self.n_actions = n_actions
        self.body = mlp([ONE_HOT_DIM, hidden, hidden, n_actions * latent_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """(B,7,7,3) -> psi for every action (B, 6, d)."""
        return self.body(one_hot_view(obs)).view(-1, self.n_actions, self.latent_dim)

    def psi(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(B,7,7,3), (B,) -> psi(x, a) (B, d)."""
        all_actions = self(obs)  # (B,6,d)
        return all_actions[torch.arange(len(action), device=obs.device), action.long()]


class DomainClassifier(nn.Module):
    """q(Y | psi): logits over the M domains. ``standardise``: its input first goes through
    a BatchNorm without affine parameters (the batch's mean and std in training, running
    ones in eval), the view a domain probe has; the gradient reaches psi through it."""

    def __init__(self, latent_dim: int, n_domains: int, hidden: int = 128,
                 standardise: bool = False):
        super().__init__()
        self.norm = nn.BatchNorm1d(latent_dim, affine=False) if standardise else nn.Identity()
        self.net = mlp([latent_dim, hidden, hidden, n_domains])

    def forward(self, psi: torch.Tensor) -> torch.Tensor:  # (B,d) -> (B,M)
        return self.net(self.norm(psi))


class JSDDiscriminator(nn.Module):
    """T(x, psi) of the Jensen-Shannon MI lower bound (Deep InfoMax style)."""

    def __init__(self, latent_dim: int, hidden: int = 128):
        super().__init__()
        self.x_encoder = mlp([ONE_HOT_DIM, hidden])
        self.head = mlp([hidden + latent_dim, hidden, 1])

    def forward(self, x_one_hot: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        """(B,980), (B,d) -> score (B,)."""
        h = F.relu(self.x_encoder(x_one_hot))
        return self.head(torch.cat([h, psi], dim=-1)).squeeze(-1)


def jsd_mi(t_joint: torch.Tensor, t_shuffled: torch.Tensor) -> torch.Tensor:
    """Jensen-Shannon MI estimate, shifted by log 4 so it lies in [0, log 4] nats:
    log 4 + E_joint[-softplus(-T)] - E_shuffled[softplus(T)]. 0 = joint and shuffled
    pairs indistinguishable, log 4 = perfectly separated."""
    return LOG4 - F.softplus(-t_joint).mean() - F.softplus(t_shuffled).mean()


class _ScaleGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, scale):
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return grad * ctx.scale, None


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Identity forward; multiplies the gradient by ``scale`` backward
    (``scale = -lambda`` is a gradient-reversal layer)."""
    return _ScaleGrad.apply(x, scale)


def polyak(target: nn.Module, online: nn.Module, tau: float) -> None:
    """The target network a step ``tau`` towards the online one (Polyak averaging)."""
    with torch.no_grad():
        for t, o in zip(target.parameters(), online.parameters(), strict=True):
            t.lerp_(o, tau)


def within_domain_shuffle(domain: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A permutation that sends each sample to another sample of the same domain:
    (B,) domain labels -> (B,) indices. Samples alone in their domain map to themselves."""
    n = len(domain)
    noise = torch.rand(n, generator=generator)
    order = torch.argsort(domain.double() * 2.0 + noise)  # grouped by domain, random inside
    grouped = domain[order]
    starts = torch.searchsorted(grouped, grouped, right=False)  # first position of my group
    ends = torch.searchsorted(grouped, grouped, right=True)  # one past my group's last
    pos = torch.arange(n)
    nxt = torch.where(pos + 1 < ends, pos + 1, starts)  # next in group, cyclic
    perm = torch.empty(n, dtype=torch.long)
    perm[order] = order[nxt]
    return perm
