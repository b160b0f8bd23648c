"""Where and how a torch stage computes: the device it asks for, its CPU threads, batches
moved onto the device, and the RNG state a checkpoint carries."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch

from esc_cli.base.artifacts import EscError


def resolve_device(device: str) -> torch.device:
    """``--device``: ``cpu`` or ``cuda[:n]``, refused in one line when there is no CUDA."""
    if device == "cpu":
        return torch.device("cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise EscError(f"--device {device}: no CUDA device here; use --device cpu")
        return torch.device(device)
    raise EscError(f"--device {device}: must be cpu or cuda")


@contextmanager
def torch_threads(threads: int):
    """Train on the CPU with ``threads`` torch threads (0: leave as is) and denormals
    flushed to zero, both restored afterwards.

    Flushing matters: late in training Adam's second moments (squared small gradients)
    fall below float32's normal range, and arithmetic on denormals is up to ~20x slower
    on x86; a batched 16-seed DQN update spent 5x longer in Adam because of it. Values
    under 1.2e-38 becoming 0 changes no result that matters. It is set on the calling
    thread, which is the one doing the work with one torch thread.
    """
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)  # torch's default; it offers no getter to restore
        torch.set_num_threads(before)


def to_tensor(batch: dict, device: torch.device | str) -> dict:
    """A batch of numpy arrays as tensors on ``device``."""
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


def rng_state(device: torch.device) -> dict:
    """torch's global RNG state (and the device's, on CUDA), for a checkpoint."""
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)
