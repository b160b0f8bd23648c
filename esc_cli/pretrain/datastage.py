"""A training stage of mini-batch steps on the reward-free dataset (train-fb, train-idm):
the dataset opened and cut to ``--samples``, the artifact's writer, the learner inside the
stage skeleton (:func:`esc_cli.base.stage.train_steps`), its weights and metrics.

A learner is built as ``learner(config, device)`` and has ``step(batch) -> dict`` (the
step's numbers), ``state()`` / ``load(saved)`` (its checkpoint) and ``weights()``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from esc_cli.base.artifacts import Artifact, EscError, open_artifact
from esc_cli.base.configfields import recorded
from esc_cli.base.data import RandomBatches, open_dataset
from esc_cli.base.device import resolve_device, torch_threads
from esc_cli.base.stage import Stage, check_runtime, recent_means, restore_steps, train_steps
from esc_cli.base.writer import ArtifactWriter
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.pretrain.embodied_set import fit_ranges


def train_on_dataset(kind: str, config, dataset: Path | str, learner: Callable, fields: tuple,
                     status: Callable, scalars: Callable, metrics: dict | None = None, *,
                     out: Path | None, device: str, checkpoint_every: int, resume: bool,
                     force: bool, quiet: bool, threads: int, tensorboard: bool
                     ) -> tuple[Artifact, bool]:
    """Run the ``kind`` stage (``esc train-<kind>``); returns the artifact and whether it
    already existed (skipped). ``metrics``: fixed numbers added to the manifest's."""
    config.validate()
    check_runtime(checkpoint_every, threads)
    with torch_threads(threads):
        dev = resolve_device(device)
        ds = open_artifact(dataset, kind="dataset")
        n_domains, per_domain = int(ds.config["domains"]), int(ds.config["samples_per_domain"])
        if config.samples > n_domains * per_domain:
            raise EscError(f"--samples {config.samples}: the dataset holds only "
                           f"{n_domains * per_domain}; choose at most that (0 = all)")
        ranges = fit_ranges(n_domains, per_domain, config.samples or n_domains * per_domain)
        writer = ArtifactWriter(kind, {**recorded(config), "n_actions": N_ACTIONS},
                                inputs={"dataset": ds}, out=out, force=force,
                                runtime={"device": str(dev), "checkpoint_every":
                                         checkpoint_every, "tensorboard": tensorboard})
        if (existing := writer.existing()) is not None:
            return existing, True
        loader = RandomBatches(open_dataset(ds), ranges, config.batch_size, fields,
                               seed=config.seed)
        stage = Stage(writer, f"train-{kind}", config.steps, quiet=quiet,
                      tensorboard=tensorboard)
        saved = stage.begin(resume, map_location=dev)
        model = learner(config, dev)
        if saved is not None:
            model.load(saved)
        step = restore_steps(saved, loader, dev)
        with stage.running(step):
            history, loop = train_steps(stage, loader, step, dev, model.step,
                                        checkpoint_every=checkpoint_every, state=model.state,
                                        status=status, scalars=scalars)
        writer.metrics = {**{f"train_{k}_last": round(v, 5)
                             for k, v in recent_means(history[-100:]).items()},
                          **(metrics or {}),
                          "training_samples": sum(b - a for a, b in ranges), **loop}
        stage.save_weights(model.weights())
        return stage.commit(), False
