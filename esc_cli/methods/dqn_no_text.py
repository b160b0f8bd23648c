"""``dqn-no-text``: the same DQN on the view x alone, without the text embedding z (the
paper's ablation of the text sensor)."""

from __future__ import annotations

from dataclasses import dataclass

from esc_cli.methods.dqn import DQN, DQNHyper


@dataclass(frozen=True)
class DQNNoTextHyper(DQNHyper):
    """``dqn-no-text``: the same DQN on x alone."""


class DQNNoText(DQN):
    name = "dqn-no-text"
    rate = 1480
    in_paper = True
    Hyper = DQNNoTextHyper
    text = False
    cite = "Jin, Zhang & Luo (the paper's baseline without the text sensor)"
    summary = "DQN on the view x alone"
