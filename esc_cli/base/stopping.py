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
import sys


class Stopped(KeyboardInterrupt):
    """The main process got SIGTERM or SIGINT; ``signum`` says which."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_RECEIVED: int | None = None  # the signal that stopped this process, if one did


def _raise(signum, frame) -> None:
    global _RECEIVED
    _RECEIVED = signum
    # a second signal must not cut the cleanup the first one started short
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_IGN)
    raise Stopped(signum)


def check() -> None:
    """Raise :class:`Stopped` again if a signal came and its exception was lost: a signal
    that lands in code whose exceptions Python ignores (a finalizer, logging's fork hook)
    would otherwise let the stage run on and finish. Loops and commits call this."""
    if _RECEIVED is not None:
        raise Stopped(_RECEIVED)


def _quiet_lost_stop(hook):
    def unraisable(info) -> None:  # the lost Stopped is raised again by check(): no noise
        if not isinstance(info.exc_value, Stopped):
            hook(info)
    return unraisable


_INSTALLED = False


def install() -> None:
    """In the main process: SIGTERM and SIGINT raise :class:`Stopped`."""
    global _INSTALLED
    signal.signal(signal.SIGTERM, _raise)
    signal.signal(signal.SIGINT, _raise)
    if not _INSTALLED:
        sys.unraisablehook = _quiet_lost_stop(sys.unraisablehook)
    _INSTALLED = True


def reinstall() -> None:
    """Take the signals back after a library put its own handlers in (``ray.init`` installs
    one that logs SIGTERM and exits 1, skipping every cleanup)."""
    if _INSTALLED:
        install()


def worker_defaults() -> None:
    """In a worker process: die on SIGTERM, leave Ctrl-C to the parent."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _signum(err: BaseException) -> int:
    # a library may turn our Stopped into a plain KeyboardInterrupt (Ray's ray.wait does)
    if isinstance(err, Stopped):
        return err.signum
    return _RECEIVED if _RECEIVED is not None else signal.SIGINT


def exit_code(err: BaseException) -> int:
    """The shell's convention, 128 + the signal: 143 for SIGTERM, 130 for SIGINT."""
    return 128 + _signum(err)


def signal_name(err: BaseException) -> str:
    return signal.Signals(_signum(err)).name
