"""Random streams: every generator esc draws from is seeded by ``SeedSequence([seed,
stream, ...])``, one stream per purpose, so each purpose's numbers depend on the seed alone
(adding draws to one stream moves no other). The streams are named here, once; their
numbers are part of what makes a run reproduce bit for bit, so they never change.
"""

from __future__ import annotations

import numpy as np

# finetune, per seed s (downstream: runner and evaluation)
EXPLORE = 1  # the behaviour policy's coins and random actions: seed_rng(s, EXPLORE)
REPLAY_SAMPLE = 2  # replay minibatch indices: seed_rng(s, REPLAY_SAMPLE)
ENV_RESET = 3  # the training envs' resets: stream_seed(s, ENV_RESET)
EVAL_RESET = 4  # evaluation episodes' layouts: stream_seed(s, EVAL_RESET, round, episode)
EVAL_EXPLORE = 5  # evaluation's epsilon coins: seed_rng(s, EVAL_EXPLORE, round)
# added to the seed (not a stream of SeedSequence): V_proj's initial weights, apart from Q's
V_PROJ_INIT = 7_919_000

# pre-training
COLLECT_DOMAIN = 3  # one domain's rollouts: SeedSequence([seed, COLLECT_DOMAIN, domain])
BATCH_SHUFFLE = 7  # the dataset's batches in an epoch: seed_rng(seed, BATCH_SHUFFLE, epoch)
BLOCK_SHUFFLE = 11  # rows within the blocks of a round: (seed, BLOCK_SHUFFLE, epoch, round)
PROBE_SPLIT = 13  # train-sf's domain probes: the half of each domain's rows they fit on
# added to train-sf's seed: the held-out within-domain shuffles of its MI estimate
SF_EVAL_SHUFFLE = 1

# esc diagnose's offline learning: its own namespace, seed_rng(seed, OFFLINE, stream, ...)
OFFLINE = 91
OFFLINE_BEHAVIOUR = 1  # the fixed replay's uniform-random actions
OFFLINE_RESET = 2  # the fixed replay's episodes: stream_seed(seed, OFFLINE, 2, episode)
OFFLINE_GREEDY = 3  # greedy scoring's tie-breaking and epsilon coins
OFFLINE_GREEDY_RESET = 4  # greedy scoring's episodes
OFFLINE_INIT = 5  # offline Algorithm 2's network init (torch generator)
OFFLINE_SPLIT = 6  # the held-out split of the replay (torch generator)

# the examples' own episodes, apart from every stream a run uses
EXAMPLE_RESET = 9
EXAMPLE_EXPLORE = 10


def seed_rng(seed: int, stream: int, *keys: int) -> np.random.Generator:
    """The numpy generator of ``stream`` (and ``keys``: a round, an epoch) of ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([seed, stream, *keys]))


def stream_seed(seed: int, stream: int, *keys: int) -> int:
    """One integer of the same stream: an env reset's seed, a torch generator's seed."""
    return int(np.random.SeedSequence([seed, stream, *keys]).generate_state(1)[0])
