"""Reading a dataset artifact's ``data.zarr`` in bounded memory.

- :func:`open_dataset` opens and checks the store.
- :func:`split` is the deterministic held-out rule: the last ``holdout`` fraction of each
  domain's rows (whole episodes at the end of the domain's stream) is held out; training
  uses the rest. Samples are stored in domain order, ``samples_per_domain`` rows each.
- :class:`RandomBatches` streams random mini-batches for training: it reads whole
  chunk-contiguous *segments* (a zarr chunk cut to the training rows), several at a time
  into a shuffle buffer, so each chunk is decompressed once per pass; the next buffer is
  read in a background thread while the current one is consumed. Its position is a small
  tuple (epoch, round, batch), so a checkpoint can resume it exactly.
- :func:`iter_batches` walks rows in order (build-set streams all samples with it).

Every read goes through :func:`read_rows`, which turns a chunk that fails to decode or fails
its crc32c checksum into one line naming the dataset, the chunk file and the fix.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from esc_cli.base.artifacts import Artifact, EscError, damaged, open_artifact
from esc_cli.base.seeding import BATCH_SHUFFLE, BLOCK_SHUFFLE, seed_rng

OBS_SHAPE = (7, 7, 3)
REQUIRED = {"obs": OBS_SHAPE, "next_obs": OBS_SHAPE, "action": (), "domain": (),
            "terminated": ()}


def open_dataset(artifact: Artifact | str) -> zarr.Group:
    """The dataset's ``data.zarr`` group (read-only), checked for the arrays training needs."""
    if not isinstance(artifact, Artifact):
        artifact = open_artifact(artifact, kind="dataset")
    path = artifact.path / "data.zarr"
    if not path.is_dir():
        raise EscError(f"{artifact.path}: has no data.zarr; the dataset is damaged, collect again")
    try:
        group = zarr.open_group(str(path), mode="r")
    except Exception as err:  # noqa: BLE001 - any zarr failure is a damaged store
        raise EscError(f"{path}: cannot open the zarr store ({err})") from None
    n = None
    for name, shape in REQUIRED.items():
        if name not in group:
            raise EscError(f"{path}: lacks the array '{name}'; the dataset is damaged")
        array = group[name]
        if tuple(array.shape[1:]) != shape:
            raise EscError(f"{path}: '{name}' has rows of shape {tuple(array.shape[1:])}, "
                           f"expected {shape}")
        if n is not None and array.shape[0] != n:
            raise EscError(f"{path}: arrays have different lengths; the dataset is damaged")
        n = array.shape[0]
    return group


def split(n_domains: int, samples_per_domain: int, holdout: float) -> tuple[list, list]:
    """(train ranges, held-out ranges), each a list of (start, stop) per domain.

    Held out: the last ``ceil(holdout * samples_per_domain)`` rows of every domain."""
    held = int(np.ceil(holdout * samples_per_domain))
    train, heldout = [], []
    for d in range(n_domains):
        start, stop = d * samples_per_domain, (d + 1) * samples_per_domain
        train.append((start, stop - held))
        heldout.append((stop - held, stop))
    return train, heldout


def read_rows(group: zarr.Group, start: int, stop: int, fields: tuple[str, ...]) -> dict:
    out = {}
    for name in fields:
        try:
            out[name] = group[name][start:stop]
        except Exception as err:  # noqa: BLE001 - a chunk that does not decode is damage
            raise damaged_chunk(group, name, start, stop, err) from None
    return out


def damaged_chunk(group: zarr.Group, name: str, start: int, stop: int,
                  err: Exception) -> EscError:
    """The one line for a failed read: find the first chunk of rows start:stop that does not
    decode, and name its file."""
    array = group[name]
    rows = array.chunks[0]
    bad = start // rows
    for index in range(start // rows, -(-stop // rows)):
        try:
            array[index * rows:(index + 1) * rows]
        except Exception:  # noqa: BLE001
            bad = index
            break
    key = array.metadata.chunk_key_encoding.encode_chunk_key((bad, *[0] * (array.ndim - 1)))
    store = Path(str(group.store.root))
    reason = "fails its checksum" if "checksum" in str(err) else f"does not decode ({err})"
    return damaged(store.parent, f"{store.name}/{name}/{key} {reason}", "collect it again")


def iter_batches(group: zarr.Group, batch_size: int, start: int = 0, stop: int | None = None,
                 fields: tuple[str, ...] | None = None) -> Iterator[dict]:
    """Rows ``start:stop`` in order, as dicts of numpy arrays of ``batch_size`` rows (the last
    may be shorter). Reads one chunk-aligned block at a time, so memory stays bounded."""
    fields = tuple(fields or group.array_keys())
    stop = group[fields[0]].shape[0] if stop is None else stop
    chunk = group[fields[0]].chunks[0]
    block = chunk * -(-batch_size // chunk)  # whole chunks, at least one batch
    carry: dict | None = None
    pos = start
    while pos < stop:
        end = min(stop, (pos // block + 1) * block)  # next block boundary
        rows = read_rows(group, pos, end, fields)
        if carry is not None:
            rows = {k: np.concatenate([carry[k], rows[k]]) for k in fields}
        n = len(rows[fields[0]])
        full = n - n % batch_size
        for i in range(0, full, batch_size):
            yield {k: v[i:i + batch_size] for k, v in rows.items()}
        carry = {k: v[full:] for k, v in rows.items()} if full < n else None
        pos = end
    if carry is not None:
        yield carry


def segments(ranges: list[tuple[int, int]], chunk: int) -> list[tuple[int, int]]:
    """Cut row ranges at zarr chunk boundaries: each segment lies inside one chunk."""
    out = []
    for start, stop in ranges:
        pos = start
        while pos < stop:
            end = min(stop, (pos // chunk + 1) * chunk)
            out.append((pos, end))
            pos = end
    return out


@dataclass
class LoaderState:
    epoch: int = 0
    round: int = 0  # index of the shuffle buffer within the epoch
    batch: int = 0  # batches already taken from that buffer


class RandomBatches:
    """Endless random mini-batches over ``ranges`` of the store, in bounded memory.

    Each epoch visits every segment once in a random order; consecutive segments fill a
    shuffle buffer of about ``buffer_rows`` rows, whose rows are permuted and cut into
    batches (the remainder, fewer than a batch, is dropped for that epoch). Everything
    random derives from (seed, epoch), so the stream is the same for the same seed and
    resumes exactly from a :class:`LoaderState`.
    """

    def __init__(self, group: zarr.Group, ranges: list[tuple[int, int]], batch_size: int,
                 fields: tuple[str, ...], seed: int = 0, buffer_rows: int = 131_072,
                 state: LoaderState | None = None, prefetch: bool = True):
        self.group, self.fields, self.batch_size, self.seed = group, fields, batch_size, seed
        self.segments = segments(ranges, group[fields[0]].chunks[0])
        self.rows = sum(b - a for a, b in self.segments)
        if self.rows < batch_size:
            raise EscError(f"--batch-size {batch_size}: larger than the {self.rows} training "
                           "samples; choose a smaller batch")
        self.buffer_rows = max(buffer_rows, batch_size)
        self.state = state or LoaderState()
        self.prefetch = prefetch
        self.rows_read = 0

    def _rounds(self, epoch: int) -> list[np.ndarray]:
        """The segment indices of each shuffle buffer of ``epoch``."""
        rng = seed_rng(self.seed, BATCH_SHUFFLE, epoch)
        order = rng.permutation(len(self.segments))
        rounds, current, size = [], [], 0
        for s in order:
            current.append(s)
            size += self.segments[s][1] - self.segments[s][0]
            if size >= self.buffer_rows:
                rounds.append(np.array(current))
                current, size = [], 0
        if current:
            rounds.append(np.array(current))
        return rounds

    def _load(self, epoch: int, round_: int, segs: np.ndarray) -> dict:
        parts = [read_rows(self.group, *self.segments[s], self.fields) for s in segs]
        rows = {k: np.concatenate([p[k] for p in parts]) for k in self.fields}
        n = len(rows[self.fields[0]])
        self.rows_read += n
        perm = seed_rng(self.seed, BLOCK_SHUFFLE, epoch, round_).permutation(n)
        return {k: v[perm] for k, v in rows.items()}

    def _plan(self) -> Iterator[tuple[int, int, np.ndarray]]:
        epoch, round_ = self.state.epoch, self.state.round
        while True:
            rounds = self._rounds(epoch)
            for r in range(round_, len(rounds)):
                yield epoch, r, rounds[r]
            epoch, round_ = epoch + 1, 0

    def __iter__(self) -> Iterator[dict]:
        plan = self._plan()
        pool = ThreadPoolExecutor(1) if self.prefetch else None

        def load(item):
            return item, self._load(*item)

        try:
            pending = pool.submit(load, next(plan)) if pool else None
            while True:
                if pool:
                    (epoch, r, _), buffer = pending.result()
                    pending = pool.submit(load, next(plan))
                else:
                    (epoch, r, _), buffer = load(next(plan))
                n = len(buffer[self.fields[0]])
                first = self.state.batch if (epoch, r) == (self.state.epoch,
                                                           self.state.round) else 0
                for b in range(first, n // self.batch_size):
                    i = b * self.batch_size
                    self.state = LoaderState(epoch, r, b + 1)
                    yield {k: v[i:i + self.batch_size] for k, v in buffer.items()}
                # the whole buffer was used: the next round starts at its first batch
                self.state = LoaderState(epoch, r + 1, 0)
        finally:
            if pool:
                pool.shutdown(wait=True, cancel_futures=True)
