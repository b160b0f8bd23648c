"""The training-stage skeleton (esc_cli.base.stage): an exception leaves nothing unless a
checkpoint is worth resuming, a resumed loop ends where an unbroken one does, the commit."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from esc_cli.base.artifacts import EscError
from esc_cli.base.data import RandomBatches, open_dataset, split
from esc_cli.base.device import resolve_device
from esc_cli.base.stage import (
    CHECKPOINT,
    MODEL_FILE,
    PROGRESS,
    Stage,
    read_progress,
    restore_steps,
    train_steps,
)
from esc_cli.base.writer import ArtifactWriter

CPU = torch.device("cpu")


def writer(out, **kwargs) -> ArtifactWriter:
    return ArtifactWriter("vae", {"toy": 1}, out=out, **kwargs)


def test_an_error_before_any_checkpoint_leaves_nothing(tmp_path):
    stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True)
    assert stage.begin(resume=False) is None
    assert stage.partial.is_dir()
    with pytest.raises(RuntimeError), stage.running(0):
        stage.show(3, "step 3")
        raise RuntimeError("boom")
    assert not stage.partial.exists() and not (tmp_path / "a").exists()


def test_an_error_after_a_checkpoint_keeps_it_for_resume(tmp_path):
    stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True)
    stage.begin(resume=False)
    with pytest.raises(KeyboardInterrupt), stage.running(0):
        stage.save(4, {"step": 4, "w": torch.arange(3)})
        raise KeyboardInterrupt
    assert (stage.partial / CHECKPOINT).is_file() and read_progress(stage.partial) == 4
    saved = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True).begin(resume=True)
    assert saved["step"] == 4 and torch.equal(saved["w"], torch.arange(3))


def test_without_resume_or_with_force_a_stale_checkpoint_goes(tmp_path):
    for kwargs, resume in (({}, False), ({"force": True}, True)):
        stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True)
        stage.begin(resume=False)
        stage.save(4, {"step": 4})
        again = Stage(writer(tmp_path / "a", **kwargs), "toy", 10, quiet=True)
        assert again.begin(resume=resume) is None
        assert not (again.partial / CHECKPOINT).exists() and read_progress(again.partial) is None


def test_a_damaged_checkpoint_is_one_clear_error(tmp_path):
    stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True)
    stage.begin(resume=False)
    (stage.partial / CHECKPOINT).write_bytes(b"not a checkpoint")
    with pytest.raises(EscError, match="the checkpoint cannot be loaded .*without --resume"):
        Stage(writer(tmp_path / "a"), "toy", 10, quiet=True).begin(resume=True)


def test_commit_writes_the_weights_and_drops_checkpoint_and_progress(tmp_path):
    stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True, tensorboard=False)
    stage.begin(resume=False)
    weights = {"w": torch.ones(2, 3).t()}  # not contiguous: saved as a contiguous copy
    with stage.running(0):
        stage.save(5, {"step": 5})
    stage.writer.metrics = {"steps": 10}
    stage.save_weights(weights)
    artifact = stage.commit()
    assert sorted(artifact.manifest["files"]) == [MODEL_FILE]
    assert artifact.manifest["shapes"] == {"w": [3, 2]}
    assert artifact.manifest["dtypes"] == {"w": "float32"}
    assert torch.equal(load_file(str(artifact.path / MODEL_FILE))["w"], weights["w"])
    assert not (artifact.path / CHECKPOINT).exists() and not (artifact.path / PROGRESS).exists()


def test_on_progress_hears_what_the_bar_shows(tmp_path):
    heard = []
    stage = Stage(writer(tmp_path / "a"), "toy", 10, quiet=True, tensorboard=False,
                  on_progress=lambda step, status: heard.append((step, status)))
    stage.begin(resume=False)
    with stage.running(0):
        stage.show(2, "two")
    assert heard == [(2, "two")]


def test_resolve_device_refuses_what_is_not_cpu_or_cuda():
    assert resolve_device("cpu") == CPU
    with pytest.raises(EscError, match="--device tpu: must be cpu or cuda"):
        resolve_device("tpu")


# -- train_steps: a toy stage on the tiny dataset ------------------------------------------------
STEPS, EVERY = 30, 10


class Stop(Exception):
    pass


def toy_stage(dataset, out, resume=False, stop_at=None):
    """A linear model on the views, with torch noise each step (so the RNG must resume too);
    ``stop_at``: raise in that step. Returns the committed artifact."""
    group = open_dataset(dataset)
    train, _ = split(int(dataset.config["domains"]), int(dataset.config["samples_per_domain"]),
                     0.1)
    loader = RandomBatches(group, train, 16, ("obs",), seed=3)
    stage = Stage(writer(out), "toy", STEPS, quiet=True, tensorboard=False)
    saved = stage.begin(resume)
    torch.manual_seed(0)
    model = torch.nn.Linear(147, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    if saved is not None:
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
    step = restore_steps(saved, loader, CPU)
    done = [step]

    def one_step(batch):
        done[0] += 1
        if done[0] == stop_at:
            raise Stop
        x = batch["obs"].float().flatten(1) / 10
        loss = (model(x).squeeze(-1) - torch.randn(len(x))).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return {"loss": loss.item()}

    shown = []
    with stage.running(step):
        stage.show = lambda step, status: shown.append(step)
        history, loop = train_steps(
            stage, loader, step, CPU, one_step, checkpoint_every=EVERY,
            state=lambda: {"model": model.state_dict(), "optimizer": optimizer.state_dict()},
            status=lambda recent: f"{len(recent)}", scalars=lambda recent: {})
    stage.writer.metrics = {"losses": [h["loss"] for h in history], **loop, "shown": shown}
    stage.save_weights(model.state_dict())
    return stage.commit()


def test_a_loop_stopped_after_a_checkpoint_resumes_to_the_same_weights(tiny_dataset, tmp_path):
    whole = toy_stage(tiny_dataset, tmp_path / "whole")
    assert whole.metrics["steps"] == STEPS and whole.metrics["steps_resumed_from"] == 0
    assert whole.metrics["shown"] == [25, 30]
    out = tmp_path / "cut"
    with pytest.raises(Stop):
        toy_stage(tiny_dataset, out, stop_at=25)  # checkpoints at 10 and 20
    partial = out.parent / ".cut.partial"
    assert read_progress(partial) == 20 and not out.exists()
    resumed = toy_stage(tiny_dataset, out, resume=True)
    assert resumed.metrics["steps_resumed_from"] == 20 and resumed.id == whole.id
    assert resumed.metrics["losses"] == whole.metrics["losses"][20:]
    a, b = (load_file(str(art.path / MODEL_FILE)) for art in (whole, resumed))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not partial.exists()


def test_a_loop_stopped_before_its_first_checkpoint_leaves_nothing(tiny_dataset, tmp_path):
    out = tmp_path / "cut"
    with pytest.raises(Stop):
        toy_stage(tiny_dataset, out, stop_at=EVERY - 1)
    assert not out.exists() and not (out.parent / ".cut.partial").exists()
