"""Networks batched over seeds: N independent MLPs evaluated as one, for side-by-side runs.

A :class:`BatchedLinear` holds N layers as one weight tensor (N, in, out) and one bias
(N, 1, out) and maps (N, B, in) -> (N, B, out) with one ``torch.baddbmm``. Seed s's
output depends only on slice s of the weights and of the input, and a loss written as a
sum over seeds of per-seed means gives slice s exactly the gradient of seed s's own loss;
Adam is element-wise, so one optimizer over all slices updates each seed as if alone.
Each slice is initialised from its own seed (like ``nn.Linear``'s default), so seed s
starts from the same weights whatever N.

One CPU subtlety: a batched matmul with a single row per matrix (B = 1) takes another
kernel path whose rounding depends on N; with B >= 2 a slice's forward result is bitwise
the same as alone. Acting uses B = 1, so a lone row is padded to two before the matmul.
Some backward kernels still round the last bit differently for another N (~1e-9 on the
weights); tests/test_finetune.py checks curves exactly and weights to 1e-6.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class BatchedLinear(nn.Module):
    def __init__(self, n: int, fan_in: int, fan_out: int, seeds: list[int]):
        super().__init__()
        assert len(seeds) == n
        bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init, per seed
        weight = torch.empty(n, fan_in, fan_out)
        bias = torch.empty(n, 1, fan_out)
        for s, seed in enumerate(seeds):
            gen = torch.Generator().manual_seed(seed)
            weight[s].uniform_(-bound, bound, generator=gen)
            bias[s].uniform_(-bound, bound, generator=gen)
        self.weight = nn.Parameter(weight)  # (N, in, out)
        self.bias = nn.Parameter(bias)  # (N, 1, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, B, in) -> (N, B, out)
        if x.shape[1] == 1:  # keep the B >= 2 kernel path: bitwise the same for any N
            return torch.baddbmm(self.bias, x.repeat(1, 2, 1), self.weight)[:, :1]
        return torch.baddbmm(self.bias, x, self.weight)


class BatchedMLP(nn.Module):
    """N independent MLPs ``sizes[0] -> ... -> sizes[-1]`` with ReLU between layers."""

    def __init__(self, n: int, sizes: list[int], seeds: list[int]):
        super().__init__()
        self.n = n
        self.layers = nn.ModuleList(
            BatchedLinear(n, a, b, [seed * 1000 + i for seed in seeds])
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, B, in) -> (N, B, out)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x

    def seed_state(self, s: int) -> dict[str, torch.Tensor]:
        """Seed s's own weights, as an ordinary (unbatched) state dict."""
        return {k: v[s].detach().clone() for k, v in self.state_dict().items()}


def per_seed_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over seeds of each seed's mean squared error; pred, target (N, B)."""
    return (pred - target).square().mean(dim=1).sum()
