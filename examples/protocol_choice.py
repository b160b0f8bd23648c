"""The protocol screen's rule (docs/protocol/README.md, "How the protocol is chosen"), applied
to a study report: each one-change row against the `paper` row, task by task, and the
candidate protocol. Reads only dqn's rows; `paper` is the study's `dqn` label.

    esc study report studies/protocol-screen.toml --eval-epsilon 0.05 --min-seeds 8
    python examples/protocol_choice.py docs/protocol/study.json

An option is helpful on a task if its row is ahead of `paper` on final success or on AUC,
harmful if behind on either; the candidate takes every option helpful on at least one task
and harmful on none. A task where a row is missing is listed as not screened yet. Arms
named ``combined...`` are combination rows (step 3 of the rule), not options: each is
listed with its verdicts against `paper` and against random.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

NOT_OPTIONS = ("random", "paper")  # the floor and the reference, not one-change rows
COMBINED = "combined"  # the prefix of a combination row's arm name


def judge(arm: dict) -> str:
    """helpful, harmful or neither, from the arm's two verdicts against `paper`."""
    verdicts = (arm.get("vs_dqn"), arm.get("auc_vs_dqn"))
    if "behind" in verdicts:
        return "harmful"
    return "helpful" if "ahead" in verdicts else "neither"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study_json", type=Path)
    args = parser.parse_args()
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


if __name__ == "__main__":
    main()
