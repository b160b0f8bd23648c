"""--precision bf16: bfloat16 matmuls, float32 master weights, Adam state, targets and loss."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from esc_cli.base.device import torch_threads
from esc_cli.downstream import finetune as ft
from esc_cli.rl.qnets import BatchedMLP, per_seed_mse
from tests.test_finetune import runner, small


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def nets(n=3, sizes=(40, 32, 32, 6)):
    seeds = list(range(n))
    return BatchedMLP(n, list(sizes), seeds, "bf16"), BatchedMLP(n, list(sizes), seeds)


def test_bf16_forward_is_the_fp32_network_rounded_to_bfloat16():
    bf16, fp32 = nets()
    x = torch.randn(3, 16, 40)
    out, ref = bf16(x), fp32(x)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    assert torch.allclose(out, ref, atol=0.02, rtol=0.02)  # bfloat16: 8 bits of mantissa
    assert not torch.equal(out, ref)  # it is really computed in bfloat16


def test_bf16_gradients_reach_the_float32_master_weights():
    bf16, fp32 = nets()
    gen = torch.Generator().manual_seed(0)  # the same batch whichever tests ran before
    x, y = torch.randn(3, 16, 40, generator=gen), torch.randn(3, 16, generator=gen)
    for net in (bf16, fp32):
        per_seed_mse(net(x)[..., 0], y).backward()
    for (name, p), q in zip(bf16.named_parameters(), fp32.parameters(), strict=True):
        assert p.dtype == torch.float32 and p.grad.dtype == torch.float32, name
        assert (p.grad - q.grad).norm() / q.grad.norm() < 0.1, name


def test_the_bf16_copy_follows_every_change_of_the_master():
    """After an Adam step, a target sync and a deep copy the output is the one of a fresh
    net holding the same float32 weights (no stale bfloat16 copy is used)."""
    net, _ = nets()
    opt = torch.optim.Adam(net.parameters(), lr=0.1, fused=True)
    x = torch.randn(3, 16, 40)
    before = net(x)
    per_seed_mse(net(x)[..., 0], torch.ones(3, 16)).backward()
    opt.step()
    net.weights_changed()
    fresh, _ = nets()
    fresh.load_state_dict(net.state_dict())
    assert not torch.equal(net(x), before)
    assert torch.equal(net(x), fresh(x))
    target = copy.deepcopy(net)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.5)
    net.weights_changed()
    target.load_state_dict(net.state_dict())  # a sync: load_state_dict bumps the version
    assert torch.equal(target(x), net(x))


@pytest.mark.parametrize("method", ["dqn", "dqn-embodied"])
def test_a_bf16_run_learns_from_float32_targets_and_keeps_float32_weights(method, tiny_set):
    config = small(method, seeds=2, steps=300, precision="bf16")
    r = runner(config, tiny_set.path if method == "dqn-embodied" else None)
    rows, metrics = ft.train(r)
    assert np.isfinite(metrics["final_q_loss"])
    assert all(w.dtype == torch.float32 for w in r.agent.weights().values())
    fp32 = runner(small(method, seeds=2, steps=300),
                  tiny_set.path if method == "dqn-embodied" else None)
    ft.train(fp32)
    # the same seeds' starting weights, then different rounding: close, not equal
    for name, w in r.agent.weights().items():
        assert not torch.equal(w, fp32.agent.weights()[name]), name


def test_precision_is_recorded_in_the_config_and_changes_the_id(tmp_path):
    runs = {p: ft.finetune(small("dqn", seeds=1, steps=100, precision=p),
                           out=tmp_path / p, tensorboard=False)[0] for p in ("fp32", "bf16")}
    assert runs["bf16"].config["precision"] == "bf16"
    assert runs["fp32"].config["precision"] == "fp32"
    assert runs["bf16"].id != runs["fp32"].id
