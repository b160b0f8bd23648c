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

``precision="bf16"`` runs the matmuls in bfloat16, which this CPU's AMX units do about 4x
faster than float32 (measured, 16 x 64 x 531 -> 256: 0.8 ms against 3.3 ms per forward).
``torch.autocast`` loses most of that: it casts every weight on every call, in the forward
and again for the backward's gradient, and those casts cost as much as the matmuls. Here a
layer keeps a bfloat16 copy of its weight, made once each time the float32 master changes:
once per Adam step, and for a target net only at each sync (the owner calls
:meth:`BatchedMLP.weights_changed`, as fused Adam does not bump a tensor's version). A custom
autograd function sends the gradient straight to the float32 master. Weights, Adam state,
targets and the loss stay float32; activations between layers are bfloat16, the output is
float32.
"""

from __future__ import annotations

import math

import torch
from torch import nn

PRECISIONS = ("fp32", "bf16")


class _BF16BatchedLinear(torch.autograd.Function):
    """(N, B, in) @ (N, in, out) + bias in bfloat16; the weight's gradient goes, float32, to
    the float32 master weight (the bfloat16 copy is an input without a gradient)."""

    @staticmethod
    def forward(ctx, x, weight, bias, weight_bf16):  # weight is only the gradient's target
        x16 = x.to(torch.bfloat16)
        ctx.save_for_backward(x16, weight_bf16)
        return torch.baddbmm(bias.to(torch.bfloat16), x16, weight_bf16)  # (N, B, out) bf16

    @staticmethod
    def backward(ctx, grad):  # grad (N, B, out)
        x16, w16 = ctx.saved_tensors
        g16 = grad.to(torch.bfloat16)
        grad_x = torch.bmm(g16, w16.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        grad_w = torch.bmm(x16.transpose(1, 2), g16).float() if ctx.needs_input_grad[1] else None
        grad_b = grad.float().sum(dim=1, keepdim=True) if ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b, None


class BatchedLinear(nn.Module):
    def __init__(self, n: int, fan_in: int, fan_out: int, seeds: list[int],
                 precision: str = "fp32"):
        super().__init__()
        self.precision = precision
        self._bf16 = (None, None)  # ((the master's address, version), its bfloat16 copy)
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

    def weight_bf16(self) -> torch.Tensor:
        """The weight in bfloat16, cast again only when the float32 master has changed."""
        # the address tells a deep copy's (or a replaced) weight from the one cast
        key = (self.weight.data_ptr(), self.weight._version)
        cached_key, copy = self._bf16
        if cached_key != key:
            copy = self.weight.detach().to(torch.bfloat16)
            self._bf16 = (key, copy)
        return copy

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, B, in) -> (N, B, out)
        single = x.shape[1] == 1  # keep the B >= 2 kernel path: bitwise the same for any N
        if single:
            x = x.repeat(1, 2, 1)
        if self.precision == "bf16":
            out = _BF16BatchedLinear.apply(x, self.weight, self.bias, self.weight_bf16())
        else:
            out = torch.baddbmm(self.bias, x, self.weight)
        return out[:, :1] if single else out


class BatchedMLP(nn.Module):
    """N independent MLPs ``sizes[0] -> ... -> sizes[-1]`` with ReLU between layers."""

    def __init__(self, n: int, sizes: list[int], seeds: list[int], precision: str = "fp32"):
        super().__init__()
        self.n = n
        self.layers = nn.ModuleList(
            BatchedLinear(n, a, b, [seed * 1000 + i for seed in seeds], precision)
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, B, in) -> (N, B, out)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x.float()  # bf16 layers hand on bfloat16; the output is float32 either way

    def weights_changed(self) -> None:
        """Drop the bfloat16 copies: the float32 weights were changed in place (an
        optimizer step; ``load_state_dict`` bumps the version, which is checked too)."""
        for layer in self.layers:
            layer._bf16 = (None, None)

    def seed_state(self, s: int) -> dict[str, torch.Tensor]:
        """Seed s's own weights, as an ordinary (unbatched) state dict."""
        return {k: v[s].detach().clone() for k, v in self.state_dict().items()}


def per_seed_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over seeds of each seed's mean squared error; pred, target (N, B)."""
    return (pred - target).square().mean(dim=1).sum()


def per_seed_loss(pred: torch.Tensor, target: torch.Tensor, loss: str = "mse") -> torch.Tensor:
    """Sum over seeds of each seed's mean loss: ``mse``, or ``huber`` (smooth L1, delta 1,
    as SB3's and Dopamine's DQN); pred, target (N, B)."""
    if loss == "huber":
        return torch.nn.functional.smooth_l1_loss(pred, target, reduction="none").mean(
            dim=1).sum()
    return per_seed_mse(pred, target)
