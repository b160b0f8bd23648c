"""eval's verdict rule, on summaries (the dicts of ``summary.json``): a method against a
baseline, against the uniform policy, and whether a task is "on the floor"."""

from __future__ import annotations

from esc_cli.analysis.stats import REACH_P
from esc_cli.methods.registry import BASELINE, RANDOM
from esc_cli.methods.registry import PAPER_METHOD as METHOD


def compare(method: dict, baseline: dict, improvement: dict, min_seeds: int,
            of: str = "") -> str:
    """The verdict of dqn-embodied against a baseline.

    'ahead' needs both the probability-of-improvement interval above 0.5 and the
    final-success intervals apart (ours above); 'behind' the mirror image; otherwise 'not
    distinguishable' (touching intervals overlap). Below ``min_seeds`` seeds on either
    side: 'too few seeds'. ``of="auc_"`` applies the same rule to the AUC's intervals (then
    ``improvement`` is P(method > baseline) on each seed's AUC).
    """
    low, high = f"{of}ci_low", f"{of}ci_high"
    if min(method["seeds"], baseline["seeds"]) < min_seeds:
        return "too few seeds"
    if improvement["ci_low"] > 0.5 and method[low] > baseline[high]:
        return "ahead"
    if improvement["ci_high"] < 0.5 and method[high] < baseline[low]:
        return "behind"
    return "not distinguishable"


def pays_off(auc_vs_dqn: str, vs_dqn: str, p_reach: float | None) -> bool:
    """A reuse pays off against dqn: AUC ahead, final success not behind, and dqn's final
    mean success reached by half of dqn's steps in at least REACH_P of the seed resamples
    (:func:`esc_cli.analysis.stats.p_reach`)."""
    return (auc_vs_dqn == "ahead" and vs_dqn in ("ahead", "not distinguishable")
            and p_reach is not None and p_reach >= REACH_P)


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
