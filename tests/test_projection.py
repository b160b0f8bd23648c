"""The projection operator Π: nearest prototype by the squared-distance form."""

from __future__ import annotations

import pytest
import torch

from esc_cli.pretrain import projection as projection_module
from esc_cli.pretrain.projection import Projection


def brute_force(psi: torch.Tensor, prototypes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact squared distances in float64 and their argmin."""
    d2 = torch.cdist(psi.double(), prototypes.double()) ** 2  # (B, N)
    return d2.argmin(1), d2


@pytest.mark.parametrize("batch", [1, 16, 257])
def test_nearest_matches_brute_force_argmin(batch):
    gen = torch.Generator().manual_seed(batch)
    prototypes = torch.randn(500, 32, generator=gen)
    psi = torch.randn(batch, 32, generator=gen) * 1.5
    index, vectors = Projection(prototypes).nearest(psi)
    want, d2 = brute_force(psi, prototypes)
    assert index.dtype == torch.long and index.shape == (batch,)
    assert vectors.shape == (batch, 32)
    assert torch.equal(vectors, prototypes[index])
    # the chosen prototype is at the minimal distance (a float32 near-tie may pick its twin)
    chosen = d2.gather(1, index[:, None]).squeeze(1)
    assert torch.allclose(chosen, d2.min(1).values, rtol=1e-5, atol=1e-5)
    assert (index == want).float().mean() > 0.99


def test_prototypes_map_to_themselves_and_distances_are_exact():
    gen = torch.Generator().manual_seed(0)
    prototypes = torch.randn(300, 8, generator=gen) * 10 + 5  # far from the origin
    projection = Projection(prototypes)
    index, sq_dist = projection.nearest_index(prototypes)
    assert torch.equal(index, torch.arange(300))
    assert (sq_dist >= 0).all() and sq_dist.max() < 1e-2  # clamped, never negative
    psi = prototypes[:50] + 0.01 * torch.randn(50, 8, generator=gen)
    index, sq_dist = projection.nearest_index(psi)
    assert torch.equal(index, torch.arange(50))
    exact = ((psi.double() - prototypes[:50].double()) ** 2).sum(1)
    assert torch.allclose(sq_dist.double(), exact, atol=5e-3)


def test_large_batches_are_split_into_blocks(monkeypatch):
    monkeypatch.setattr(projection_module, "BLOCK_ROWS", 64)
    gen = torch.Generator().manual_seed(1)
    prototypes = torch.randn(40, 4, generator=gen)
    psi = torch.randn(1000, 4, generator=gen)
    index, _ = Projection(prototypes).nearest(psi)
    want, d2 = brute_force(psi, prototypes)
    chosen = d2.gather(1, index[:, None]).squeeze(1)
    assert index.shape == (1000,)
    assert torch.allclose(chosen, d2.min(1).values, rtol=1e-5, atol=1e-5)


def test_empty_batch_and_bad_shapes():
    projection = Projection(torch.randn(10, 3))
    index, vectors = projection.nearest(torch.empty(0, 3))
    assert index.shape == (0,) and vectors.shape == (0, 3)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        projection.nearest(torch.randn(4, 5))
    with pytest.raises(ValueError, match="N, d"):
        Projection(torch.randn(10))


def test_float64_and_other_dtypes_are_accepted():
    prototypes = torch.eye(4, dtype=torch.float64)
    index, vectors = Projection(prototypes).nearest(torch.tensor([[0.0, 0.9, 0.1, 0.0]]))
    assert index.tolist() == [1] and vectors.dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(2)
    prototypes = torch.randn(1000, 32, generator=gen)
    psi = torch.randn(300, 32, generator=gen)
    cpu_index, _ = Projection(prototypes).nearest(psi)
    cuda_index, cuda_vectors = Projection(prototypes, device="cuda").nearest(psi.cuda())
    assert cuda_index.is_cuda and cuda_vectors.is_cuda
    assert (cuda_index.cpu() == cpu_index).float().mean() > 0.99
