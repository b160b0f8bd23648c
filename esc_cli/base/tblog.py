"""TensorBoard scalars of a training stage, in its artifact's ``tensorboard/`` directory.

train-vae, train-sf and finetune write event files into their partial directory while they
run, so ``tensorboard --logdir artifacts/`` shows a run live (TensorBoard walks the hidden
``.<name>.partial`` directories too); when the stage commits, the files are part of the
artifact, listed and hashed like the rest. Whether logging was on is ``runtime``, never
``config``: it does not change an artifact's id.

The writer is tensorboardX's (a plain dependency: about 1 s and 4 MiB to install, against
3 s and 80 MiB for the ``tensorboard`` package that ``torch.utils.tensorboard`` needs);
TensorBoard itself is needed only to look at the files. A fresh start removes the event
files an abandoned attempt left in the partial directory; a resumed run purges the steps
logged after its checkpoint's step (TensorBoard's ``purge_step``), so each step appears once.
"""

from __future__ import annotations

import math
import shutil
import time
import uuid
from pathlib import Path

TB_DIR = "tensorboard"
FLUSH_SECS = 10  # how often the background writer flushes: a live run lags by this at most


class ScalarLog:
    """Scalars by tag and step into ``directory/tensorboard`` (a no-op when not enabled)."""

    def __init__(self, directory: Path, enabled: bool = True, resume_step: int = 0):
        self.writer = None
        log_dir = Path(directory) / TB_DIR
        if resume_step == 0:
            shutil.rmtree(log_dir, ignore_errors=True)  # what an abandoned attempt left
        if enabled:
            from tensorboardX import SummaryWriter

            # purge_step: the points after the checkpoint go (the resumed run logs them again)
            purge = resume_step + 1 if resume_step else None
            # the file name holds the second it was opened: an attempt resumed within the same
            # second would otherwise reopen (and overwrite) the interrupted attempt's file. The
            # suffix starts with the nanosecond, so that names sort in the order the attempts
            # were made (TensorBoard reads them in name order; the purge needs that order)
            suffix = f".{time.time_ns():020d}.{uuid.uuid4().hex[:8]}"
            self.writer = SummaryWriter(str(log_dir), purge_step=purge, flush_secs=FLUSH_SECS,
                                        filename_suffix=suffix)

    @property
    def enabled(self) -> bool:
        return self.writer is not None

    def scalars(self, step: int, values: dict) -> None:
        """One point per tag at ``step``; None and non-finite values are left out."""
        if self.writer is None:
            return
        for tag, value in values.items():
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(tag, float(value), step)

    def close(self) -> None:
        """Flush and close the event file (before the artifact is committed and hashed)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def __enter__(self) -> ScalarLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
