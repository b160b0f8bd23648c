"""E3B's exploration bonus over a pre-trained embedding (Henaff, Raileanu, Jiang &
Rocktäschel, *Exploration via Elliptical Episodic Bonuses*, NeurIPS 2022), in the ``bonus``
family (``bonus_over=e3b-*``).

Within an episode, each seed keeps C_t = lambda I + sum_{s<=t} phi(x_s) phi(x_s)^T over the
views seen so far, and a view x_t earns, on top of the task's reward in training only,

    b_t = kappa_t * phi(x_t)^T C_{t-1}^{-1} phi(x_t)

C^{-1} updated by Sherman-Morrison after each step and reset to I / lambda when the
episode ends (E3B's bonus is episodic by definition, whatever ``bonus_scope`` says).
``e3b_norm`` is E3B's ``reward_norm=int``: each raw phi^T C^{-1} phi is divided by the
running standard deviation of every raw bonus the seed has earned so far in the run (itself
included; left as it is while that is 0), so kappa weighs a bonus of unit spread whatever
the scale of phi, the same for a pre-trained encoder and its random control. A view
seen n times before in the episode, with a one-dimensional phi = 1, earns 1 / (lambda + n).
E3B learns phi online by inverse dynamics; here phi is frozen and pre-trained on the
reward-free data, where actions are uniform, so inverse dynamics is unbiased:

- ``e3b-vae``: the frozen VAE's mean encoding (the set's, through its lineage);
- ``e3b-idm``: an inverse-dynamics encoder trained on the dataset (``esc train-idm``,
  given by ``esc finetune --idm``);
- ``e3b-random``: the control: the set's VAE's encoder architecture at freshly drawn
  random weights (one fixed draw for every run), frozen: the shape stays, the pre-training
  goes.
"""

from __future__ import annotations

import numpy as np
import torch

from esc_cli.rl.schedules import annealed

E3B_OVER = ("e3b-vae", "e3b-idm", "e3b-random")
RANDOM_ENCODER_SEED = 31_337  # the control's encoder: one fixed draw for every run


def is_e3b(hyper) -> bool:
    return getattr(hyper, "bonus", 0.0) > 0 and hyper.bonus_over in E3B_OVER


def encoder(hyper, pretrained):
    """phi: (B, 7, 7, 3) views -> (B, d), frozen, for ``hyper.bonus_over``."""
    if hyper.bonus_over == "e3b-vae":
        return pretrained.vae.encode_mean
    if hyper.bonus_over == "e3b-idm":
        return pretrained.idm.encode
    from esc_cli.pretrain.networks import VAE

    trained = pretrained.vae
    with torch.random.fork_rng():  # the run's own torch stream stays untouched
        torch.manual_seed(RANDOM_ENCODER_SEED)
        random_vae = VAE(trained.latent_dim, trained.encoder[0].out_features).eval()
    return random_vae.encode_mean


class EllipticalBonus:
    """Each seed's inverse covariance C^{-1} (d, d) over its episode so far."""

    def __init__(self, hyper, seeds: list[int], features: torch.Tensor, dim: int):
        self.hyper, self.features, self.dim = hyper, features, dim
        self.inverse = [self.fresh() for _ in seeds]
        self.moments = [np.zeros(3) for _ in seeds]  # per seed: count, mean, sum of squares

    def fresh(self) -> np.ndarray:
        return np.eye(self.dim) / self.hyper.e3b_lambda

    def key(self, i: int, view: np.ndarray, view_id: int, protos, action: int) -> np.ndarray:
        """phi(x) (d,) of the seed's view: its row of the view table's ``e3b`` feature."""
        return self.features()[view_id].double().numpy()

    def rewards(self, step: int, keys: list[np.ndarray]) -> np.ndarray:
        kappa = annealed(self.hyper.bonus, self.hyper.bonus_steps, step)
        out = np.zeros(len(keys))
        for i, phi in enumerate(keys):
            u = self.inverse[i] @ phi
            b = float(phi @ u)
            self.inverse[i] -= np.outer(u, u) / (1.0 + b)  # C + phi phi^T, inverted
            out[i] = kappa * (self.normalized(i, b) if self.hyper.e3b_norm else b)
        return out

    def normalized(self, i: int, b: float) -> float:
        """b over the running std of seed i's raw bonuses, b included (Welford's update)."""
        m = self.moments[i]
        m[0] += 1
        delta = b - m[1]
        m[1] += delta / m[0]
        m[2] += delta * (b - m[1])
        std = np.sqrt(m[2] / m[0])
        return b / std if std > 0 else b

    def episode_ended(self, i: int) -> None:
        self.inverse[i] = self.fresh()

    def state(self) -> dict:
        return {"inverse": [m.copy() for m in self.inverse],
                "moments": [m.copy() for m in self.moments]}

    def load_state(self, state: dict) -> None:
        self.inverse = [np.array(m) for m in state["inverse"]]
        self.moments = [np.array(m) for m in state["moments"]]
