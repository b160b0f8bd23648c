"""The skeleton every training stage runs inside: train-vae, train-sf and finetune.

A stage makes its :class:`~esc_cli.base.writer.ArtifactWriter` (its id), returns the
artifact if it already exists, and otherwise runs in a :class:`Stage`::

    stage = Stage(writer, "train-vae", config.steps, quiet=quiet, tensorboard=tensorboard)
    saved = stage.begin(resume, map_location=device)  # the checkpoint to go on from, or None
    ...build the networks; restore them from ``saved``...
    with stage.running(step):  # stage.log (TensorBoard) and the progress bar
        ...the loop: stage.show(step, status), stage.log.scalars(step, ...),
           stage.save(step, payload) for a checkpoint...
    writer.metrics = {...}
    stage.save_weights(model.state_dict())
    return stage.commit()

An exception inside ``running`` removes the partial directory when it holds no checkpoint
(nothing is worth resuming) and keeps it, checkpoint and all, when it does: the same
command with ``--resume`` goes on from there, with the numbers of a run never stopped.
Stages that are a loop of mini-batch steps run :func:`train_steps` inside ``running``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from safetensors.torch import save_file

from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.console import progress
from esc_cli.base.data import LoaderState, RandomBatches
from esc_cli.base.device import rng_state, set_rng_state, to_tensor
from esc_cli.base.tblog import ScalarLog

if TYPE_CHECKING:
    from esc_cli.base.writer import ArtifactWriter

CHECKPOINT = "checkpoint.pt"
PROGRESS = "progress.json"  # beside the checkpoint: {"step": N, "steps": total}
MODEL_FILE = "model.safetensors"
STATUS_EVERY = 25  # steps between progress-bar updates of train_steps
LOG_EVERY = 50  # steps between TensorBoard points of train_steps


def check_runtime(checkpoint_every: int, threads: int) -> None:
    """Validate the options that do not change the result."""
    if checkpoint_every < 1:
        raise EscError(f"--checkpoint-every {checkpoint_every}: must be at least 1")
    if threads < 0:
        raise EscError(f"--threads {threads}: must be 0 (torch's default) or more")


# -- the files of a partial directory ----------------------------------------------------------
def save_checkpoint(path: Path, payload: dict) -> None:
    """``torch.save`` atomically: a reader sees the previous checkpoint or this one."""
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, map_location=None) -> dict:
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as err:  # noqa: BLE001 - any failure here means a damaged checkpoint
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise EscError(f"{path}: the checkpoint cannot be loaded ({reason}); run again "
                       "without --resume to start over") from None


def save_progress(partial: Path, step: int, steps: int) -> None:
    """The step the partial directory's checkpoint holds, for ``esc study status`` (a small
    file, so reading it does not load the checkpoint)."""
    tmp = partial / (PROGRESS + ".tmp")
    tmp.write_text(json.dumps({"step": step, "steps": steps}))
    os.replace(tmp, partial / PROGRESS)


def read_progress(partial: Path) -> int | None:
    """The step a partial directory can resume from, if its stage has written one."""
    try:
        return int(json.loads((partial / PROGRESS).read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


# -- the skeleton ------------------------------------------------------------------------------
class Stage:
    """One training stage's partial directory, checkpoint, log, progress bar and commit.

    ``title`` and ``steps`` are the progress bar's; ``on_progress(step, status)``, if given,
    hears what the bar shows (the pipeline shows runs trained in other processes with it).
    ``tensorboard``: write event files into the artifact (runtime, not part of its id).
    """

    def __init__(self, writer: ArtifactWriter, title: str, steps: int, *, quiet: bool = False,
                 tensorboard: bool = True, on_progress: Callable | None = None):
        self.writer, self.title, self.steps = writer, title, steps
        self.quiet, self.tensorboard, self.on_progress = quiet, tensorboard, on_progress
        self.partial: Path | None = None
        self.checkpoint: Path | None = None
        self.log: ScalarLog | None = None
        self._bar = self._task = None

    def begin(self, resume: bool, map_location=None) -> dict | None:
        """Begin the partial directory; the checkpoint to resume from when ``resume`` asks
        for it and the directory is this id's (not ``--force``), else None, with any stale
        checkpoint removed so that a later ``--resume`` cannot pick it up."""
        can_resume = resume and self.writer.resumable() and not self.writer.force
        self.partial = self.writer.begin()
        self.checkpoint = self.partial / CHECKPOINT
        if can_resume and self.checkpoint.is_file():
            return load_checkpoint(self.checkpoint, map_location)
        self.checkpoint.unlink(missing_ok=True)
        (self.partial / PROGRESS).unlink(missing_ok=True)
        return None

    @contextmanager
    def running(self, step: int, status: str | None = None):
        """The TensorBoard log (``self.log``, purged past ``step``) and the progress bar from
        ``step`` on; on an exception, abandon the partial directory unless it holds a
        checkpoint."""
        if status is None:
            status = f"resumed at step {step}" if step else ""
        self.log = ScalarLog(self.partial, self.tensorboard, resume_step=step)
        try:
            with self.log, progress(self.quiet) as bar:
                self._bar = bar
                self._task = bar.add_task(self.title, total=self.steps, completed=step,
                                          status=status)
                yield self
        except BaseException:
            if not self.checkpoint.is_file():
                self.writer.abandon()  # nothing worth resuming: leave nothing
            raise  # a checkpoint stays in the partial directory for --resume
        finally:
            self._bar = self._task = None

    def show(self, step: int, status: str) -> None:
        """The progress bar at ``step`` with ``status`` (and ``on_progress``)."""
        self._bar.update(self._task, completed=step, status=status)
        if self.on_progress is not None:
            self.on_progress(step, status)

    def save(self, step: int, payload: dict) -> None:
        """A checkpoint holding ``step``, and the progress file beside it."""
        save_checkpoint(self.checkpoint, payload)
        save_progress(self.partial, step, self.steps)

    def save_weights(self, tensors: dict[str, torch.Tensor], metadata: dict | None = None
                     ) -> None:
        """``model.safetensors`` (on the CPU), its shapes and dtypes added to the manifest's."""
        state = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
        save_file(state, str(self.partial / MODEL_FILE), metadata=metadata)
        self.writer.shapes |= {k: list(v.shape) for k, v in state.items()}
        self.writer.dtypes |= {k: str(v.dtype).removeprefix("torch.") for k, v in state.items()}

    def commit(self) -> Artifact:
        """Drop the checkpoint and the progress file, then commit the artifact."""
        self.checkpoint.unlink(missing_ok=True)
        (self.partial / PROGRESS).unlink(missing_ok=True)
        return self.writer.commit()


class Rate:
    """Samples per second since the previous call (for the TensorBoard curves)."""

    def __init__(self, step: int, per_step: int):
        self.step, self.per_step, self.time = step, per_step, time.perf_counter()

    def __call__(self, step: int) -> float | None:
        now = time.perf_counter()
        seconds, steps = now - self.time, step - self.step
        self.step, self.time = step, now
        return steps * self.per_step / seconds if seconds > 0 and steps > 0 else None


# -- a loop of mini-batch steps ----------------------------------------------------------------
def restore_steps(saved: dict | None, loader: RandomBatches, device: torch.device) -> int:
    """The step a checkpoint of :func:`train_steps` holds (0 without one), with the loader's
    position and torch's RNG put back as they were then."""
    if saved is None:
        return 0
    loader.state = LoaderState(**saved["loader"])
    set_rng_state(saved["rng"], device)
    return saved["step"]


def train_steps(stage: Stage, loader: RandomBatches, step: int, device: torch.device,
                one_step: Callable[[dict], dict], *, checkpoint_every: int,
                state: Callable[[], dict], status: Callable[[list[dict]], str],
                scalars: Callable[[list[dict]], dict]) -> tuple[list[dict], dict]:
    """Steps ``step + 1 .. stage.steps``, one mini-batch each, inside ``stage.running``.

    ``one_step(batch)`` trains on a batch of tensors and returns the step's numbers; every
    STATUS_EVERY steps the bar shows ``status(last numbers)``, every LOG_EVERY steps the log
    gets ``scalars(last numbers)`` and the samples per second, and every ``checkpoint_every``
    steps but the last a checkpoint holds ``state()`` (the networks and optimizers) with the
    step, the loader's position and the RNG. Returns every step's numbers and the metrics
    of the loop (steps, steps resumed from, seconds, samples per second, rows read)."""
    resumed_from, history = step, []
    t0 = time.perf_counter()
    batches = iter(loader)
    rate = Rate(step, loader.batch_size)
    while step < stage.steps:
        history.append(one_step(to_tensor(next(batches), device)))
        step += 1
        if step % STATUS_EVERY == 0 or step == stage.steps:
            stage.show(step, status(history[-STATUS_EVERY:]))
        if step % LOG_EVERY == 0 or step == stage.steps:
            stage.log.scalars(step, {**scalars(history[-LOG_EVERY:]),
                                     "train/samples_per_s": rate(step)})
        if step % checkpoint_every == 0 and step < stage.steps:
            stage.save(step, {**state(), "step": step, "loader": asdict(loader.state),
                              "rng": rng_state(device)})
    batches.close()
    seconds = time.perf_counter() - t0
    trained = (step - resumed_from) * loader.batch_size
    return history, {
        "steps": step,
        "steps_resumed_from": resumed_from,
        "seconds": round(seconds, 3),
        "samples_per_s": round(trained / seconds, 1) if seconds > 0 else None,
        "loader_rows_read": loader.rows_read,
    }


def recent_means(history: list[dict]) -> dict:
    """Each number's mean over ``history`` (a list of one step's numbers)."""
    return {k: float(np.mean([h[k] for h in history])) for k in history[-1]} if history else {}
