"""Minari in and out (`esc export minari`, `esc import minari`): what both directions share.

Minari (the Farama Foundation's offline-RL dataset format) stores a dataset as episodes of
T + 1 observations and T actions, rewards, terminations and truncations.

This module holds what both directions share (the Minari root, dataset ids, the view
space); the two directions are :mod:`esc_cli.interop.minari_export` and
:mod:`esc_cli.interop.minari_import`.
"""

from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from esc_cli.base.artifacts import EscError
from esc_cli.base.data import OBS_SHAPE

INSTALL = "pip install -e '.[minari]'"
DONE = 6  # MiniGrid's `done`, the one MiniGrid action esc does not have
WRITE_ROWS = 1 << 16  # rows of episodes handed to Minari (export) or zarr (import) at a time
LABELS = ("auto", "esc", "one", "episode")
MAX_DOMAINS = np.iinfo(np.int16).max + 1  # the domain array is int16


def require_minari():
    """The ``minari`` module, or one line saying how to install the extra."""
    try:
        import h5py  # noqa: F401  (Minari's HDF5 storage)
        import minari
    except ImportError as err:
        raise EscError(f"Minari support is not installed ({err.name} is missing): "
                       f"{INSTALL}") from None
    return minari


def minari_root(path: Path | None) -> Path:
    """Where Minari datasets live: ``path``, else $MINARI_DATASETS_PATH, else Minari's
    default ~/.minari/datasets. Absolute: Minari's size count breaks on a relative root."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    root = Path(path) if path is not None else Path(env) if env else (
        Path.home() / ".minari" / "datasets")
    return root.expanduser().absolute()


@contextmanager
def using_root(root: Path):
    """Minari reads MINARI_DATASETS_PATH on every call: point it at ``root`` for the block,
    and silence Minari's advice on optional metadata (authors, permalinks)."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def parse_id(dataset_id: str) -> tuple[str | None, str, int]:
    """(namespace, name, version) of a Minari id, or one line on a malformed one."""
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        return parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise EscError(f"--dataset-id {dataset_id}: not a Minari id; Minari ids look like "
                       "namespace/name-v0 (the -vN version is required)") from None


def observation_space():
    import gymnasium as gym

    return gym.spaces.Box(0, 255, OBS_SHAPE, np.uint8)
