"""The projection operator Π (Sec. 3.3 (1)): the nearest prototype of the embodied set.

Π(x, a) = argmin_e ‖ψ(x, a) − e‖ over the prototypes e of the set. Distances come in the
squared form ‖ψ‖² − 2ψ·E + ‖E‖², so one lookup is one matrix product; the prototypes' squared
norms are computed once. ‖ψ‖² is the same for every prototype of a row, so the argmin skips
it and adds it back only when distances are asked for. Batches are split into blocks of rows
so the (rows, N) distance block stays small whatever the batch size.

Finetune calls :meth:`Projection.nearest` at every step: this module imports torch only.
"""

from __future__ import annotations

import torch

BLOCK_ROWS = 4096  # rows of ψ per distance block: 4096 x 10,000 float32 = 164 MB at most
# (on an idle machine 256-row blocks ran large batches ~2.5x faster, but under load, with
# other processes on the cores, they ran 1.5-3x slower: benchmarks/projection.py)


class Projection:
    """Holds the prototypes E (N, d) and their squared norms; finds nearest prototypes."""

    def __init__(self, prototypes: torch.Tensor, device: str | torch.device = "cpu"):
        if prototypes.ndim != 2 or prototypes.shape[0] < 1:
            raise ValueError(f"prototypes must be (N, d), N >= 1; got {tuple(prototypes.shape)}")
        self.prototypes = prototypes.to(device=device, dtype=torch.float32).contiguous()  # (N, d)
        self.sq_norms = (self.prototypes * self.prototypes).sum(1)  # (N,)
        self.device = self.prototypes.device

    @property
    def n(self) -> int:
        return self.prototypes.shape[0]

    @property
    def dim(self) -> int:
        return self.prototypes.shape[1]

    @torch.no_grad()
    def nearest_index(self, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Index (B,) long of the nearest prototype and its squared distance (B,) float32."""
        if psi.ndim != 2 or psi.shape[1] != self.dim:
            raise ValueError(f"psi must be (B, {self.dim}), got {tuple(psi.shape)}")
        psi = psi.to(device=self.device, dtype=torch.float32)
        indices, sq_dists = [], []
        for rows in psi.split(BLOCK_ROWS):  # (b, d) blocks
            # ‖E‖² − 2ψ·E: (b, N); the row constant ‖ψ‖² does not change the argmin
            partial = torch.addmm(self.sq_norms, rows, self.prototypes.T, alpha=-2.0)
            best, best_index = partial.min(dim=1)  # (b,), (b,)
            indices.append(best_index)
            # ‖ψ‖² − 2ψ·e + ‖e‖², clamped: rounding can make it slightly negative
            sq_dists.append((best + (rows * rows).sum(1)).clamp_min_(0.0))
        if len(indices) == 1:
            return indices[0], sq_dists[0]
        if not indices:  # an empty batch
            return psi.new_empty(0, dtype=torch.long), psi.new_empty(0)
        return torch.cat(indices), torch.cat(sq_dists)

    @torch.no_grad()
    def nearest(self, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Π for a batch: index (B,) long and vector (B, d) of each row's nearest prototype."""
        index, _ = self.nearest_index(psi)
        return index, self.prototypes[index]

    def __call__(self, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.nearest(psi)
