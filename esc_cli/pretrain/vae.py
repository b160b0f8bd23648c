"""`esc train-vae`: a VAE on the 7x7x3 view whose encoder mean is the feature phi (Sec. 3.1).

One-hot cells in, a categorical reconstruction (object, colour, state per cell) out, a
Gaussian latent of ``latent_dim``. Random mini-batches stream from the zarr store
(:class:`esc_cli.base.data.RandomBatches`), so memory does not grow with the dataset. A
checkpoint (model, optimizer, step, RNG, loader position) is written into the artifact's
partial directory every ``checkpoint_every`` steps; ``resume`` continues from it exactly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from esc_cli.base.artifacts import Artifact, EscError, article, damaged, open_artifact
from esc_cli.base.data import OBS_SHAPE, RandomBatches, iter_batches, open_dataset, split
from esc_cli.base.device import resolve_device, torch_threads
from esc_cli.base.options import option
from esc_cli.base.stage import MODEL_FILE, Stage, check_runtime, restore_steps, train_steps
from esc_cli.base.writer import ArtifactWriter
from esc_cli.pretrain.networks import CATEGORIES, CHANNELS, VAE


@dataclass(frozen=True)
class VAEConfig:
    """train-vae's options (each field with an ``option`` is a flag of ``esc train-vae``)."""

    latent_dim: int = option(32, "Size d of the latent phi.")
    hidden: int = option(256, "Width of the MLP layers.")
    steps: int = option(3000, "Gradient steps.")
    batch_size: int = option(256, "Samples per mini-batch.")
    lr: float = option(1e-3, "Adam learning rate.")
    beta: float = option(1.0, "Weight of the KL term (1 = ELBO).")
    seed: int = option(0, "Seed of init, batches and sampling.")
    # the last fraction of each domain's rows, never trained on
    holdout: float = option(0.1, "Held-out fraction of each domain.")
    eval_per_domain: int = 500  # held-out rows per domain for the metrics: not an option

    def validate(self) -> None:
        for name in ("latent_dim", "hidden", "steps", "batch_size", "eval_per_domain"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at "
                               "least 1")
        if not self.lr > 0:
            raise EscError(f"--lr {self.lr}: must be positive")
        if not self.beta >= 0:
            raise EscError(f"--beta {self.beta}: must be 0 or more")
        if not 0 < self.holdout < 1:
            raise EscError(f"--holdout {self.holdout}: must be between 0 and 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")


# -- shared by the training stages ------------------------------------------------------------
def dataset_layout(dataset: Artifact, holdout: float) -> tuple[int, int, list, list]:
    """(domains M, samples per domain S, train ranges, held-out ranges), checked."""
    shapes = dataset.manifest.get("shapes", {})
    if tuple(shapes.get("obs", [None])[1:]) != OBS_SHAPE:
        raise EscError(f"{dataset.path}: observations of shape {shapes.get('obs')}, expected "
                       f"(n, {', '.join(map(str, OBS_SHAPE))})")
    n_domains = int(dataset.config["domains"])
    per_domain = int(dataset.config["samples_per_domain"])
    held = int(np.ceil(holdout * per_domain))
    if held < 2 or per_domain - held < 1:
        raise EscError(f"--holdout {holdout}: leaves {held} held-out and {per_domain - held} "
                       f"training rows of the {per_domain} per domain; need 2+ and 1+")
    train, heldout = split(n_domains, per_domain, holdout)
    return n_domains, per_domain, train, heldout


def eval_ranges(heldout: list, per_domain: int) -> list:
    """The first ``per_domain`` rows of each domain's held-out range."""
    return [(a, min(b, a + per_domain)) for a, b in heldout]


def read_ranges(group, ranges: list, fields: tuple[str, ...]) -> dict:
    parts = [next(iter_batches(group, b - a, a, b, fields)) for a, b in ranges]
    return {k: np.concatenate([p[k] for p in parts]) for k in fields}


# -- loading -------------------------------------------------------------------------------
def load_trained(artifact: Artifact | str | Path, kind: str, build) -> tuple[Artifact, object]:
    """Open a trained artifact of ``kind`` and load its weights into ``build(config)``."""
    if not isinstance(artifact, Artifact):
        artifact = open_artifact(artifact, kind=kind)
    if artifact.kind != kind:
        raise EscError(f"{artifact.path}: is {article(artifact.kind)} {artifact.kind} artifact, "
                       f"not {article(kind)} {kind}")
    weights = artifact.path / MODEL_FILE
    if not weights.is_file():
        raise damaged(artifact.path, f"{MODEL_FILE} is missing", "train it again")
    artifact.check_hash(MODEL_FILE)
    model = build(artifact.config)
    try:
        model.load_state_dict(load_file(str(weights)))
    except Exception as err:  # noqa: BLE001 - any failure here means damaged weights
        raise damaged(artifact.path, f"{MODEL_FILE} cannot be loaded ({err})",
                      "train it again") from None
    return artifact, model


def load_vae(vae_artifact: Artifact | str | Path, device: str = "cpu") -> VAE:
    """The trained VAE of a vae artifact, in eval mode."""
    _, model = load_trained(vae_artifact, "vae", lambda config: VAE(
        latent_dim=int(config["latent_dim"]), hidden=int(config["hidden"])))
    return model.to(device).eval()


def check_vae_fits(vae: Artifact, dataset: Artifact) -> None:
    """Refuse a vae trained on another observation layout than this dataset's."""
    config = vae.config
    obs_shape = tuple(dataset.manifest.get("shapes", {}).get("obs", [None])[1:])
    if tuple(config.get("obs_shape", ())) != obs_shape or obs_shape != OBS_SHAPE:
        raise EscError(f"{vae.path}: this vae was trained on views of shape "
                       f"{config.get('obs_shape')}, the dataset holds {list(obs_shape)}; "
                       "train a vae on this dataset")
    if list(config.get("categories", ())) != list(CATEGORIES):
        raise EscError(f"{vae.path}: this vae one-hot encodes {config.get('categories')} "
                       f"categories per channel, this esc uses {list(CATEGORIES)}; retrain it")
    if "latent_dim" not in config or "hidden" not in config:
        raise EscError(f"{vae.path}: the vae manifest lacks latent_dim/hidden; it is damaged")


# -- evaluation ------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(model: VAE, obs: np.ndarray, device: torch.device, seed: int,
             batch_size: int = 1024) -> dict:
    """Held-out ELBO (nats per sample, one z sample) and per-channel accuracy of the
    reconstruction decoded from the encoder mean."""
    model.eval()
    generator = torch.Generator(device=device).manual_seed(seed)
    elbo, nll, kl, correct = 0.0, 0.0, 0.0, np.zeros(3)
    for i in range(0, len(obs), batch_size):
        x = torch.from_numpy(obs[i:i + batch_size]).to(device)  # (b,7,7,3)
        loss, parts = model.loss(x, generator=generator)
        elbo -= loss.item() * len(x)
        nll += parts["nll"] * len(x)
        kl += parts["kl"] * len(x)
        logits = model.decode(model.encode_mean(x))  # [(b,49,n_c)]
        cells = x.long().view(len(x), -1, 3)
        for c, channel_logits in enumerate(logits):
            correct[c] += (channel_logits.argmax(-1) == cells[..., c]).float().mean(1).sum().item()
    n = len(obs)
    model.train()
    metrics = {"elbo": elbo / n, "recon_nll": nll / n, "kl": kl / n}
    for c, name in enumerate(CHANNELS):
        metrics[f"recon_accuracy_{name}"] = correct[c] / n
    return metrics


# -- the stage -------------------------------------------------------------------------------
def train_vae(config: VAEConfig, dataset: Path | str, out: Path | None = None,
              device: str = "cpu", checkpoint_every: int = 500, resume: bool = False,
              force: bool = False, quiet: bool = False, threads: int = 0,
              tensorboard: bool = True) -> tuple[Artifact, bool]:
    """Run the stage; returns the artifact and whether it already existed (skipped).
    ``tensorboard``: write TensorBoard event files into the artifact (not part of its id)."""
    config.validate()
    check_runtime(checkpoint_every, threads)
    with torch_threads(threads):
        return _train_vae(config, dataset, out, device, checkpoint_every, resume, force, quiet,
                          tensorboard)


def _train_vae(config: VAEConfig, dataset: Path | str, out: Path | None, device: str,
               checkpoint_every: int, resume: bool, force: bool, quiet: bool,
               tensorboard: bool) -> tuple[Artifact, bool]:
    dev = resolve_device(device)
    ds = open_artifact(dataset, kind="dataset")
    group = open_dataset(ds)
    n_domains, per_domain, train_ranges, heldout = dataset_layout(ds, config.holdout)
    full_config = {**asdict(config), "obs_shape": list(OBS_SHAPE), "categories": list(CATEGORIES)}
    writer = ArtifactWriter("vae", full_config, inputs={"dataset": ds}, out=out, force=force,
                            runtime={"device": str(dev), "checkpoint_every": checkpoint_every,
                                     "tensorboard": tensorboard})
    if (existing := writer.existing()) is not None:
        return existing, True
    loader = RandomBatches(group, train_ranges, config.batch_size, ("obs",), seed=config.seed)
    stage = Stage(writer, "train-vae", config.steps, quiet=quiet, tensorboard=tensorboard)
    saved = stage.begin(resume, map_location=dev)

    torch.manual_seed(config.seed)
    model = VAE(config.latent_dim, config.hidden).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    if saved is not None:
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
    step = restore_steps(saved, loader, dev)

    def one_step(batch: dict) -> dict:
        loss, parts = model.loss(batch["obs"], beta=config.beta)  # (B,7,7,3) uint8 views
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return {"loss": loss.item(), **parts}

    with stage.running(step):
        history, loop = train_steps(
            stage, loader, step, dev, one_step, checkpoint_every=checkpoint_every,
            state=lambda: {"model": model.state_dict(), "optimizer": optimizer.state_dict()},
            status=_status, scalars=_scalars)
        held = read_ranges(group, eval_ranges(heldout, config.eval_per_domain), ("obs",))["obs"]
        metrics = evaluate(model, held, dev, seed=config.seed)
        stage.log.scalars(loop["steps"], {f"heldout/{k}": v for k, v in metrics.items()})
    losses = [h["loss"] for h in history[-100:]]
    writer.metrics = {
        **{k: round(v, 5) for k, v in metrics.items()},
        "train_loss_last": round(float(np.mean(losses)), 5) if losses else None,
        "heldout_samples": len(held),
        **loop,
    }
    stage.save_weights(model.state_dict())
    return stage.commit(), False


def _status(recent: list[dict]) -> str:
    """The progress bar: -ELBO over the last steps, the last step's NLL and KL."""
    return (f"-elbo {np.mean([h['loss'] for h in recent]):.2f}  nll {recent[-1]['nll']:.2f}  "
            f"kl {recent[-1]['kl']:.2f}")


def _scalars(recent: list[dict]) -> dict:
    return {"loss/neg_elbo": np.mean([h["loss"] for h in recent]),
            "loss/recon_nll": recent[-1]["nll"], "loss/kl": recent[-1]["kl"]}
