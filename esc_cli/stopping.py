"""Stopping cleanly: SIGTERM or SIGINT to the main process ends every worker it started.

A job scheduler (SLURM, ``docker stop``, systemd) ends a job with SIGTERM to its main
process. Python's default for SIGTERM is to die at once, with no ``finally`` run, so worker
processes were left behind, re-parented to init. :func:`install` (called by the CLI) turns
SIGTERM, like SIGINT, into a :class:`Stopped` exception in the main thread: every stage's
own cleanup (terminate the worker pool, cancel Ray tasks, keep the partial directory for
resuming) then runs as for Ctrl-C, and the CLI prints one line saying how to go on.

Workers call :func:`worker_defaults` first: SIGTERM kills them at once (their parent sends
it), and a terminal's Ctrl-C, which reaches the whole process group, is left to the parent.
"""

from __future__ import annotations

import signal


class Stopped(KeyboardInterrupt):
    """The main process got SIGTERM or SIGINT; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise(signum, frame) -> None:
    # a second signal must not cut the cleanup the first one started short
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)
    raise Stopped(signum)


def install() -> None:
    """In the main process: SIGTERM and SIGINT raise :class:`Stopped`."""
    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGINT, _raise)


def worker_defaults() -> None:
    """In a worker process: die on SIGTERM, leave Ctrl-C to the parent."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def exit_code(err: BaseException) -> int:
    """The shell's convention, 128 + the signal: 143 for SIGTERM, 130 for SIGINT."""
    return 128 + (err.signum if isinstance(err, Stopped) else signal.SIGINT)


def signal_name(err: BaseException) -> str:
    return signal.Signals(err.signum).name if isinstance(err, Stopped) else "SIGINT"
