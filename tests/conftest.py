"""Shared fixtures: tiny but real artifacts, made once per test session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

TINY_DOMAINS = 3
TINY_SAMPLES_PER_DOMAIN = 700  # 3 x 700 = 2,100 samples: every stage runs in seconds


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A real 3-domain dataset artifact (collect on real minigrid envs, real zarr)."""
    from esc_cli.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("artifacts") / "dataset"
    config = CollectConfig(
        domains=TINY_DOMAINS, samples_per_domain=TINY_SAMPLES_PER_DOMAIN, episode_length=50, seed=0
    )
    artifact, _ = collect(config, workers=1, out=out, quiet=True)
    return artifact
