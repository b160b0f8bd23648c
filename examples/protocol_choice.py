"""The protocol screen's rule (docs/protocol/README.md, "How the protocol is chosen"), applied
to a study report: each one-change row against the `paper` row, task by task, and the
candidate protocol. Reads only dqn's rows; `paper` is the study's `dqn` label.

    esc study report studies/protocol-screen.toml --eval-epsilon 0.05 --min-seeds 8
    python examples/protocol_choice.py results/protocol-screen/study.json \
        --runs results/protocol-screen/runs

An option is helpful on a task if its row is ahead of `paper` on final success or on AUC,
harmful if behind on either; the candidate takes every option helpful on at least one task
and harmful on none. A task where a row is missing is listed as not screened yet. Arms
named ``combined...`` are combination rows (step 3 of the rule), not options: each is
listed with its verdicts against `paper` and against random, and, given the kept runs
(``--runs``), against the one-change row with the highest final success on each task, by
eval's rule on final success and on AUC (step 3: a combination behind that row on final
success somewhere loses an option).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from esc_cli.analysis.report import EvalConfig, load_runs, summarize_method
from esc_cli.runners.studyreport import pairwise

NOT_OPTIONS = ("random", "paper")  # the floor and the reference, not one-change rows
COMBINED = "combined"  # the prefix of a combination row's arm name


def judge(arm: dict) -> str:
    """helpful, harmful or neither, from the arm's two verdicts against `paper`."""
    verdicts = (arm.get("vs_dqn"), arm.get("auc_vs_dqn"))
    if "behind" in verdicts:
        return "harmful"
    return "helpful" if "ahead" in verdicts else "neither"


def kept_runs(runs: Path, task: str, arm: str) -> list[Path]:
    """The kept run of a (task, arm), or its shards' (runs/<task>/<arm>/seeds-A-B/)."""
    return sorted(m.parent for m in (runs / task / arm).rglob("manifest.json"))


def pooled(runs: Path, task: str, arm: str, config: EvalConfig):
    """A row's per-seed curves (its shards pooled), as eval reads them."""
    _, methods = load_runs(kept_runs(runs, task, arm), config.eval_epsilon)
    if len(methods) != 1:
        raise SystemExit(f"{runs / task / arm}: holds runs of {len(methods)} labels, not one")
    return next(iter(methods.values()))


def against(runs: Path, task: str, row: str, other: str, config: EvalConfig) -> str:
    """The combination row against another row of the task: eval's verdicts on final
    success and on AUC, from the kept runs' per-seed curves."""
    mine, theirs = pooled(runs, task, row, config), pooled(runs, task, other, config)
    final, _, auc, _ = pairwise(mine, theirs, summarize_method(mine, config),
                                summarize_method(theirs, config), config)
    return f"final {final}, AUC {auc}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study_json", type=Path)
    parser.add_argument("--runs", type=Path, help="The study's kept runs (runs/<task>/<arm>/): "
                        "also judge each combination against the best one-change row.")
    parser.add_argument("--eval-epsilon", type=float, default=0.05,
                        help="The curve read from each run (default 0.05, the screen's).")
    parser.add_argument("--min-seeds", type=int, default=8,
                        help="Seeds below which no verdict is given (default 8, the screen's).")
    args = parser.parse_args()
    if args.runs is not None and not args.runs.is_dir():
        parser.error(f"--runs {args.runs}: no such directory")
    config = EvalConfig(eval_epsilon=args.eval_epsilon, min_seeds=args.min_seeds)
    study = json.loads(args.study_json.read_text())
    tasks = study["tasks"]
    arms = {arm for t in tasks.values() for arm in [*t["arms"], *t["missing"]]}
    combined = sorted(arm for arm in arms if arm.startswith(COMBINED))
    options = sorted(arms - set(NOT_OPTIONS) - set(combined))
    print("| option | " + " | ".join(tasks) + " |")
    print("|---|" + "---|" * len(tasks))
    chosen, unscreened = [], []
    for option in options:
        cells, judged = [], []
        for entry in tasks.values():
            arm = entry["arms"].get(option)
            if arm is None or "paper" not in entry["arms"]:
                cells.append("not screened yet")
            elif "auc_vs_dqn" not in arm:
                cells.append("report predates the AUC verdict: report again")
            else:
                judged.append(judge(arm))
                cells.append(f"{judged[-1]} (final {arm['vs_dqn']}, AUC {arm['auc_vs_dqn']})")
        print(f"| `{option}` | " + " | ".join(cells) + " |")
        if len(judged) < len(tasks):
            unscreened.append(option)
        if "helpful" in judged and "harmful" not in judged:
            chosen.append(option)
    print()
    print("candidate so far: eps 0.05" + "".join(f" + {o}" for o in chosen))
    if unscreened:
        print(f"not screened on every task yet: {', '.join(unscreened)}")
    for row in combined:
        cells = []
        for name, entry in tasks.items():
            arm = entry["arms"].get(row)
            cells.append(f"{name}: not run yet" if arm is None else
                         f"{name}: final {arm.get('vs_dqn')}, AUC {arm.get('auc_vs_dqn')} "
                         f"against paper; {arm.get('vs_random')} against random")
        print(f"combination `{row}`: " + "; ".join(cells))
        if args.runs is None:
            continue
        for name, entry in tasks.items():
            one_change = {o: a for o, a in entry["arms"].items() if o in options}
            if row not in entry["arms"] or not one_change:
                continue
            best = max(one_change, key=lambda o: one_change[o]["final_success"])
            print(f"  {name}: against the best one-change row `{best}` "
                  f"({one_change[best]['final_success']:.3f}): "
                  f"{against(args.runs, name, row, best, config)}")


if __name__ == "__main__":
    main()
