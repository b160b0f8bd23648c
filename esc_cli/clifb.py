"""`esc train-fb`: the forward-backward pre-training stage's command (registered by cli)."""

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
from esc_cli.pretrain.fb import FBConfig


@user_errors
@writes_artifact("dataset")
@config_options(FBConfig)
def train_fb(
    dataset: DatasetIn,
    config: FBConfig,
    device: Device = "cpu",
    checkpoint_every: CheckpointEvery = 500,
    resume: Resume = False,
    threads: Threads = 0,
    tensorboard: Tensorboard = True,
    *,
    output: Output,
) -> None:
    """Train forward-backward representations F(x, a, z), B(x') on the dataset (FB, or VC-FB
    with --conservative vc): what dqn-fb reuses."""
    from esc_cli.pretrain import fb as stage

    artifact, skipped = stage.train_fb(
        config, dataset, out=output.out, device=device, checkpoint_every=checkpoint_every,
        resume=resume, force=output.force, quiet=output.as_json, threads=threads,
        tensorboard=tensorboard,
    )
    output.report(artifact, skipped)
