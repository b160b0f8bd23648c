"""The named random streams draw exactly the numbers their bare offsets drew."""

from __future__ import annotations

import numpy as np

from esc_cli.base import seeding
from esc_cli.base.seeding import seed_rng, stream_seed


def test_streams_keep_their_numbers():
    named = {"EXPLORE": 1, "REPLAY_SAMPLE": 2, "ENV_RESET": 3, "EVAL_RESET": 4,
             "EVAL_EXPLORE": 5, "V_PROJ_INIT": 7_919_000, "COLLECT_DOMAIN": 3,
             "BATCH_SHUFFLE": 7, "BLOCK_SHUFFLE": 11, "PROBE_SPLIT": 13, "SF_EVAL_SHUFFLE": 1,
             "OFFLINE": 91, "OFFLINE_BEHAVIOUR": 1, "OFFLINE_RESET": 2, "OFFLINE_GREEDY": 3,
             "OFFLINE_GREEDY_RESET": 4, "OFFLINE_INIT": 5, "OFFLINE_SPLIT": 6,
             "EXAMPLE_RESET": 9, "EXAMPLE_EXPLORE": 10}
    assert {name: getattr(seeding, name) for name in named} == named


def test_seed_rng_and_stream_seed_are_the_seed_sequences_they_replace():
    for seed in (0, 3, 2**31 + 5):
        old = np.random.default_rng(np.random.SeedSequence([seed, 91, 1])).random(4)
        assert np.array_equal(seed_rng(seed, seeding.OFFLINE, 1).random(4), old)
        old = np.random.default_rng([seed, 7, 2]).permutation(50)  # the list form, data.py's
        assert np.array_equal(seed_rng(seed, seeding.BATCH_SHUFFLE, 2).permutation(50), old)
        old = int(np.random.SeedSequence([seed, 91, 2, 17]).generate_state(1)[0])
        assert stream_seed(seed, seeding.OFFLINE, seeding.OFFLINE_RESET, 17) == old
