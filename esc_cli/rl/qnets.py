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

Q's input where there is text is a :class:`TextInput` (x, text ids, the text table): the first
layer computes x @ W_x + (table @ W_text)[ids], projecting each distinct text once (a task
has a handful) instead of every row's 384 numbers, with a backward that writes the weight's
gradient once. The weights keep their (N, dx + 384, out) layout. Measured at the defaults of
``esc finetune --method dqn`` on pickup-grey-box, 8 seeds, one thread (``python
benchmarks/finetune.py --text --seeds 8 --steps 3000 --repeats 2``): 627.6 env steps/s
against 493.6 for the joined input (1.27x; one update 29.1 ms against 35.4). The sums run in
another order than one matmul over the joined input, so curves from esc 0.2.0 on differ from
0.1.0's in float rounding (each run's manifest names its ``esc_version``).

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
from typing import NamedTuple

import torch
from torch import nn

PRECISIONS = ("fp32", "bf16")


class TextInput(NamedTuple):
    """Q's input in its two parts, x (N, B, dx) then the text embedding ``table[text_ids]``
    ((T, 384) table, (N, B) ids), so the first layer can project each distinct text once
    (:meth:`BatchedLinear.forward_text`) instead of every row's 384 numbers."""
    x: torch.Tensor
    text_ids: torch.Tensor
    table: torch.Tensor

    def joined(self) -> torch.Tensor:  # (N, B, dx + 384): the input as one tensor
        return torch.cat([self.x, self.table[self.text_ids]], dim=-1)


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
        self._text_cache = (None, None)  # (key, (N, T', out) projection), outside autograd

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

    def forward_text(self, inputs: TextInput) -> torch.Tensor:  # -> (N, B, out)
        """The same layer on ``[x, table[text_ids]]``, as x @ W_x + (table @ W_text)[ids]:
        each distinct text is projected once (the table holds a handful), not once per row.
        Equal to :meth:`forward` on the joined input up to float rounding (the sums run in
        another order); a seed's result is still bitwise the same whatever N."""
        x, ids, table = inputs
        rows = text_rows(table)  # (T', 384)
        key = (self.weight.data_ptr(), self.weight._version, table.data_ptr(), len(table))
        if torch.is_grad_enabled():
            return _TextFirstLayer.apply(x, ids, rows, self.weight, self.bias)
        if self._text_cache[0] != key:  # kept until the weights or the table change
            self._text_cache = (key, project_text(rows, self.weight[:, x.shape[-1]:]))
        return first_layer(x, ids, self._text_cache[1], self.weight, self.bias)


TEXT_CHUNK = 8  # text-table rows projected per matmul: a fixed shape, so a row's bits never
# depend on how many texts the table holds (a matmul's rounding depends on its row count)


def text_rows(table: torch.Tensor) -> torch.Tensor:
    """The table (T, 384) zero-padded to T' rows, a multiple of TEXT_CHUNK (at least one)."""
    padded = -(-max(len(table), 1) // TEXT_CHUNK) * TEXT_CHUNK
    return torch.cat([table, table.new_zeros(padded - len(table), table.shape[1])])


def project_text(rows: torch.Tensor, weight_text: torch.Tensor) -> torch.Tensor:
    """rows (T', 384) @ W_text (N, 384, out) -> (N, T', out), TEXT_CHUNK rows per matmul."""
    n = len(weight_text)
    return torch.cat([torch.bmm(rows[i:i + TEXT_CHUNK].expand(n, -1, -1), weight_text)
                      for i in range(0, len(rows), TEXT_CHUNK)], dim=1)


def first_layer(x: torch.Tensor, ids: torch.Tensor, projected: torch.Tensor,
                weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """bias + x @ W_x + projected[ids]: x (N, B, dx), ids (N, B), projected (N, T', out)."""
    single = x.shape[1] == 1  # the B >= 2 kernel path, as in BatchedLinear.forward
    h = torch.baddbmm(bias, x.repeat(1, 2, 1) if single else x, weight[:, :x.shape[-1]])
    h = h[:, :1] if single else h
    return h + projected.gather(1, ids[..., None].expand(-1, -1, projected.shape[-1]))


class _TextFirstLayer(torch.autograd.Function):
    """:func:`first_layer` with the text projected inside, and a backward that writes the
    weight's gradient (N, dx + 384, out) once, without autograd's zero-filled slices."""

    @staticmethod
    def forward(ctx, x, ids, rows, weight, bias):
        projected = project_text(rows, weight[:, x.shape[-1]:])  # (N, T', out)
        ctx.save_for_backward(x, ids, rows)
        ctx.t_rows = projected.shape[1]
        return first_layer(x, ids, projected, weight, bias)

    @staticmethod
    def backward(ctx, grad):  # grad (N, B, out)
        x, ids, rows = ctx.saved_tensors
        n, _, out = grad.shape
        grad_text = grad.new_zeros(n, ctx.t_rows, out).scatter_add_(
            1, ids[..., None].expand(-1, -1, out), grad)  # (N, T', out): summed per text
        grad_weight = torch.cat([torch.bmm(x.transpose(1, 2), grad),
                                 torch.bmm(rows.T.expand(n, -1, -1), grad_text)], dim=1)
        return None, None, None, grad_weight, grad.sum(dim=1, keepdim=True)


class BatchedMLP(nn.Module):
    """N independent MLPs ``sizes[0] -> ... -> sizes[-1]`` with ReLU between layers (and, with
    ``layer_norm``, LayerNorm before each ReLU, as RLPD's Q: Ball et al., ICML 2023)."""

    def __init__(self, n: int, sizes: list[int], seeds: list[int], precision: str = "fp32",
                 layer_norm: bool = False):
        super().__init__()
        self.n, self.layer_norm = n, layer_norm  # layer_norm: RLPD's, on each hidden layer
        self.layers = nn.ModuleList(
            BatchedLinear(n, a, b, [seed * 1000 + i for seed in seeds], precision)
            for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))
        )

    def forward(self, x: torch.Tensor | TextInput) -> torch.Tensor:  # (N, B, in) -> (N, B, out)
        for i, layer in enumerate(self.layers):
            if isinstance(x, TextInput):  # bf16 keeps its one kernel on the joined input
                x = layer.forward_text(x) if layer.precision == "fp32" else layer(x.joined())
            else:
                x = layer(x)
            if i < len(self.layers) - 1:
                if self.layer_norm:  # before the ReLU, without an affine part
                    x = torch.nn.functional.layer_norm(x.float(), x.shape[-1:])
                x = torch.relu(x)
        return x.float()  # bf16 layers hand on bfloat16; the output is float32 either way

    def weights_changed(self) -> None:
        """Drop the bfloat16 copies: the float32 weights were changed in place (an
        optimizer step; ``load_state_dict`` bumps the version, which is checked too)."""
        for layer in self.layers:
            layer._bf16 = (None, None)
            layer._text_cache = (None, None)

    def seed_state(self, s: int) -> dict[str, torch.Tensor]:
        """Seed s's own weights, as an ordinary (unbatched) state dict."""
        return {k: v[s].detach().clone() for k, v in self.state_dict().items()}


def per_seed_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over seeds of each seed's mean squared error; pred, target (N, B)."""
    return (pred - target).square().mean(dim=1).sum()


def per_seed_loss(pred: torch.Tensor, target: torch.Tensor, loss: str = "mse",
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Sum over seeds of each seed's mean loss: ``mse``, or ``huber`` (smooth L1, delta 1,
    as SB3's and Dopamine's DQN); pred, target (N, B). With ``mask`` (N, B) of 0/1, each
    seed's mean is over its rows marked 1 (a seed with none adds 0)."""
    if loss == "huber":
        each = torch.nn.functional.smooth_l1_loss(pred, target, reduction="none")
    else:
        each = (pred - target).square()
    if mask is None:
        return each.mean(dim=1).sum()
    each = torch.where(mask > 0, each, torch.zeros(()))  # a masked row's target may be junk
    return (each.sum(dim=1) / mask.sum(dim=1).clamp(min=1.0)).sum()


def clip_grad_norm_per_seed(params, max_norm: float) -> None:
    """Scale each seed's gradient (slice s of every (N, ...) parameter) to a norm of at most
    ``max_norm``, seed by seed, so clipping one seed never touches another."""
    grads = [p.grad for p in params if p.grad is not None]
    norms = torch.stack([g.flatten(1).square().sum(dim=1) for g in grads]).sum(dim=0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)  # (N,)
    for g in grads:
        g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
