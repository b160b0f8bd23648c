"""`esc train-fb`: forward-backward representations learned from the reward-free dataset
(:mod:`esc_cli.pretrain.fbnets` holds the networks and losses), beside train-sf.

The views enter as their one-hot codes (980 numbers, as the VAE's). ``--samples N`` trains
on the first N / M rows of each of the M domains (0: all). ``--conservative vc`` adds VC-FB's
value-conservative penalty with weight ``--alpha``. ``--steps 0`` keeps F and B at their
initial weights: the untrained control of dqn-fb, the same architecture without the
pre-training. Resume, checkpoints, TensorBoard and the manifest are the stage skeleton's
(:class:`esc_cli.base.stage.Stage`).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import torch

from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.configfields import recorded
from esc_cli.base.options import option
from esc_cli.base.stage import recent_means
from esc_cli.pretrain.datastage import train_on_dataset
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.pretrain.fbnets import FB, fb_losses, sample_z
from esc_cli.pretrain.networks import ONE_HOT_DIM, one_hot_view, polyak
from esc_cli.pretrain.vae import load_trained

FIELDS = ("obs", "action", "next_obs", "terminated")
CONSERVATIVE = ("none", "vc")


@dataclass(frozen=True)
class FBConfig:
    """train-fb's options (each field with an ``option`` is a flag of ``esc train-fb``)."""

    z_dim: int = option(32, "Size d of z, F's and B's output.")
    gamma: float = option(0.98, "Discount of the successor measures.")
    steps: int = option(20_000, "Gradient steps (0: F and B untrained, the control).")
    batch_size: int = option(256, "Samples per mini-batch.")
    lr: float = option(1e-4, "Adam learning rate of F and B.")
    hidden: int = option(256, "Width of F's layers.")
    backward_hidden: int = option(256, "Width of B's layers.")
    tau: float = option(0.01, "Polyak rate of the target networks.")
    ortho_coef: float = option(1.0, "Weight of B's orthonormality loss.")
    mix_ratio: float = option(0.5, "Share of z drawn from B of the batch's views.")
    conservative: str = option("none", "none (FB), or vc (VC-FB's value-conservative term).")
    alpha: float = option(0.01, "--conservative vc: the penalty's weight.")
    samples: int = option(0, "Train on the first N / M rows of each domain (0: all).")
    seed: int = option(0, "Seed of init, batches and z.")

    def validate(self) -> None:
        for name in ("z_dim", "batch_size", "hidden", "backward_hidden"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at "
                               "least 1")
        if self.batch_size < 2:
            raise EscError(f"--batch-size {self.batch_size}: must be at least 2 (the loss "
                           "pairs rows)")
        if self.steps < 0 or self.samples < 0:
            raise EscError("--steps and --samples must be 0 or more")
        if not 0 <= self.gamma < 1:
            raise EscError(f"--gamma {self.gamma}: must be in [0, 1)")
        for name in ("tau", "mix_ratio"):
            if not 0 <= getattr(self, name) <= 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be in "
                               "[0, 1]")
        if not self.lr > 0 or not self.ortho_coef >= 0 or not self.alpha >= 0:
            raise EscError("--lr must be positive, --ortho-coef and --alpha 0 or more")
        if self.conservative not in CONSERVATIVE:
            raise EscError(f"--conservative {self.conservative}: must be one of "
                           f"{', '.join(CONSERVATIVE)}")


def build_fb(config: dict | FBConfig) -> FB:
    """F and B of an fb config (the manifest's dict, or the dataclass)."""
    c = config if isinstance(config, dict) else recorded(config)
    return FB(ONE_HOT_DIM, N_ACTIONS, int(c["z_dim"]), int(c["hidden"]),
              int(c["backward_hidden"]))


def load_fb(fb_artifact: Artifact | str | Path, device: str = "cpu") -> FB:
    """The F and B of an fb artifact, in eval mode."""
    _, model = load_trained(fb_artifact, "fb", build_fb)
    return model.to(device).eval()


class Learner:
    """What train-fb trains and its checkpoint holds: F and B, their targets, Adam, z's RNG."""

    def __init__(self, config: FBConfig, device: torch.device):
        torch.manual_seed(config.seed)
        self.config = config
        self.fb = build_fb(config).to(device)
        self.target = copy.deepcopy(self.fb).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.fb.parameters(), lr=config.lr)
        self.z_gen = torch.Generator().manual_seed(config.seed)

    def step(self, batch: dict) -> dict:
        c = self.config
        features = {"obs": one_hot_view(batch["obs"]), "next_obs": one_hot_view(batch["next_obs"]),
                    "action": batch["action"], "terminated": batch["terminated"]}
        z = sample_z(self.fb, features["next_obs"], c.mix_ratio, self.z_gen)
        alpha = c.alpha if c.conservative == "vc" else 0.0
        losses = fb_losses(self.fb, self.target, features, z, c.gamma, alpha)
        loss = losses.fb + c.ortho_coef * losses.ortho + losses.conservative
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        polyak(self.target, self.fb, c.tau)
        return {"fb": losses.fb.item(), "ortho": losses.ortho.item(),
                "conservative": losses.conservative.item()}

    def weights(self) -> dict:
        return self.fb.state_dict()

    def state(self) -> dict:
        return {"fb": self.fb.state_dict(), "target": self.target.state_dict(),
                "optimizer": self.optimizer.state_dict(), "z_rng": self.z_gen.get_state()}

    def load(self, saved: dict) -> None:
        self.fb.load_state_dict(saved["fb"])
        self.target.load_state_dict(saved["target"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.z_gen.set_state(saved["z_rng"])


def train_fb(config: FBConfig, dataset: Path | str, out: Path | None = None,
             device: str = "cpu", checkpoint_every: int = 500, resume: bool = False,
             force: bool = False, quiet: bool = False, threads: int = 0,
             tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped)."""
    return train_on_dataset("fb", config, dataset, Learner, FIELDS, _status, _scalars,
                            out=out, device=device, checkpoint_every=checkpoint_every,
                            resume=resume, force=force, quiet=quiet, threads=threads,
                            tensorboard=tensorboard)


def _status(recent: list[dict]) -> str:
    r = recent_means(recent)
    return f"fb {r['fb']:.4f}  ortho {r['ortho']:.3f}  vc {r['conservative']:.4f}"


def _scalars(recent: list[dict]) -> dict:
    r = recent_means(recent)
    return {"loss/fb": r["fb"], "loss/ortho": r["ortho"], "loss/conservative": r["conservative"]}
