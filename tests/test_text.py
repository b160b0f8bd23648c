"""The text sensor: all-MiniLM-L6-v2 offline, one embedding per distinct string, cached."""

from __future__ import annotations

import os

import numpy as np

from esc_cli.rl import text
from esc_cli.rl.text import TEXT_DIM, TextTable, embed

MISSION = "put the green key near the yellow ball"


def test_embeddings_are_384_d_unit_vectors_loaded_offline():
    vectors = embed([f"{MISSION} and I have nothing", f"{MISSION} and I have the green key"])
    assert os.environ["HF_HUB_OFFLINE"] == "1"
    assert vectors.shape == (2, TEXT_DIM) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert not np.allclose(vectors[0], vectors[1])  # the status changes the embedding
    # the model is the real one: a paraphrase is closer than an unrelated sentence
    a, b, c = embed(["I have the green key", "I am holding the green key", "the sky is blue"])
    assert a @ b > a @ c


def test_each_distinct_string_is_embedded_once_and_alone():
    # a mission no task has, so no earlier test can have embedded these (the cache is global)
    strings = [f"count the stars twice and I have the {c} box" for c in ("red", "blue")]
    before = len(text._cache)
    first = embed([strings[0], strings[1], strings[0]])
    assert len(text._cache) == before + 2
    assert np.array_equal(first[0], first[2])
    assert text._cache[strings[0]] is text._cache[strings[0]]
    again = embed([strings[1]])  # the same vector whatever it was asked with
    assert np.array_equal(again[0], first[1])
    direct = text.load_model().encode([strings[1]], convert_to_numpy=True)[0]
    np.testing.assert_allclose(first[1], direct, atol=1e-6)


def test_text_table_gives_stable_rows():
    table = TextTable()
    ids = table.ids(["b", "a", "b"])
    assert ids.tolist() == [0, 1, 0] and len(table) == 2
    assert table.ids(["a", "c"]).tolist() == [1, 2]
    assert table.vectors.shape == (3, TEXT_DIM)
    assert np.array_equal(table.vectors[1].numpy(), embed(["a"])[0])
