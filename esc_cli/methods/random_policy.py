"""``random``: the uniform policy over the 6 actions, scored in the same rounds as a run of
``--steps`` (no network, no training): the floor every report shows."""

from __future__ import annotations

from dataclasses import dataclass

from esc_cli.methods.core import Method


@dataclass(frozen=True)
class RandomHyper:
    """``random``: the uniform policy over the 6 actions; no network, no hyperparameters."""


class Random(Method):
    name = "random"
    rate = 100_000
    Hyper = RandomHyper
    text = False
    learns = False
    cite = "the uniform random policy"
    summary = "the uniform policy over the 6 actions: the floor"
