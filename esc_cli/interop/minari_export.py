"""`esc export minari`: an esc dataset to a Minari dataset, byte for byte.

**Export.** One Minari episode per esc episode (the rows of one (domain, episode), in row
order): the observations are x of every step followed by x' of the last, the actions the
stored 0..5, rewards 0 (the data is reward-free), terminations and truncations the stored
flags. Spaces: ``Box(0, 255, (7, 7, 3), uint8)`` and ``Discrete(6)``. Views are stored raw
(``jpeg_encoding=False``) in Minari's HDF5 format. Dataset metadata: ``esc_dataset_id``
(the manifest id), ``esc_config`` and ``esc_domains`` (the domain specs); each episode's
metadata: ``domain`` and ``esc_episode``. The dataset is written under a hidden directory
of the Minari root and renamed into place, so an interrupted export leaves nothing that
Minari lists.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from esc_cli import __version__
from esc_cli.base.artifacts import Artifact, EscError, dir_bytes, open_artifact
from esc_cli.base.console import progress
from esc_cli.base.data import iter_batches, open_dataset
from esc_cli.interop.minari_io import (
    WRITE_ROWS,
    minari_root,
    observation_space,
    parse_id,
    require_minari,
    using_root,
)
from esc_cli.pretrain.domains import N_ACTIONS

EXPORT_FIELDS = ("obs", "next_obs", "action", "domain", "episode", "terminated", "truncated")


def esc_episodes(group, read_rows: int = WRITE_ROWS) -> Iterator[tuple[int, dict]]:
    """(first row, arrays) of each episode of a dataset's ``data.zarr``, in row order: the
    rows of one (domain, episode), read chunk by chunk."""
    carry, carry_key, carry_start, row = None, None, 0, 0
    for rows in iter_batches(group, read_rows, fields=EXPORT_FIELDS):
        key = rows["domain"].astype(np.int64) << 32 | rows["episode"].astype(np.int64)  # (b,)
        cuts = [0, *(np.flatnonzero(np.diff(key)) + 1), len(key)]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            piece = {k: v[a:b] for k, v in rows.items()}
            if carry is not None and key[a] == carry_key:  # the episode goes on from before
                carry = {k: np.concatenate([carry[k], piece[k]]) for k in piece}
                continue
            if carry is not None:
                yield carry_start, carry
            carry, carry_key, carry_start = piece, key[a], row + a
        row += len(key)
    if carry is not None:
        yield carry_start, carry


def episode_buffer(first_row: int, rows: dict, path: Path):
    """A Minari EpisodeBuffer of one esc episode; refuses rows that are not one sequence."""
    from minari.data_collector import EpisodeBuffer

    obs, next_obs = rows["obs"], rows["next_obs"]  # (T, 7, 7, 3) each
    if not np.array_equal(obs[1:], next_obs[:-1]):
        t = int(np.flatnonzero((obs[1:] != next_obs[:-1]).reshape(len(obs) - 1, -1)
                               .any(axis=1))[0])
        raise EscError(
            f"{path}: rows {first_row + t} and {first_row + t + 1} (domain "
            f"{int(rows['domain'][0])}, episode {int(rows['episode'][0])}) are one episode but "
            "x' of the first is not x of the second, so the episode is not one sequence of "
            "views as Minari stores it; export a dataset made by esc collect or esc import")
    steps = len(obs)
    return EpisodeBuffer(
        observations=np.concatenate([obs, next_obs[-1:]]),  # (T + 1, 7, 7, 3) uint8
        actions=rows["action"].astype(np.int64),  # (T,), Discrete(6)'s dtype
        rewards=np.zeros(steps),  # reward-free
        terminations=rows["terminated"].copy(),
        truncations=rows["truncated"].copy(),
        infos={},
    )


@dataclass
class Exported:
    dataset_id: str
    path: Path
    episodes: int
    steps: int
    bytes: int
    seconds: float
    esc_dataset_id: str

    def as_json(self) -> dict:
        return {"dataset_id": self.dataset_id, "path": str(self.path),
                "episodes": self.episodes, "steps": self.steps, "bytes": self.bytes,
                "seconds": round(self.seconds, 3), "esc_dataset_id": self.esc_dataset_id}


def export_minari(dataset: Path | str, dataset_id: str, minari_path: Path | None = None,
                  force: bool = False, quiet: bool = False) -> Exported:
    """Write the dataset artifact at ``dataset`` as the Minari dataset ``dataset_id``."""
    minari = require_minari()
    namespace, _, _ = parse_id(dataset_id)
    ds = open_artifact(dataset, kind="dataset")
    group = open_dataset(ds)
    root = minari_root(minari_path)
    target = root / dataset_id
    if target.exists() and not force:
        raise EscError(f"--dataset-id {dataset_id}: a Minari dataset with this id already "
                       f"exists at {target}; choose another id (or version) or pass --force "
                       "to replace it")
    _check_writable(root)
    staging = root / f".esc-export-{uuid.uuid4().hex[:12]}"  # hidden: Minari never lists it
    n = group["action"].shape[0]
    t0 = time.perf_counter()
    try:
        with using_root(staging), progress(quiet) as bar:
            task = bar.add_task("export minari", total=n, status=dataset_id)
            written, episodes, metas = None, 0, []
            for buffers in _buffer_blocks(group, ds.path, metas):
                if written is None:
                    written = minari.create_dataset_from_buffers(
                        dataset_id, buffers, observation_space=observation_space(),
                        action_space=_action_space(), algorithm_name="uniform-random",
                        description=_description(ds), data_format="hdf5",
                        jpeg_encoding=False)
                else:
                    written.update_dataset_from_buffer(buffers)
                episodes += len(buffers)
                bar.advance(task, sum(len(b) for b in buffers))
            written.storage.update_metadata({
                "esc_dataset_id": ds.id, "esc_version": __version__,
                "esc_config": ds.config, "esc_domains": ds.manifest.get("domains", [])})
            written.storage.update_episode_metadata(metas)
        _move_into_place(staging, root, dataset_id, namespace)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return Exported(dataset_id, target, episodes, n, dir_bytes(target),
                    time.perf_counter() - t0, ds.id)


def _buffer_blocks(group, path: Path, metas: list) -> Iterator[list]:
    """Lists of EpisodeBuffers of about WRITE_ROWS rows; each episode's metadata goes to
    ``metas`` in the same order."""
    block, rows = [], 0
    for first_row, episode in esc_episodes(group):
        block.append(episode_buffer(first_row, episode, path))
        metas.append({"domain": int(episode["domain"][0]),
                      "esc_episode": int(episode["episode"][0])})
        rows += len(episode["action"])
        if rows >= WRITE_ROWS:
            yield block
            block, rows = [], 0
    if block:
        yield block


def _action_space():
    import gymnasium as gym

    return gym.spaces.Discrete(N_ACTIONS)


def _description(ds: Artifact) -> str:
    config = ds.config
    what = (f"{config['domains']} domains x {config['samples_per_domain']:,} samples"
            if "samples_per_domain" in config else "")
    return (f"esc dataset {ds.id[:12]} ({what}): reward-free experience of esc's pre-training "
            "domains, MiniGrid 7x7x3 egocentric views [object, colour, state] and the 6 "
            "actions left, right, forward, pickup, drop, toggle; rewards are 0; each "
            "episode's metadata holds its esc domain and episode")


def _check_writable(root: Path) -> None:
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / f".esc-probe-{uuid.uuid4().hex[:8]}"
        probe.mkdir()
        probe.rmdir()
    except OSError as err:
        raise EscError(f"--minari-path {root}: cannot write there ({err.strerror}); choose "
                       "another directory") from None


def _move_into_place(staging: Path, root: Path, dataset_id: str, namespace: str | None) -> None:
    """Rename the finished dataset from ``staging`` to ``root``, replacing an older one,
    with the namespace metadata files Minari keeps beside namespaced datasets."""
    target = root / dataset_id
    target.parent.mkdir(parents=True, exist_ok=True)
    if namespace is not None:
        parts = namespace.split("/")
        for depth in range(1, len(parts) + 1):
            name = Path(*parts[:depth]) / "namespace_metadata.json"
            if (staging / name).is_file() and not (root / name).is_file():
                shutil.copyfile(staging / name, root / name)
    if target.exists():
        trash = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(target, trash)
        os.replace(staging / dataset_id, target)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(staging / dataset_id, target)
