"""The paper's four claims about its comparison (Sec. 4), judged on one task's runs.

The paper reports, for its downstream task: (1) without text DQN cannot solve the task,
(2) experience replay of the pre-training data is worse than plain DQN, (3) DQN on the
frozen VAE is the worst method, (4) dqn-embodied is the best. Each claim is a set of
pairwise comparisons, judged by eval's own rule (``esc_cli.analysis.report.compare``: the
probability-of-improvement interval above 0.5 and the final-success intervals apart):

- ``dqn-no-text fails``: dqn-no-text behind dqn;
- ``er worse than dqn``: er behind dqn;
- ``dqn-vae worst``: dqn-vae behind each other method;
- ``dqn-embodied best``: dqn-embodied ahead of each other method.

A claim *holds* when every comparison goes its way, *does not hold* when one goes the
other way, and is *not distinguishable* otherwise (``too few seeds`` below eval's floor).
Only the five methods themselves take part; ablation variants (``method[...]``) do not.
While some of the methods a claim compares with are not run, it is judged only once the
present comparisons already settle it (one of them goes the other way: *does not hold*
whatever the missing ones show); it then lists the missing methods (``missing``).
"""

from __future__ import annotations

from esc_cli.analysis import stats
from esc_cli.methods.registry import PAPER_METHODS

FIVE = PAPER_METHODS  # the paper's five
# claim -> (the method it is about, the direction it claims, the methods it is compared with;
# None: every other of the five present)
CLAIMS = {
    "dqn-no-text fails": ("dqn-no-text", "behind", ("dqn",)),
    "er worse than dqn": ("er", "behind", ("dqn",)),
    "dqn-vae worst": ("dqn-vae", "behind", None),
    "dqn-embodied best": ("dqn-embodied", "ahead", None),
}
OPPOSITE = {"ahead": "behind", "behind": "ahead"}
PHRASE = {"ahead": "ahead of", "behind": "behind",
          "not distinguishable": "not distinguishable from",
          "too few seeds": "(too few seeds) against"}


def judge(verdicts: list[str], direction: str) -> str:
    """A claim's overall verdict from its pairwise verdicts (claimed ``direction``)."""
    if "too few seeds" in verdicts:
        return "too few seeds"
    if OPPOSITE[direction] in verdicts:
        return "does not hold"
    if all(v == direction for v in verdicts):
        return "holds"
    return "not distinguishable"


def paper_claims(success_final: dict, summaries: dict, bootstrap_samples: int,
                 rng_for, compare, min_seeds: int) -> dict[str, dict]:
    """Each claim whose methods are all present, or already contradicted by the present
    ones: its pairs, its verdict and (when some are not run) the ``missing`` methods.

    ``success_final[m]`` is method m's final success per seed (seeds,); ``summaries[m]``
    its summary (final success and interval, seeds); ``rng_for(name)`` the bootstrap
    stream of one comparison, so adding a method changes no other number; ``compare`` is
    eval's verdict rule (a's summary, b's, P(a > b), min_seeds) -> verdict.
    """
    claims = {}
    for claim, (method, direction, against) in CLAIMS.items():
        others = [m for m in (against or FIVE) if m != method]
        present = [m for m in others if m in summaries]
        if method not in summaries or not present:
            continue
        pairs = {}
        for other in present:
            p = stats.prob_improvement(success_final[method], success_final[other],
                                       bootstrap_samples, rng_for(f"{method}>{other}"))
            pairs[other] = {"verdict": compare(summaries[method], summaries[other], p, min_seeds),
                            "prob_improvement": p}
        verdict = judge([v["verdict"] for v in pairs.values()], direction)
        missing = [m for m in others if m not in summaries]
        if missing and verdict != "does not hold":
            continue  # the missing comparisons could still change it
        claims[claim] = {"method": method, "claimed": direction, "pairs": pairs,
                         "verdict": verdict, **({"missing": missing} if missing else {})}
    return claims


def claims_markdown(claims: dict[str, dict]) -> list[str]:
    """A table: claim, verdict, and each comparison's verdict with P(method > other)."""
    if not claims:
        return []
    rows = ["| the paper's claim | verdict | comparisons (by eval's rule) |", "|---|---|---|"]
    for claim, c in claims.items():
        parts = [f"{c['method']} {PHRASE[v['verdict']]} {other} (P = "
                 f"{v['prob_improvement']['value']:.2f} [{v['prob_improvement']['ci_low']:.2f}"
                 f", {v['prob_improvement']['ci_high']:.2f}])"
                 for other, v in c["pairs"].items()]
        if c.get("missing"):
            parts.append(f"not run: {', '.join(c['missing'])}")
        verdict = c["verdict"] + (" (on the floor: dqn is not ahead of random)"
                                  if c.get("on_the_floor") else "")
        rows.append(f"| {claim} | {verdict} | {'; '.join(parts)} |")
    return rows
