"""`esc train-idm`: an inverse-dynamics encoder learned from the reward-free dataset, the
embedding E3B's bonus reads (``bonus_over=e3b-idm``, :mod:`esc_cli.rl.e3b`).

E3B (Henaff et al., NeurIPS 2022) learns phi online by inverse dynamics: phi is trained so
that an MLP on [phi(x), phi(x')] predicts the action a taken between them, so phi keeps what
the agent controls and drops what it does not. Here it is trained once on the dataset,
whose actions are uniform, so the inverse-dynamics target is unbiased. phi is the VAE
encoder's shape on the one-hot view (980 -> ``--hidden`` -> ``--hidden`` -> ``--dim``), the
head [phi(x), phi(x')] -> ``--hidden`` -> 6, the loss the cross-entropy of the taken
action. Resume, checkpoints, TensorBoard and the manifest are the stage skeleton's.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.configfields import recorded
from esc_cli.base.options import option
from esc_cli.base.stage import recent_means
from esc_cli.pretrain.datastage import train_on_dataset
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.pretrain.networks import ONE_HOT_DIM, mlp, one_hot_view
from esc_cli.pretrain.vae import load_trained

FIELDS = ("obs", "action", "next_obs")


@dataclass(frozen=True)
class IDMConfig:
    """train-idm's options (each field is a flag of ``esc train-idm``)."""

    dim: int = option(32, "Size of the embedding phi.")
    hidden: int = option(256, "Width of the encoder's and the head's layers.")
    steps: int = option(5_000, "Gradient steps.")
    batch_size: int = option(256, "Samples per mini-batch.")
    lr: float = option(1e-3, "Adam learning rate.")
    samples: int = option(0, "Train on the first N / M rows of each domain (0: all).")
    seed: int = option(0, "Seed of init and batches.")

    def validate(self) -> None:
        for name in ("dim", "hidden", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at "
                               "least 1")
        if self.samples < 0:
            raise EscError(f"--samples {self.samples}: must be 0 (all) or more")
        if not self.lr > 0:
            raise EscError(f"--lr {self.lr}: must be positive")


class IDM(nn.Module):
    """phi (the encoder) and the inverse-dynamics head on [phi(x), phi(x')]."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.encoder = mlp([ONE_HOT_DIM, hidden, hidden, dim])
        self.head = mlp([2 * dim, hidden, N_ACTIONS])

    @torch.no_grad()
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """phi(x): (B, 7, 7, 3) views -> (B, dim)."""
        return self.encoder(one_hot_view(obs))

    def logits(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.encoder(one_hot_view(obs)),
                                    self.encoder(one_hot_view(next_obs))], dim=-1))


def build_idm(config: dict | IDMConfig) -> IDM:
    c = config if isinstance(config, dict) else recorded(config)
    return IDM(int(c["dim"]), int(c["hidden"]))


def load_idm(idm_artifact: Artifact | str | Path, device: str = "cpu") -> IDM:
    """The encoder and head of an idm artifact, in eval mode, frozen."""
    _, model = load_trained(idm_artifact, "idm", build_idm)
    return model.to(device).eval().requires_grad_(False)


class Learner:
    def __init__(self, config: IDMConfig, device: torch.device):
        torch.manual_seed(config.seed)
        self.model = build_idm(config).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr)

    def step(self, batch: dict) -> dict:
        logits = self.model.logits(batch["obs"], batch["next_obs"])
        loss = F.cross_entropy(logits, batch["action"].long())
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        accuracy = (logits.argmax(-1) == batch["action"].long()).float().mean()
        return {"ce": loss.item(), "accuracy": accuracy.item()}

    def weights(self) -> dict:
        return self.model.state_dict()

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load(self, saved: dict) -> None:
        self.model.load_state_dict(saved["model"])
        self.optimizer.load_state_dict(saved["optimizer"])


def train_idm(config: IDMConfig, dataset: Path | str, out: Path | None = None,
              device: str = "cpu", checkpoint_every: int = 500, resume: bool = False,
              force: bool = False, quiet: bool = False, threads: int = 0,
              tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped)."""
    return train_on_dataset("idm", config, dataset, Learner, FIELDS, _status, _scalars,
                            {"chance": round(1 / N_ACTIONS, 5)}, out=out, device=device,
                            checkpoint_every=checkpoint_every, resume=resume, force=force,
                            quiet=quiet, threads=threads, tensorboard=tensorboard)


def _status(recent: list[dict]) -> str:
    r = recent_means(recent)
    return f"ce {r['ce']:.4f}  accuracy {r['accuracy']:.3f}"


def _scalars(recent: list[dict]) -> dict:
    r = recent_means(recent)
    return {"loss/ce": r["ce"], "train/accuracy": r["accuracy"]}
