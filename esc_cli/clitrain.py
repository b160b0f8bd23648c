"""The commands of the training stages on the dataset alone, `esc train-fb` and
`esc train-idm` (registered by cli): one command made per stage by
:func:`dataset_stage_command`."""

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
from esc_cli.pretrain import fb, idm


def dataset_stage_command(config_cls, train, doc: str):
    """The command of the stage function ``train`` (:func:`esc_cli.pretrain.datastage.
    train_on_dataset`'s callers): its config's options, the runtime options and the artifact
    tail."""

    @user_errors
    @writes_artifact("dataset")
    @config_options(config_cls)
    def command(
        dataset: DatasetIn,
        config,
        device: Device = "cpu",
        checkpoint_every: CheckpointEvery = 500,
        resume: Resume = False,
        threads: Threads = 0,
        tensorboard: Tensorboard = True,
        *,
        output: Output,
    ) -> None:
        artifact, skipped = train(
            config, dataset, out=output.out, device=device, checkpoint_every=checkpoint_every,
            resume=resume, force=output.force, quiet=output.as_json, threads=threads,
            tensorboard=tensorboard,
        )
        output.report(artifact, skipped)

    command.__doc__ = doc
    return command


train_fb = dataset_stage_command(
    fb.FBConfig, fb.train_fb,
    "Train forward-backward representations F(x, a, z), B(x') on the dataset (FB, or VC-FB "
    "with --conservative vc): what dqn-fb reuses.")
train_idm = dataset_stage_command(
    idm.IDMConfig, idm.train_idm,
    "Train an inverse-dynamics encoder phi(x) on the dataset (a head on [phi(x), phi(x')] "
    "predicts the action): the embedding E3B's bonus reads (bonus_over=e3b-idm).")
