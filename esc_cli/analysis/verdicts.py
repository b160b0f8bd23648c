"""eval's verdict rule, on summaries (the dicts of ``summary.json``): a method against a
baseline, against the uniform policy, and whether a task is "on the floor"."""

from __future__ import annotations

from esc_cli.analysis.runlabels import BASELINE, METHOD, RANDOM


def compare(method: dict, baseline: dict, improvement: dict, min_seeds: int) -> str:
    """The verdict of dqn-embodied against a baseline.

    'ahead' needs both the probability-of-improvement interval above 0.5 and the
    final-success intervals apart (ours above); 'behind' the mirror image; otherwise 'not
    distinguishable' (touching intervals overlap). Below ``min_seeds`` seeds on either
    side: 'too few seeds'.
    """
    if min(method["seeds"], baseline["seeds"]) < min_seeds:
        return "too few seeds"
    if improvement["ci_low"] > 0.5 and method["ci_low"] > baseline["ci_high"]:
        return "ahead"
    if improvement["ci_high"] < 0.5 and method["ci_high"] < baseline["ci_low"]:
        return "behind"
    return "not distinguishable"


def on_the_floor(summaries: dict) -> bool | None:
    """Whether the task is on the floor: dqn not ahead of random (None: either is absent)."""
    if BASELINE not in summaries or RANDOM not in summaries:
        return None
    return summaries[BASELINE].get("vs_random") != "ahead"


def comparisons(summary: dict) -> dict[str, str]:
    """Baseline -> verdict of dqn-embodied against it (empty without dqn-embodied)."""
    methods = summary["methods"]
    if METHOD not in methods:
        return {}
    pi = methods[METHOD]["prob_improvement"]
    return {b: compare(methods[METHOD], s, pi[b], summary["min_seeds"])
            for b, s in methods.items() if b != METHOD}
