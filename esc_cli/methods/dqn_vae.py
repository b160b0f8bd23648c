"""``dqn-vae``: DQN on [phi_VAE(x), z], the pre-trained VAE's mean encoding of the view,
frozen, in place of the raw view (the paper's baseline that reuses the VAE alone)."""

from __future__ import annotations

from dataclasses import dataclass

from esc_cli.methods.dqn import DQN, DQNHyper


@dataclass(frozen=True)
class DQNVAEHyper(DQNHyper):
    """``dqn-vae``: DQN on [phi_VAE(x), z], the VAE frozen."""


class DQNVAE(DQN):
    name = "dqn-vae"
    rate = 1100
    in_paper = True
    Hyper = DQNVAEHyper
    needs = ("vae",)
    cite = "Jin, Zhang & Luo (the paper's baseline on the frozen VAE)"
    summary = "DQN on the frozen VAE's encoding phi(x) and z"

    @classmethod
    def features(cls, hyper, pretrained) -> dict:
        return {"phi": pretrained.vae.encode_mean}  # computed once per distinct view

    def x_dim(self) -> int:  # its x is phi_VAE(x), whatever obs_encoding says
        return int(self.views.values["phi"].shape[1])

    def x_of(self, obs_views, obs_ids):
        return self.views.values["phi"][obs_ids]  # (N, B, d)
