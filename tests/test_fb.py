"""Forward-backward representations: on a hand-built chain, F.B recovers the successor
measure of the policy its reward's z makes greedy, and that policy is the optimal one; the
train-fb stage on a real dataset, its control and its bad input."""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from esc_cli.base.artifacts import open_artifact
from esc_cli.base.device import torch_threads
from esc_cli.cli import app
from esc_cli.pretrain import fb as fb_stage
from esc_cli.pretrain import fbnets
from esc_cli.pretrain.fbnets import FB, fb_losses, infer_z, sample_z
from esc_cli.pretrain.networks import CATEGORIES, one_hot_positions, one_hot_view

S, A, GAMMA = 4, 2, 0.9  # a chain of 4 states; action 0 steps left, 1 right (walls at the ends)
TOLERANCE = 0.1  # of the largest entry of the true successor measure (10 here)


def chain_step(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.where(a == 0, np.maximum(s - 1, 0), np.minimum(s + 1, S - 1))


def true_measure(policy_action: int) -> np.ndarray:
    """M(s, a, s') = sum_t gamma^t P(s_{t+1} = s' | s, a, then the policy), (S, A, S)."""
    m = np.zeros((S, A, S))
    for s0 in range(S):
        for a0 in range(A):
            s = int(chain_step(np.array(s0), np.array(a0)))
            for t in range(400):
                m[s0, a0, s] += GAMMA ** t
                s = int(chain_step(np.array(s), np.array(policy_action)))
    return m


def train_chain(steps: int = 1500) -> FB:
    """FB on uniform (s, a) samples of the chain, states one-hot: the next states are
    uniform too, so rho(s') = 1/4."""
    torch.manual_seed(0)
    fb = FB(S, A, z_dim=8, hidden=64, backward_hidden=64)
    target = copy.deepcopy(fb).requires_grad_(False)
    opt = torch.optim.Adam(fb.parameters(), lr=1e-3)
    gen, rng, eye = torch.Generator().manual_seed(0), np.random.default_rng(0), torch.eye(S)
    for _ in range(steps):
        s, a = rng.integers(0, S, 128), rng.integers(0, A, 128)
        batch = {"obs": eye[s], "next_obs": eye[chain_step(s, a)],
                 "action": torch.from_numpy(a), "terminated": torch.zeros(128)}
        losses = fb_losses(fb, target, batch, sample_z(fb, batch["next_obs"], 0.5, gen), GAMMA)
        opt.zero_grad()
        (losses.fb + losses.ortho).backward()
        opt.step()
        with torch.no_grad():
            for p, q in zip(fb.parameters(), target.parameters(), strict=True):
                q.mul_(0.95).add_(0.05 * p)
    return fb


def test_fb_recovers_the_successor_measure_and_the_optimal_action_on_a_chain():
    with torch_threads(1):  # small nets: a second thread only waits
        fb = train_chain()
    with torch.no_grad():
        eye = torch.eye(S)
        b = fb.backward_map(eye)  # (S, d)
        z = infer_z(b, torch.tensor([0.0, 0.0, 0.0, 1.0]))  # reward 1 in the right end
        greedy = fb.q(eye, z.expand(S, -1)).argmax(dim=-1)
        f1, f2 = fb.forward_map(eye, z.expand(S, -1))
        measure = (torch.minimum(f1, f2) @ b.T).numpy() / S  # F^T B rho, rho = 1/4
    assert greedy.tolist() == [1, 1, 1, 1]  # always right: the optimal policy
    truth = true_measure(policy_action=1)
    assert np.abs(measure - truth).max() <= TOLERANCE * truth.max()


def test_z_is_zero_without_reward_and_on_the_sphere_with_it():
    b = torch.randn(5, 8)
    assert torch.equal(infer_z(b, torch.zeros(5)), torch.zeros(8))
    z = infer_z(b, torch.tensor([0.0, 2.0, 0.0, 0.0, 1.0]))
    assert z.norm().item() == pytest.approx(8 ** 0.5, rel=1e-5)
    assert torch.allclose(z / z.norm(), (2 * b[1] + b[4]) / (2 * b[1] + b[4]).norm())


def test_the_conservative_penalty_is_the_logsumexp_gap():
    torch.manual_seed(1)
    fb = FB(S, A, z_dim=4, hidden=16, backward_hidden=16)
    eye = torch.eye(S)
    batch = {"obs": eye, "next_obs": eye.roll(1, 0), "action": torch.tensor([0, 1, 0, 1]),
             "terminated": torch.zeros(S)}
    z = torch.randn(S, 4)
    losses = fb_losses(fb, copy.deepcopy(fb), batch, z, GAMMA, alpha=0.5)
    f1, f2 = fb.forward_map(eye, z)
    expected = sum((torch.logsumexp(q, -1) - q.gather(1, batch["action"][:, None])[:, 0]).mean()
                   for q in (torch.einsum("bad,bd->ba", f, z) for f in (f1, f2)))
    assert losses.conservative.item() == pytest.approx(0.5 * expected.item(), rel=1e-5)
    assert fb_losses(fb, fb, batch, z, GAMMA).conservative.item() == 0.0


# -- the train-fb stage ---------------------------------------------------------------------
TINY = ["--z-dim", "8", "--hidden", "32", "--backward-hidden", "32", "--batch-size", "32"]
runner = CliRunner()


def train_fb(dataset, out: Path, *args: str):
    return runner.invoke(app, ["train-fb", "--dataset", str(dataset), *TINY, *args,
                               "--out", str(out), "--no-tensorboard"])


def test_train_fb_writes_an_fb_artifact_that_verifies(tiny_dataset, tiny_fb, tmp_path):
    trained, _ = tiny_fb
    assert trained.kind == "fb" and trained.inputs["dataset"]["id"] == tiny_dataset.id
    assert trained.metrics["training_samples"] == 3 * 700 and "train_fb_last" in trained.metrics
    fb = fb_stage.load_fb(trained.path)
    assert fb.z_dim == 8 and not fb.training
    assert runner.invoke(app, ["verify", str(trained.path)]).exit_code == 0
    vc = train_fb(tiny_dataset.path, tmp_path / "vc", "--steps", "20", "--conservative", "vc",
                  "--alpha", "0.5", "--samples", "600", "--json")
    assert vc.exit_code == 0, vc.output
    art = open_artifact(tmp_path / "vc", kind="fb")
    assert art.config["conservative"] == "vc" and art.metrics["training_samples"] == 600
    assert art.metrics["train_conservative_last"] > 0  # the logsumexp gap is never negative


def test_train_fb_resumes_bit_identically(tiny_dataset, tmp_path, monkeypatch):
    config = fb_stage.FBConfig(z_dim=8, hidden=32, backward_hidden=32, batch_size=32, steps=60)
    whole, _ = fb_stage.train_fb(config, tiny_dataset.path, out=tmp_path / "whole", quiet=True,
                                 checkpoint_every=20, tensorboard=False)
    plain, calls = fb_stage.Learner.step, []

    def interrupted(self, batch):
        calls.append(1)
        if len(calls) == 45:
            raise KeyboardInterrupt
        return plain(self, batch)

    with monkeypatch.context() as patch:
        patch.setattr(fb_stage.Learner, "step", interrupted)
        with pytest.raises(KeyboardInterrupt):
            fb_stage.train_fb(config, tiny_dataset.path, out=tmp_path / "cut", quiet=True,
                              checkpoint_every=20, tensorboard=False)
    assert not (tmp_path / "cut").exists()
    resumed, _ = fb_stage.train_fb(config, tiny_dataset.path, out=tmp_path / "cut", quiet=True,
                                   checkpoint_every=20, resume=True, tensorboard=False)
    assert resumed.metrics["steps_resumed_from"] == 40 and resumed.id == whole.id
    a, b = load_file(whole.path / "model.safetensors"), load_file(resumed.path /
                                                                   "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_an_interrupted_train_fb_says_to_go_on_with_resume(tiny_dataset, tmp_path,
                                                           monkeypatch):
    """Run again without --resume, a stage starts over: the interrupt's line says --resume."""
    def interrupted(self, batch):
        raise KeyboardInterrupt

    monkeypatch.setattr(fb_stage.Learner, "step", interrupted)
    result = train_fb(tiny_dataset.path, tmp_path / "fb")
    assert result.exit_code == 130, result.output
    assert "the same command with --resume goes on from the last checkpoint" in result.output


def assert_refused(result, text: str, out: Path) -> None:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()  # (a progress bar may come first)
    assert text in lines[-1] and lines[-1].startswith("error:") and "Traceback" not in result.output
    assert len([line for line in lines if line.startswith("error")]) == 1
    assert not out.exists() and not (out.parent / f".{out.name}.partial").exists()


@pytest.mark.parametrize(("args", "text"), [
    (["--conservative", "cql"], "--conservative cql"),
    (["--gamma", "1"], "--gamma 1"),
    (["--batch-size", "1"], "--batch-size 1"),
    (["--mix-ratio", "1.5"], "--mix-ratio 1.5"),
    (["--samples", "99999"], "--samples 99999"),
    (["--steps", "-1"], "--steps"),
])
def test_nonsense_options_are_refused(tiny_dataset, tmp_path, args, text):
    out = tmp_path / "fb"
    assert_refused(train_fb(tiny_dataset.path, out, *args), text, out)


def test_a_damaged_or_wrong_dataset_is_refused(tiny_dataset, tiny_set, tmp_path):
    out = tmp_path / "fb"
    assert_refused(train_fb(tiny_set.path, out), "is a set artifact", out)
    damaged = tmp_path / "damaged"
    shutil.copytree(tiny_dataset.path, damaged)
    chunk = next(p for p in sorted(damaged.rglob("*")) if p.is_file() and p.stat().st_size > 64
                 and p.name != "manifest.json")
    chunk.write_bytes(chunk.read_bytes()[:-8])  # shorter than the manifest says
    assert_refused(train_fb(damaged, out), "damaged", out)
    flipped = tmp_path / "flipped"
    shutil.copytree(tiny_dataset.path, flipped)
    chunk = flipped / chunk.relative_to(damaged)
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0xFF  # the same size: only re-hashing finds it
    chunk.write_bytes(bytes(data))
    assert_refused(train_fb(flipped, out, "--verify-inputs"), "is damaged", out)
    assert_refused(train_fb(flipped, out, "--steps", "5"), "is damaged", out)  # found on read


def test_the_folded_q_is_fb_q_with_z_folded_in(tiny_fb):
    """FoldedQ (dqn-fb's Q_z: F's first layer as a sum of the one-hot's rows, z folded into
    the first and last layers) gives FB.q's values on real views."""
    trained, _ = tiny_fb
    fb = fb_stage.load_fb(trained)
    gen = torch.Generator().manual_seed(3)
    views = torch.stack([torch.randint(0, n, (16, 7, 7), generator=gen) for n in CATEGORIES],
                        dim=-1)
    z = fbnets.task_vector(torch.randn(fb.z_dim, generator=gen))
    with torch.no_grad():
        want = fb.q(one_hot_view(views), z.expand(16, -1))
    got = fbnets.FoldedQ(fb, z)(one_hot_positions(views))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    assert torch.equal(one_hot_view(views).nonzero()[:, 1].view(16, -1).sort(dim=1).values,
                       one_hot_positions(views).sort(dim=1).values)
