"""`esc train-idm`: the inverse-dynamics encoder's stage command (registered by cli)."""

from __future__ import annotations

from esc_cli.clicommon import (
    CheckpointEvery,
    DatasetIn,
    Device,
    Output,
    Resume,
    Tensorboard,
    Threads,
    config_options,
    user_errors,
    writes_artifact,
)
from esc_cli.pretrain.idm import IDMConfig


@user_errors
@writes_artifact("dataset")
@config_options(IDMConfig)
def train_idm(
    dataset: DatasetIn,
    config: IDMConfig,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    *,
    output: Output,
) -> None:
    """Train an inverse-dynamics encoder phi(x) on the dataset (a head on [phi(x), phi(x')]
    predicts the action): the embedding E3B's bonus reads (bonus_over=e3b-idm)."""
    from esc_cli.pretrain import idm as stage

    artifact, skipped = stage.train_idm(
        config, dataset, out=output.out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=output.force, quiet=output.as_json, threads=threads,
        tensorboard=tensorboard,
    )
    output.report(artifact, skipped)
