"""`esc train-sf`: domain-invariant successor features psi(x, a) (Sec. 3.2, Appendix A).

Per step, on a random mini-batch (x, a, x', Y) streamed from the zarr store:

- TD: delta = phi(x) + gamma * mean_a' psi_target(x', a') - psi(x, a), with phi the frozen
  VAE encoder mean (``cumulant="current"``, Eq. 2-3; ``"next"`` uses phi(x'), Eq. 1), pi0
  uniform (the exact mean over the 6 actions), psi_target a Polyak
  copy of psi; the loss is the mean over batch and dims of delta^2.
- MI upper bound I(psi; Y): a domain classifier q(Y | psi) learns to predict the domain;
  psi receives the classifier's gradient through a gradient-reversal layer scaled by
  lambda_u, so it learns to fool it (the min-max of Appendix A in one backward pass).
- MI lower bound I(psi; x) within each domain: a discriminator T(x, psi) separates joint
  pairs from pairs whose psi comes from another sample of the *same* domain (Deep InfoMax,
  Jensen-Shannon form); psi receives the gradient of that estimate scaled by lambda_l.

The classifier and the discriminator always train (with their own full gradient), so the
MI estimate and the adversary's accuracy are measured even when a lambda is 0; lambda only
scales what reaches psi. Both heads see (1 - gamma) * psi, which has the scale of phi.
"""

from __future__ import annotations

import copy
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from esc_cli.base.artifacts import Artifact, EscError, open_artifact
from esc_cli.base.configfields import recorded
from esc_cli.base.data import RandomBatches, open_dataset
from esc_cli.base.device import resolve_device, to_tensor, torch_threads
from esc_cli.base.options import option
from esc_cli.base.seeding import PROBE_SPLIT, SF_EVAL_SHUFFLE, seed_rng
from esc_cli.base.stage import Stage, check_runtime, recent_means, restore_steps, train_steps
from esc_cli.base.writer import ArtifactWriter
from esc_cli.pretrain.networks import (
    N_ACTIONS,
    DomainClassifier,
    JSDDiscriminator,
    SFNet,
    jsd_mi,
    one_hot_view,
    polyak,
    scale_grad,
    within_domain_shuffle,
)
from esc_cli.pretrain.vae import (
    check_vae_fits,
    dataset_layout,
    eval_ranges,
    load_trained,
    load_vae,
    read_ranges,
)

FIELDS = ("obs", "action", "next_obs", "domain", "terminated")
CUMULANTS = ("current", "next")  # phi(x) (Eq. 2-3) or phi(x') (Eq. 1)
NETS = ("sf", "classifier", "discriminator", "target")  # the heads a checkpoint holds


@dataclass(frozen=True)
class SFConfig:
    """train-sf's options (each field with an ``option`` is a flag of ``esc train-sf``)."""

    gamma: float = option(0.95, "Discount of the successor features.")
    cumulant: str = option(
        "current", "TD cumulant: current = phi(x) (Eq. 2-3), next = phi(x') (Eq. 1).")
    lambda_u: float = option(1.0, "Weight of the adversarial domain term.")  # MI upper bound
    lambda_l: float = option(1.0, "Weight of the JSD MI lower bound.")  # between psi and x
    steps: int = option(3000, "Gradient steps.")
    batch_size: int = option(256, "Samples per mini-batch.")
    lr: float = option(3e-4, "Adam learning rate of psi.")
    # the domain classifier q(Y|psi) and the discriminator T(x, psi)
    head_lr: float = option(1e-3, "Learning rate of q(Y|psi) and T(x, psi).")
    hidden: int = option(256, "Width of the psi MLP layers.")
    head_hidden: int = 128  # width of the two heads: not an option
    tau: float = option(0.01, "Polyak rate of the target network.")
    seed: int = option(0, "Seed of init, batches and shuffles.")
    holdout: float = option(0.1, "Held-out fraction of each domain.")
    eval_per_domain: int = 500  # held-out rows per domain for the metrics: not an option
    # ours, not the paper's, each recorded only when set
    adversary_norm: bool = option(
        False, "Ours: the adversary sees psi standardised (BatchNorm), as a domain probe.",
        added=True)
    adversary_steps: int = option(
        1, "Ours: the adversary's own steps per psi step (1: the paper's joint step).",
        added=True)

    def validate(self) -> None:
        for name in ("steps", "batch_size", "hidden", "head_hidden", "eval_per_domain",
                     "adversary_steps"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at "
                               "least 1")
        if self.batch_size < 2:
            raise EscError(f"--batch-size {self.batch_size}: must be at least 2")
        if self.cumulant not in CUMULANTS:
            raise EscError(f"--cumulant {self.cumulant}: must be one of "
                           f"{', '.join(CUMULANTS)}")
        if not 0 <= self.gamma < 1:
            raise EscError(f"--gamma {self.gamma}: must be in [0, 1)")
        for name in ("lambda_u", "lambda_l"):
            if not getattr(self, name) >= 0:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be 0 "
                               "or more")
        if not self.lr > 0:
            raise EscError(f"--lr {self.lr}: must be positive")
        if not self.head_lr > 0:
            raise EscError(f"--head-lr {self.head_lr}: must be positive")
        if not 0 < self.tau <= 1:
            raise EscError(f"--tau {self.tau}: must be in (0, 1]")
        if not 0 < self.holdout < 1:
            raise EscError(f"--holdout {self.holdout}: must be between 0 and 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")


def load_sf(sf_artifact: Artifact | str | Path, device: str = "cpu") -> SFNet:
    """The trained psi network of an sf artifact, in eval mode."""
    _, model = load_trained(sf_artifact, "sf", lambda config: SFNet(
        latent_dim=int(config["latent_dim"]), hidden=int(config["hidden"]),
        n_actions=int(config.get("n_actions", N_ACTIONS))))
    return model.to(device).eval()


# -- the losses of one step ------------------------------------------------------------------
def cumulant_views(batch: dict, cumulant: str) -> torch.Tensor:
    """The views whose phi is the TD cumulant: x (``current``) or x' (``next``)."""
    return batch["next_obs"] if cumulant == "next" else batch["obs"]


def td_target(phi: torch.Tensor, next_psi_all: torch.Tensor, terminated: torch.Tensor,
              gamma: float) -> torch.Tensor:
    """phi(x) + gamma * mean_a' psi_target(x', a'): (B,d), (B,6,d), (B,) -> (B,d)."""
    return phi + gamma * (~terminated).float().unsqueeze(-1) * next_psi_all.mean(1)


@dataclass
class Heads:
    sf: SFNet
    target: SFNet
    classifier: DomainClassifier
    discriminator: JSDDiscriminator


def step_losses(heads: Heads, phi: torch.Tensor, batch: dict, config: SFConfig,
                generator: torch.Generator) -> tuple[torch.Tensor, dict]:
    """The total loss of one step and its parts.

    total = td + CE(q(GRL_{lambda_u}(z)), Y) - I_JSD(T(x, scale_{lambda_l}(z))), z = (1-g) psi:
    the classifier and T get their full gradients, psi gets -lambda_u dCE/dz (fool q) and
    +lambda_l dI/dz (keep information about x)."""
    obs, action = batch["obs"], batch["action"]  # (B,7,7,3), (B,)
    psi = heads.sf.psi(obs, action)  # (B,d)
    with torch.no_grad():
        target = td_target(phi, heads.target(batch["next_obs"]), batch["terminated"],
                           config.gamma)  # (B,d)
    td = (target - psi).pow(2).mean()
    z = (1.0 - config.gamma) * psi  # (B,d), the scale of phi
    domain = batch["domain"].long()  # (B,)
    logits = heads.classifier(scale_grad(z, -config.lambda_u))  # (B,M)
    adversary = F.cross_entropy(logits, domain)
    z_l = scale_grad(z, config.lambda_l)
    x_one_hot = one_hot_view(obs)  # (B,980)
    shuffled = within_domain_shuffle(domain.cpu(), generator).to(z.device)  # (B,)
    mi = jsd_mi(heads.discriminator(x_one_hot, z_l), heads.discriminator(x_one_hot,
                                                                         z_l[shuffled]))
    total = td + adversary - mi
    accuracy = (logits.argmax(-1) == domain).float().mean()
    return total, {"td": td.item(), "adv_ce": adversary.item(), "mi": mi.item(),
                   "adv_acc": accuracy.item()}


def train_adversary(heads: Heads, batch: dict, config: SFConfig,
                    optimizer: torch.optim.Optimizer) -> None:
    """``adversary_steps`` > 1 (ours): the domain classifier's own steps on this batch's
    z = (1 - gamma) psi, detached, before psi's step; a best response to the current psi.
    (With one step, the classifier learns inside the joint step, as the paper has it.)"""
    with torch.no_grad():
        z = (1.0 - config.gamma) * heads.sf.psi(batch["obs"], batch["action"])  # (B,d)
    domain = batch["domain"].long()
    for _ in range(config.adversary_steps):
        optimizer.zero_grad()
        F.cross_entropy(heads.classifier(z), domain).backward()
        optimizer.step()


# -- evaluation ------------------------------------------------------------------------------
def domain_probe(features: np.ndarray, domain: np.ndarray, fit: np.ndarray, seed: int) -> float:
    """Accuracy of a fresh MLP probe (standardised inputs, one hidden layer of 128) trained
    on rows ``fit`` to predict the domain, scored on the other rows."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    probe = make_pipeline(StandardScaler(), MLPClassifier((128,), alpha=1e-3, max_iter=300,
                                                          random_state=seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        probe.fit(features[fit], domain[fit])
    return float(probe.score(features[~fit], domain[~fit]))


def probe_split(domain: np.ndarray, seed: int) -> np.ndarray:
    """(n,) bool: a seeded random half of each domain's rows, to fit the probe on."""
    rng = seed_rng(seed, PROBE_SPLIT)
    fit = np.zeros(len(domain), dtype=bool)
    for d in np.unique(domain):
        rows = np.flatnonzero(domain == d)
        fit[rng.permutation(rows)[: len(rows) // 2]] = True
    return fit


@torch.no_grad()
def evaluate(heads: Heads, vae, held: dict, config: SFConfig, device: torch.device,
             n_domains: int, batch_size: int = 1024) -> dict:
    """Held-out diagnostics: Bellman residual of the final psi, JSD MI estimate (shuffling
    within each domain), the training adversary's accuracy, and fresh domain probes on psi
    and on phi (fit on a random half of each domain's held-out rows, scored on the rest)."""
    for net in (heads.sf, heads.classifier, heads.discriminator):
        net.eval()
    generator = torch.Generator().manual_seed(config.seed + SF_EVAL_SHUFFLE)
    n = len(held["obs"])
    psi_rows, phi_rows = [], []
    td, mi, adv_correct = 0.0, 0.0, 0.0
    order = np.argsort(held["domain"], kind="stable")  # grouped by domain already; keep it
    for i in range(0, n, batch_size):
        rows = order[i:i + batch_size]
        batch = to_tensor({k: v[rows] for k, v in held.items()}, device)
        phi = vae.encode_mean(cumulant_views(batch, config.cumulant))  # (b,d)
        psi = heads.sf.psi(batch["obs"], batch["action"])  # (b,d)
        target = td_target(phi, heads.sf(batch["next_obs"]), batch["terminated"], config.gamma)
        td += (target - psi).pow(2).mean(-1).sum().item()
        z = (1.0 - config.gamma) * psi
        domain = batch["domain"].long()
        x_one_hot = one_hot_view(batch["obs"])
        shuffled = within_domain_shuffle(domain.cpu(), generator).to(device)
        mi += jsd_mi(heads.discriminator(x_one_hot, z),
                     heads.discriminator(x_one_hot, z[shuffled])).item() * len(rows)
        adv_correct += (heads.classifier(z).argmax(-1) == domain).sum().item()
        psi_rows.append(psi.cpu().numpy())
        phi_rows.append(phi.cpu().numpy())
    for net in (heads.sf, heads.classifier, heads.discriminator):
        net.train()
    domain = held["domain"][order].astype(np.int64)
    fit = probe_split(domain, config.seed)
    psi_all, phi_all = np.concatenate(psi_rows), np.concatenate(phi_rows)
    return {
        "td_loss": td / n,
        "mi_jsd": mi / n,
        "adversary_accuracy": adv_correct / n,
        "domain_probe_accuracy": domain_probe(psi_all, domain, fit, config.seed),
        "domain_probe_accuracy_phi": domain_probe(phi_all, domain, fit, config.seed),
        "chance": 1.0 / n_domains,
        "psi_std": float(psi_all.std(0).mean()),
    }


# -- the stage -------------------------------------------------------------------------------
@dataclass
class Learner:
    """What train-sf trains and its checkpoint holds: the heads, their optimizers (the
    classifier's own when ``adversary_steps`` > 1) and the within-domain shuffle's RNG."""
    config: SFConfig
    heads: Heads
    optimizer: torch.optim.Optimizer
    adversary_opt: torch.optim.Optimizer | None
    shuffle_gen: torch.Generator

    @classmethod
    def build(cls, config: SFConfig, latent_dim: int, n_domains: int,
              device: torch.device) -> Learner:
        torch.manual_seed(config.seed)
        sf = SFNet(latent_dim, config.hidden).to(device)
        heads = Heads(sf=sf, target=copy.deepcopy(sf).requires_grad_(False),
                      classifier=DomainClassifier(latent_dim, n_domains, config.head_hidden,
                                                  config.adversary_norm).to(device),
                      discriminator=JSDDiscriminator(latent_dim, config.head_hidden).to(device))
        own_steps = config.adversary_steps > 1  # the classifier then learns in its own steps
        in_joint_step = [*([] if own_steps else heads.classifier.parameters()),
                         *heads.discriminator.parameters()]
        optimizer = torch.optim.Adam([{"params": sf.parameters(), "lr": config.lr},
                                      {"params": in_joint_step, "lr": config.head_lr}])
        adversary_opt = (torch.optim.Adam(heads.classifier.parameters(), lr=config.head_lr)
                         if own_steps else None)
        return cls(config, heads, optimizer, adversary_opt,
                   torch.Generator().manual_seed(config.seed))

    def step(self, batch: dict, phi: torch.Tensor) -> dict:
        """One training step on a batch whose cumulant is ``phi`` (B,d); its numbers."""
        if self.adversary_opt is not None:
            train_adversary(self.heads, batch, self.config, self.adversary_opt)
        loss, parts = step_losses(self.heads, phi, batch, self.config, self.shuffle_gen)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        polyak(self.heads.target, self.heads.sf, self.config.tau)
        return parts

    def state(self) -> dict:
        return {**{name: getattr(self.heads, name).state_dict() for name in NETS},
                "optimizer": self.optimizer.state_dict(),
                "shuffle_rng": self.shuffle_gen.get_state(),
                **({"adversary_optimizer": self.adversary_opt.state_dict()}
                   if self.adversary_opt is not None else {})}

    def load(self, saved: dict) -> None:
        for name in NETS:
            getattr(self.heads, name).load_state_dict(saved[name])
        self.optimizer.load_state_dict(saved["optimizer"])
        if self.adversary_opt is not None:
            self.adversary_opt.load_state_dict(saved["adversary_optimizer"])
        self.shuffle_gen.set_state(saved["shuffle_rng"])


def train_sf(config: SFConfig, dataset: Path | str, vae: Path | str, out: Path | None = None,
             device: str = "cpu", checkpoint_every: int = 500, resume: bool = False,
             force: bool = False, quiet: bool = False, threads: int = 0,
             tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped).
    ``tensorboard``: write TensorBoard event files into the artifact (not part of its id)."""
    config.validate()
    check_runtime(checkpoint_every, threads)
    with torch_threads(threads):
        return _train_sf(config, dataset, vae, out, device, checkpoint_every, resume, force,
                         quiet, tensorboard)


def _train_sf(config: SFConfig, dataset: Path | str, vae: Path | str, out: Path | None,
              device: str, checkpoint_every: int, resume: bool, force: bool, quiet: bool,
              tensorboard: bool) -> tuple[Artifact, bool]:
    dev = resolve_device(device)
    ds = open_artifact(dataset, kind="dataset")
    vae_artifact = open_artifact(vae, kind="vae")
    check_vae_fits(vae_artifact, ds)
    group = open_dataset(ds)
    n_domains, per_domain, train_ranges, heldout = dataset_layout(ds, config.holdout)
    vae_net = load_vae(vae_artifact, device=str(dev))
    full_config = {**recorded(config), "latent_dim": vae_net.latent_dim, "n_domains": n_domains,
                   "n_actions": N_ACTIONS}
    writer = ArtifactWriter("sf", full_config, inputs={"dataset": ds, "vae": vae_artifact},
                            out=out, force=force,
                            runtime={"device": str(dev), "checkpoint_every": checkpoint_every,
                                     "tensorboard": tensorboard})
    if (existing := writer.existing()) is not None:
        return existing, True
    loader = RandomBatches(group, train_ranges, config.batch_size, FIELDS, seed=config.seed)
    stage = Stage(writer, "train-sf", config.steps, quiet=quiet, tensorboard=tensorboard)
    saved = stage.begin(resume, map_location=dev)
    learner = Learner.build(config, vae_net.latent_dim, n_domains, dev)
    if saved is not None:
        learner.load(saved)
    step = restore_steps(saved, loader, dev)

    def one_step(batch: dict) -> dict:
        phi = vae_net.encode_mean(cumulant_views(batch, config.cumulant))  # (B,d), frozen
        return learner.step(batch, phi)

    with stage.running(step):
        history, loop = train_steps(stage, loader, step, dev, one_step,
                                    checkpoint_every=checkpoint_every, state=learner.state,
                                    status=_status, scalars=_scalars)
        held = read_ranges(group, eval_ranges(heldout, config.eval_per_domain), FIELDS)
        metrics = evaluate(learner.heads, vae_net, held, config, dev, n_domains)
        # the MI estimate and the domain probes on held-out rows, at the last step
        stage.log.scalars(loop["steps"], {f"heldout/{k}": v for k, v in metrics.items()})
    writer.metrics = {
        **{k: v if k == "chance" else round(v, 5) for k, v in metrics.items()},
        **{f"train_{k}_last": round(v, 5) for k, v in recent_means(history[-100:]).items()},
        "heldout_samples": len(held["obs"]),
        **loop,
    }
    stage.save_weights(learner.heads.sf.state_dict())
    return stage.commit(), False


def _status(recent: list[dict]) -> str:
    r = recent_means(recent)
    return (f"td {r['td']:.4f}  mi {r['mi']:.3f}  adv_ce {r['adv_ce']:.3f}  "
            f"adv_acc {r['adv_acc']:.2f}")


def _scalars(recent: list[dict]) -> dict:
    r = recent_means(recent)
    return {"loss/td": r["td"], "loss/adversary_ce": r["adv_ce"], "train/mi_jsd": r["mi"],
            "train/adversary_accuracy": r["adv_acc"]}
