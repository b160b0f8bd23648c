"""`esc train-vae`: a VAE on the 7x7x3 view whose encoder mean is the feature phi (Sec. 3.1).

One-hot cells in, a categorical reconstruction (object, colour, state per cell) out, a
Gaussian latent of ``latent_dim``. Random mini-batches stream from the zarr store
(:class:`esc_cli.base.data.RandomBatches`), so memory does not grow with the dataset. A
checkpoint (model, optimizer, step, RNG, loader position) is written into the artifact's
partial directory every ``checkpoint_every`` steps; ``resume`` continues from it exactly.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from esc_cli.base.artifacts import Artifact, ArtifactWriter, EscError, damaged, open_artifact
from esc_cli.base.console import progress
from esc_cli.base.data import (
    OBS_SHAPE,
    LoaderState,
    RandomBatches,
    iter_batches,
    open_dataset,
    split,
)
from esc_cli.base.tblog import ScalarLog
from esc_cli.pretrain.networks import CATEGORIES, CHANNELS, VAE, torch_threads

MODEL_FILE = "model.safetensors"
CHECKPOINT = "checkpoint.pt"
LOG_EVERY = 50  # steps between TensorBoard points of the training stages


@dataclass(frozen=True)
class VAEConfig:
    latent_dim: int = 32
    hidden: int = 256
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    beta: float = 1.0  # weight of the KL term (1 = the ELBO)
    seed: int = 0
    holdout: float = 0.1  # last fraction of each domain's rows, never trained on
    eval_per_domain: int = 500  # held-out rows per domain used for the metrics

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
def resolve_device(device: str) -> torch.device:
    if device == "cpu":
        return torch.device("cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise EscError(f"--device {device}: no CUDA device here; use --device cpu")
        return torch.device(device)
    raise EscError(f"--device {device}: must be cpu or cuda")


def check_runtime(checkpoint_every: int, threads: int) -> None:
    """Validate the options that do not change the result."""
    if checkpoint_every < 1:
        raise EscError(f"--checkpoint-every {checkpoint_every}: must be at least 1")
    if threads < 0:
        raise EscError(f"--threads {threads}: must be 0 (torch's default) or more")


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


def save_checkpoint(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def to_tensor(batch: dict, device: torch.device) -> dict:
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


class Rate:
    """Samples per second since the previous call (for the TensorBoard curves)."""

    def __init__(self, step: int, per_step: int):
        self.step, self.per_step, self.time = step, per_step, time.perf_counter()

    def __call__(self, step: int) -> float | None:
        now = time.perf_counter()
        seconds, steps = now - self.time, step - self.step
        self.step, self.time = step, now
        return steps * self.per_step / seconds if seconds > 0 and steps > 0 else None


# -- loading -------------------------------------------------------------------------------
def load_trained(artifact: Artifact | str | Path, kind: str, build) -> tuple[Artifact, object]:
    """Open a trained artifact of ``kind`` and load its weights into ``build(config)``."""
    if not isinstance(artifact, Artifact):
        artifact = open_artifact(artifact, kind=kind)
    if artifact.kind != kind:
        raise EscError(f"{artifact.path}: is a {artifact.kind} artifact, not a {kind}")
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
    existing = writer.existing()
    if existing is not None:
        return existing, True
    loader = RandomBatches(group, train_ranges, config.batch_size, ("obs",), seed=config.seed)
    can_resume = resume and writer.resumable() and not force
    partial = writer.begin()
    checkpoint = partial / CHECKPOINT

    torch.manual_seed(config.seed)
    model = VAE(config.latent_dim, config.hidden).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    step = 0
    if can_resume and checkpoint.is_file():
        saved = torch.load(checkpoint, map_location=dev, weights_only=False)
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        step = saved["step"]
        loader.state = LoaderState(**saved["loader"])
        set_rng_state(saved["rng"], dev)
    resumed_from = step

    losses: list[float] = []
    t0 = time.perf_counter()
    log = ScalarLog(partial, tensorboard, resume_step=step)
    with log, progress(quiet) as bar:
        task = bar.add_task("train-vae", total=config.steps, completed=step,
                            status=f"resumed at step {step}" if step else "")
        batches = iter(loader)
        rate = Rate(step, config.batch_size)
        while step < config.steps:
            obs = to_tensor(next(batches), dev)["obs"]  # (B,7,7,3) uint8
            loss, parts = model.loss(obs, beta=config.beta)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            step += 1
            losses.append(loss.item())
            if step % 25 == 0 or step == config.steps:
                bar.update(task, completed=step, status=(
                    f"-elbo {np.mean(losses[-25:]):.2f}  nll {parts['nll']:.2f}  "
                    f"kl {parts['kl']:.2f}"))
            if step % LOG_EVERY == 0 or step == config.steps:
                log.scalars(step, {"loss/neg_elbo": np.mean(losses[-LOG_EVERY:]),
                                   "loss/recon_nll": parts["nll"], "loss/kl": parts["kl"],
                                   "train/samples_per_s": rate(step)})
            if step % checkpoint_every == 0 and step < config.steps:
                save_checkpoint(checkpoint, {
                    "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "step": step, "loader": asdict(loader.state), "rng": rng_state(dev)})
        batches.close()
        seconds = time.perf_counter() - t0
        held = read_ranges(group, eval_ranges(heldout, config.eval_per_domain), ("obs",))["obs"]
        metrics = evaluate(model, held, dev, seed=config.seed)
        log.scalars(step, {f"heldout/{k}": v for k, v in metrics.items()})
    trained = (step - resumed_from) * config.batch_size
    writer.metrics = {
        **{k: round(v, 5) for k, v in metrics.items()},
        "train_loss_last": round(float(np.mean(losses[-100:])), 5) if losses else None,
        "heldout_samples": len(held),
        "steps": step,
        "steps_resumed_from": resumed_from,
        "seconds": round(seconds, 3),
        "samples_per_s": round(trained / seconds, 1) if seconds > 0 else None,
        "loader_rows_read": loader.rows_read,
    }
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(partial / MODEL_FILE))
    writer.shapes = {k: list(v.shape) for k, v in state.items()}
    writer.dtypes = {k: str(v.dtype).removeprefix("torch.") for k, v in state.items()}
    checkpoint.unlink(missing_ok=True)
    return writer.commit(), False

