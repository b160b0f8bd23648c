"""The baseline screen's rule (studies/baseline-screen.toml), applied to its study report:
one dqn config for all three tasks, chosen on dqn alone.

    esc study report studies/baseline-screen.toml --eval-epsilon 0.05 --min-seeds 8
    python examples/baseline_choice.py results/baseline-screen/study.json

The rule, written before the screen's rows landed:

1. Each row changes one hyperparameter of `field` dqn (the study's ``dqn`` arm). It is
   scored on each task by its AUC relative to `field` dqn's (AUC / AUC_dqn).
2. A row is *harmful* on a task if eval puts it behind `field` dqn on final success or on
   AUC, *helpful* if ahead on either and behind on neither. A change is taken if it is
   helpful on at least one task and harmful on none (one config for the suite: a
   "generally reusable" reuse is judged on every task, so the baseline is not tuned per task).
3. Where two taken rows set the same hyperparameter, the one with the higher mean AUC ratio
   over the tasks is taken. The taken changes are screened together (arms ``combined...``),
   then confirmed at 16 seeds beside `field` dqn and random.
4. What is confirmed: the combination if it is harmful on no task; if it is harmful on one,
   the taken change with the highest mean AUC ratio alone (each taken change is harmful
   nowhere on its own). One taken change is confirmed as it is, with no combination; none
   taken leaves `field` as it is.

Also printed: the best row per task by AUC ratio, what a per-task choice would leave on the
table (a secondary line, never the choice). Arms ``random``, ``dqn`` and ``combined...`` are
not one-change rows. A task whose row is missing is "not screened yet".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REFERENCE, FLOOR, COMBINED = "dqn", "random", "combined"


def verdict(arm: dict) -> str:
    """helpful, harmful or neither, from the row's two verdicts against `field` dqn."""
    both = (arm.get("vs_dqn"), arm.get("auc_vs_dqn"))
    return "harmful" if "behind" in both else "helpful" if "ahead" in both else "neither"


def sets(study: dict, row: str) -> list[str]:
    """The hyperparameters a row sets, read from its label
    (``dqn[train_frequency=4,hidden=128,128]`` -> train_frequency, hidden)."""
    for entry in study["tasks"].values():
        label = entry["arms"].get(row, {}).get("label", "")
        if "[" in label:
            parts = label.split("[", 1)[1].rstrip("]").split(",")
            return [part.split("=", 1)[0] for part in parts if "=" in part]
    return [row]


def changed(study: dict, row: str) -> str:
    """The one hyperparameter a one-change row sets."""
    return sets(study, row)[0]


def choose(study: dict) -> dict:
    """The rule on a study report: each row's cells, the taken changes, the best per task."""
    tasks = study["tasks"]
    rows = sorted({a for t in tasks.values() for a in [*t["arms"], *t.get("missing", [])]}
                  - {REFERENCE, FLOOR})
    options = [r for r in rows if not r.startswith(COMBINED)]
    table, taken, unscreened, best = {}, {}, [], {}
    for row in options:
        cells, ratios = {}, []
        for name, entry in tasks.items():
            arm, ref = entry["arms"].get(row), entry["arms"].get(REFERENCE)
            if arm is None or ref is None:
                cells[name] = None
                continue
            ratio = arm["auc"] / ref["auc"] if ref["auc"] > 0 else float("inf")
            cells[name] = (verdict(arm), ratio, arm.get("vs_dqn"), arm.get("auc_vs_dqn"))
            ratios.append(ratio)
            if ratio > best.get(name, ("", 0.0))[1]:
                best[name] = (row, ratio)
        table[row] = cells
        judged = [c[0] for c in cells.values() if c is not None]
        if len(judged) < len(tasks):
            unscreened.append(row)
        elif "helpful" in judged and "harmful" not in judged:
            name = changed(study, row)
            mean = sum(ratios) / len(ratios)
            if name not in taken or mean > taken[name][1]:
                taken[name] = (row, mean)
    combined = [r for r in rows if r.startswith(COMBINED)]
    # the combination: the combined... row that sets the taken changes, no more, no fewer
    exact = [r for r in combined if sorted(sets(study, r)) == sorted(taken)]
    return {"table": table, "taken": sorted(r for r, _ in taken.values()),
            "unscreened": unscreened, "best": best, "combined": combined,
            "confirm": to_confirm(tasks, sorted(taken.values(), key=lambda t: -t[1]), exact)}


def to_confirm(tasks: dict, taken: list[tuple[str, float]], combined: list[str]) -> str:
    """Step 4: the row to confirm at 16 seeds, or why there is none yet."""
    if not taken:
        return "none: no change is taken, field stays"
    if len(taken) == 1:
        return f"{taken[0][0]} (the one taken change)"
    if not combined:
        return "not yet: screen the taken changes combined (an arm named combined...)"
    row = combined[0]
    judged = [verdict(e["arms"][row]) for e in tasks.values() if row in e["arms"]]
    if len(judged) < len(tasks):
        return f"not yet: {row} is not screened on every task"
    if "harmful" in judged:
        return f"{taken[0][0]} ({row} is harmful on a task; the taken change of highest mean ratio)"
    return f"{row} (the combination, harmful on no task)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study_json", type=Path)
    args = parser.parse_args()
    try:
        study = json.loads(args.study_json.read_text())
        tasks = study["tasks"]
    except (OSError, ValueError, KeyError) as err:
        sys.exit(f"error: {args.study_json}: not a study report ({err}); run esc study report")
    result = choose(study)
    print("| row | " + " | ".join(tasks) + " |")
    print("|---|" + "---|" * len(tasks))
    for row, cells in result["table"].items():
        text = ["not screened yet" if c is None else
                f"{c[0]}: AUC x{c[1]:.2f} (final {c[2]}, AUC {c[3]})" for c in cells.values()]
        print(f"| `{row}` | " + " | ".join(text) + " |")
    print()
    print("taken: " + (", ".join(result["taken"]) or "none") + " (field dqn plus these)")
    if result["unscreened"]:
        print(f"not screened on every task yet: {', '.join(result['unscreened'])}")
    print("best row per task (secondary, not the choice): " + "; ".join(
        f"{name}: {row} (AUC x{ratio:.2f})" for name, (row, ratio) in result["best"].items()))
    for row in result["combined"]:
        cells = [f"{name}: not run yet" if row not in entry["arms"] else
                 f"{name}: {verdict(entry['arms'][row])} (final {entry['arms'][row]['vs_dqn']}, "
                 f"AUC {entry['arms'][row]['auc_vs_dqn']})" for name, entry in tasks.items()]
        print(f"combination `{row}`: " + "; ".join(cells))
    print(f"confirm at 16 seeds: {result['confirm']}")


if __name__ == "__main__":
    main()
