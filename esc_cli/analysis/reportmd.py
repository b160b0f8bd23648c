"""``summary.md``: a report's table and sentences, from its ``summary.json`` dict alone (so
the pipeline and ``esc study`` can print a report they did not compute)."""

from __future__ import annotations

from esc_cli.analysis.claims import claims_markdown
from esc_cli.analysis.runlabels import CONFIDENCE, shown
from esc_cli.analysis.verdicts import comparisons
from esc_cli.methods.registry import BASELINE, RANDOM
from esc_cli.methods.registry import PAPER_METHOD as METHOD


def _interval(low: float, high: float) -> str:
    return f"[{low:.3f}, {high:.3f}]"


def markdown_table(summary: dict) -> str:
    """The summary as a markdown table, one row per method."""
    pct = round(100 * summary.get("confidence", CONFIDENCE))
    threshold = summary.get("threshold")
    rows = [
        f"| method | seeds | final success | {pct}% CI | IQM | IQM {pct}% CI | AUC "
        f"| AUC {pct}% CI | steps to {threshold} | reaches dqn's final | P(reach) |",
        "|---|---:|---:|---|---:|---|---:|---|---:|---:|---:|",
    ]
    for method, s in summary["methods"].items():
        reached = "never" if s["steps_to_threshold"] is None else f"{s['steps_to_threshold']:,}"
        rows.append(
            f"| {shown(method)} | {s['seeds']} | {s['final_success']:.3f} "
            f"| {_interval(s['ci_low'], s['ci_high'])} | {s['iqm']:.3f} "
            f"| {_interval(s['iqm_ci_low'], s['iqm_ci_high'])} | {s['auc']:.3f} "
            f"| {_interval(s['auc_ci_low'], s['auc_ci_high'])} | {reached} "
            f"| {_reach_step(s)} | {_reach_p(s)} |"
        )
    return "\n".join(rows)


def _reach_step(s: dict) -> str:
    if "steps_to_dqn_final" not in s:
        return "-"
    return "never" if s["steps_to_dqn_final"] is None else f"{s['steps_to_dqn_final']:,}"


def _reach_p(s: dict) -> str:
    return f"{s['p_reach']:.2f}" if "p_reach" in s else "-"


def comparison_sentences(summary: dict) -> list[str]:
    """One sentence per baseline: is dqn-embodied ahead, behind, or not distinguishable."""
    methods = summary["methods"]
    if METHOD not in methods:
        return [f"{METHOD} is not among the runs ({', '.join(methods)}), so it is compared "
                "with no baseline."]
    if len(methods) == 1:
        return [f"{METHOD} is the only method among the runs, so it is compared with no baseline."]
    ours = methods[METHOD]
    sentences = []
    for baseline, verdict in comparisons(summary).items():
        theirs, pi = methods[baseline], ours["prob_improvement"][baseline]
        numbers = (f"final success {ours['final_success']:.3f} "
                   f"{_interval(ours['ci_low'], ours['ci_high'])} against "
                   f"{theirs['final_success']:.3f} "
                   f"{_interval(theirs['ci_low'], theirs['ci_high'])}, P({METHOD} > "
                   f"{baseline}) = {pi['value']:.2f} {_interval(pi['ci_low'], pi['ci_high'])}")
        seeds = min(ours["seeds"], theirs["seeds"])
        text = {
            "ahead": f"{METHOD} is ahead of {baseline}: {numbers}.",
            "behind": f"{METHOD} is behind {baseline}: {numbers}.",
            "not distinguishable": f"{METHOD} is not distinguishable from {baseline}: "
                                   f"{numbers}.",
            "too few seeds": f"{METHOD} against {baseline}: too few seeds for a verdict "
                             f"({seeds}); {numbers}.",
        }[verdict]
        sentences.append(text)
    return sentences


def random_sentences(summary: dict) -> list[str]:
    """The floor: each method against the uniform random policy, by the same rule."""
    methods = summary["methods"]
    judged = {m: s for m, s in methods.items() if "vs_random" in s}
    if not judged:
        return []
    r = methods[RANDOM]
    lines = ["", f"Against the uniform random policy (random: final success "
             f"{r['final_success']:.3f} {_interval(r['ci_low'], r['ci_high'])}), by the same "
             "rule:", ""]
    for m, s in judged.items():
        p = s["vs_random_prob_improvement"]
        lines.append(f"- {m}: {s['vs_random']} (final success {s['final_success']:.3f}, "
                     f"P({m} > random) = {p['value']:.2f} "
                     f"{_interval(p['ci_low'], p['ci_high'])})")
    if summary.get("on_the_floor"):
        lines += ["", f"On the floor: {BASELINE} is not ahead of random here, so no claim "
                  "about this task can be judged (the claims below are marked)."]
    return lines


def summary_markdown(summary: dict) -> str:
    """summary.md: a title, the table, the verdict rule, and the comparison sentences."""
    pct = round(100 * summary.get("confidence", CONFIDENCE))
    noise = [f"{m} {s['binomial_se_final']:.3f} ({s['eval_episodes']} episodes)"
             for m, s in summary["methods"].items() if s.get("binomial_se_final") is not None]
    lines = [
        f"# {summary['task']}",
        "",
        markdown_table(summary),
        "",
        f"Final success is the mean over seeds at the last evaluation, IQM its interquartile "
        f"mean (25 % trimmed each side), AUC the mean success over all evaluations. Intervals "
        f"are {pct}% bootstrap intervals over seeds (scipy.stats.bootstrap, BCa where defined, "
        f"else percentile; {summary.get('bootstrap_samples')} resamples).",
        "",
        f"Verdict rule: with at least {summary['min_seeds']} seeds per method, {METHOD} is "
        f"*ahead* of a baseline when the {pct}% interval of P({METHOD} > baseline) (the "
        "Mann-Whitney U over n·m on final success) lies above 0.5 and the final-success "
        "intervals do not overlap; *behind* in the mirror case; otherwise *not "
        "distinguishable*. Fewer seeds: no verdict.",
        "",
    ]
    eps = summary.get("eval_epsilon", 0.0)
    lines += [(f"Success is scored by an epsilon-greedy policy, epsilon = {eps:g} "
               "(--eval-epsilon), not greedily." if eps else
               "Success is scored by the greedy policy (epsilon = 0)."), ""]
    if summary.get("shared_options"):
        lines += ["Every learning run shares these options (left out of the labels): "
                  + ", ".join(summary["shared_options"]) + ".", ""]
    if noise:
        lines += ["Mean binomial standard error of one seed's final success rate (the noise "
                  "inside each curve point): " + ", ".join(noise) + ".", ""]
    final_steps = {s["final_step"] for s in summary["methods"].values()}
    if len(final_steps) > 1:
        ends = ", ".join(f"{m} {s['final_step']:,}" for m, s in summary["methods"].items())
        lines += [f"Note: the methods end at different steps ({ends}).", ""]
    lines += [f"- {sentence}" for sentence in comparison_sentences(summary)]
    lines += random_sentences(summary)
    claims = claims_markdown(summary.get("claims", {}))
    if claims:
        lines += ["", "The paper's claims about its comparison, each by the same rule "
                  "(esc_cli/analysis/claims.py):", "", *claims]
    return "\n".join(lines) + "\n"


# -- files ---------------------------------------------------------------------------------
