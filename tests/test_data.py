"""The dataset reader: held-out rule, sequential and random streaming, resumable position."""

from __future__ import annotations

import numpy as np
import pytest

from esc_cli.base.artifacts import EscError
from esc_cli.base.data import (
    LoaderState,
    RandomBatches,
    iter_batches,
    open_dataset,
    segments,
    split,
)

FIELDS = ("obs", "domain", "episode", "step")


@pytest.fixture(scope="module")
def group(tiny_dataset):
    return open_dataset(tiny_dataset)


@pytest.fixture(scope="module")
def layout(tiny_dataset):
    return tiny_dataset.config["domains"], tiny_dataset.config["samples_per_domain"]


def row_ids(group) -> dict:
    """(domain, episode, step) -> row index: identifies each sample uniquely."""
    d, e, s = group["domain"][:], group["episode"][:], group["step"][:]
    ids = {(int(a), int(b), int(c)): i for i, (a, b, c) in enumerate(zip(d, e, s, strict=True))}
    assert len(ids) == len(d)
    return ids


def rows_of(batch: dict, ids: dict) -> list[int]:
    return [ids[(int(a), int(b), int(c))]
            for a, b, c in zip(batch["domain"], batch["episode"], batch["step"], strict=True)]


def test_open_dataset_has_arrays(group, tiny_dataset):
    assert group["obs"].shape == (3 * 700, 7, 7, 3)
    assert group["obs"].dtype == np.uint8


def test_open_dataset_refuses_a_non_dataset(tmp_path):
    with pytest.raises(EscError, match="no manifest.json"):
        open_dataset(str(tmp_path))


def test_split_holds_out_the_end_of_every_domain():
    train, held = split(3, 100, 0.1)
    assert train == [(0, 90), (100, 190), (200, 290)]
    assert held == [(90, 100), (190, 200), (290, 300)]


def test_segments_stay_inside_chunks():
    assert segments([(0, 90), (100, 190)], chunk=64) == [(0, 64), (64, 90), (100, 128),
                                                         (128, 190)]


def test_iter_batches_returns_all_rows_in_order(group):
    expected = group["obs"][100:1234]
    batches = list(iter_batches(group, 100, start=100, stop=1234, fields=("obs",)))
    assert [len(b["obs"]) for b in batches] == [100] * 11 + [34]
    np.testing.assert_array_equal(np.concatenate([b["obs"] for b in batches]), expected)
    every = list(iter_batches(group, 512))
    assert sum(len(b["action"]) for b in every) == group["action"].shape[0]
    assert set(every[0]) == set(group.array_keys())


def test_random_batches_cover_one_epoch_of_training_rows_only(group, layout):
    ids = row_ids(group)
    train, held = split(*layout, 0.1)
    loader = RandomBatches(group, train, 50, FIELDS, seed=3, buffer_rows=300)
    seen: list[int] = []
    for batch in loader:
        if loader.state.epoch > 0:
            break
        seen += rows_of(batch, ids)
    train_rows = {r for a, b in train for r in range(a, b)}
    assert len(seen) == len(set(seen)), "a row came twice within one epoch"
    assert set(seen) <= train_rows, "a held-out row was served for training"
    assert len(seen) >= len(train_rows) - 3 * 50  # only per-buffer remainders are dropped
    assert seen[:50] != sorted(seen[:50]), "rows are not shuffled"


def test_random_batches_read_in_bounded_buffers(group, layout):
    train, _ = split(*layout, 0.1)
    loader = RandomBatches(group, train, 50, FIELDS, seed=0, buffer_rows=300, prefetch=False)
    next(iter(loader))
    assert loader.rows_read == 630  # one segment (one domain's training rows), not 1,890


def test_random_batches_are_seeded_and_resume_exactly(group, layout):
    train, _ = split(*layout, 0.1)

    def take(loader, n):
        it = iter(loader)
        out = [next(it)["obs"] for _ in range(n)]
        it.close()
        return out

    first = take(RandomBatches(group, train, 64, FIELDS, seed=1, buffer_rows=300), 40)
    again = take(RandomBatches(group, train, 64, FIELDS, seed=1, buffer_rows=300), 40)
    other = take(RandomBatches(group, train, 64, FIELDS, seed=2, buffer_rows=300), 40)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(first, other, strict=True))

    loader = RandomBatches(group, train, 64, FIELDS, seed=1, buffer_rows=300)
    take(loader, 17)
    state = LoaderState(**vars(loader.state))
    resumed = take(RandomBatches(group, train, 64, FIELDS, seed=1, buffer_rows=300,
                                 state=state), 23)
    for a, b in zip(first[17:], resumed, strict=True):
        np.testing.assert_array_equal(a, b)


def test_random_batches_refuse_a_batch_larger_than_the_data(group, layout):
    train, _ = split(*layout, 0.1)
    with pytest.raises(EscError, match="--batch-size"):
        RandomBatches(group, train, 10_000, FIELDS)
