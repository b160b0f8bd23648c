"""Ray for one command (``--backend ray``): the backends, Ray's import with one line naming
the extra, joining or starting an instance and stopping what was started, waiting on tasks
(cancelling the rest on any failure) and a worker's check that it sees the driver's paths.
Used by collect (:mod:`esc_cli.pretrain.raycollect`) and finetune
(:mod:`esc_cli.runners.raybackend`)."""

from __future__ import annotations

import logging
import os
import socket
from contextlib import contextmanager
from pathlib import Path

from esc_cli.base import stopping
from esc_cli.base.artifacts import EscError

BACKENDS = ("local", "ray")
MAX_RETRIES = 3  # Ray's retries of a task whose worker died


def check_backend(backend: str, seeds_per_task: int | None = None) -> None:
    if backend not in BACKENDS:
        raise EscError(f"--backend {backend}: unknown; choose one of {', '.join(BACKENDS)}")
    if seeds_per_task is not None and seeds_per_task < 1:
        raise EscError(f"--seeds-per-task {seeds_per_task}: must be at least 1")


def import_ray():
    try:
        import ray
    except ImportError:
        raise EscError("--backend ray needs Ray, an optional extra: pip install -e '.[ray]'"
                       ) from None
    return ray


@contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None):
    """Ray for one command: joins ``address`` (``auto``, ``HOST:PORT``), or starts a local
    instance; whatever this command started is stopped when it ends, however it ends."""
    ray = import_ray()
    started = False
    if not ray.is_initialized() and address not in (None, "auto"):
        _check_reachable(address)
    if not ray.is_initialized():
        env = {"HF_HUB_OFFLINE": "1"}  # workers load MiniLM from disk, never from the hub
        try:
            quiet = {"log_to_driver": False, "logging_level": logging.WARNING,
                     "runtime_env": {"env_vars": env}}
            if address is None:
                # Ray starts workers at nice 15; here they are the command's compute, so they
                # run at its priority, as --backend local's processes do
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(num_cpus=num_cpus, include_dashboard=False, **quiet)
            else:
                ray.init(address=address, **quiet)
        except Exception as err:  # noqa: BLE001 - Ray raises many kinds for a bad address
            ray.shutdown()
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise EscError(f"--ray-address {address}: cannot join a Ray cluster there ({first});"
                           " start one with `ray start --head`, or leave --ray-address out "
                           "for a local instance") from None
        started = True
        stopping.reinstall()  # SIGTERM must still stop this command's tasks, then Ray
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """HOST:PORT must answer; Ray itself retries an unreachable address for minutes."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise EscError(f"--ray-address {address}: expected auto or HOST:PORT, e.g. "
                       "10.0.0.1:6379")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        raise EscError(f"--ray-address {address}: cannot join a Ray cluster there ({err}); "
                       "start one with `ray start --head`, or leave --ray-address out for a "
                       "local instance") from None


def wait_all(ray, refs: dict, on_ready, poll) -> None:
    """Wait for every task in ``refs`` (ref -> key), calling ``on_ready(key, result)`` as each
    ends and ``poll()`` between; on any failure or interrupt the rest are cancelled."""
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for ref in ready:
                key = refs.pop(ref)
                on_ready(key, get(ray, ref))
            poll()
    except BaseException:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise


def get(ray, ref):
    """``ray.get``, with an EscError raised in a worker given back as itself (one line)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, EscError):
            raise EscError(str(cause)) from None
        raise


def need(path: Path) -> None:
    """In a worker: the path the driver named must be visible here too."""
    if not Path(path).exists():
        raise EscError(f"{path}: not visible on worker {socket.gethostname()}; --out and the "
                       "inputs must lie on a filesystem every Ray node sees")
