"""The reuse screen's rule (studies/reuse-screen.toml), applied to its study report: which
reuses go on to the 16-seed verdict.

    esc study report studies/reuse-screen.toml --eval-epsilon 0.05 --min-seeds 8
    python examples/reuse_choice.py results/reuse-screen/study.json

The rule, written before the screen's rows landed:

1. A *reuse* is an arm with a control (the study file's ``control``; the report's
   ``vs_control``). The controls, ``dqn`` and ``random`` are not reuses.
2. A reuse goes on to the verdict (16 seeds at seeds 0-15) if eval puts it behind dqn on no
   task, by final success or by AUC; its controls go with it, whatever their own cells.
3. A reuse behind dqn on a task is out at once; one behind nowhere yet but not screened on
   every task is "not screened yet", never taken.

Also printed for each reuse and task: AUC relative to dqn's, the reach test (P(reach) at
half of dqn's steps) and the cells against its control. At 8 seeds these are the screen's
signs, not the verdict: the goal (AUC ahead of dqn, final not behind, P(reach) >= 0.9, not
matched by the control, on every task) is judged on the verdict's 16 seeds alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REFERENCE, FLOOR = "dqn", "random"


def reuses(tasks: dict) -> dict[str, list[str]]:
    """Each reuse (an arm with a control somewhere in the report) and its controls."""
    found: dict[str, set[str]] = {}
    for entry in tasks.values():
        for name, arm in entry["arms"].items():
            if arm.get("vs_control"):
                found.setdefault(name, set()).update(arm["vs_control"])
    return {name: sorted(controls) for name, controls in sorted(found.items())}


def cell(arm: dict, ref: dict) -> dict:
    """One reuse on one task: its verdicts against dqn and its controls, its AUC ratio."""
    ratio = arm["auc"] / ref["auc"] if ref["auc"] > 0 else float("inf")
    return {"final": arm.get("vs_dqn"), "auc": arm.get("auc_vs_dqn"), "ratio": ratio,
            "p_reach": arm.get("p_reach"),
            "behind": "behind" in (arm.get("vs_dqn"), arm.get("auc_vs_dqn")),
            "controls": {c: (v, v) if isinstance(v, str) else (v.get("final"), v.get("auc"))
                         for c, v in arm.get("vs_control", {}).items()}}  # str: not complete


def choose(study: dict) -> dict:
    """The rule on a study report: each reuse's cells, those taken to the verdict, the rest."""
    tasks = study["tasks"]
    found = reuses(tasks)
    table, taken, behind, unscreened = {}, [], [], []
    for name in found:
        cells = {}
        for task, entry in tasks.items():
            arm, ref = entry["arms"].get(name), entry["arms"].get(REFERENCE)
            cells[task] = None if arm is None or ref is None else cell(arm, ref)
        table[name] = cells
        if any(c is not None and c["behind"] for c in cells.values()):
            behind.append(name)  # out, whatever its tasks not screened yet
        elif any(c is None for c in cells.values()):
            unscreened.append(name)
        else:
            taken.append(name)
    verdict_arms = sorted({*taken, *(c for t in taken for c in found[t])})
    return {"table": table, "taken": taken, "behind": behind, "unscreened": unscreened,
            "verdict_arms": verdict_arms}


def describe(c: dict | None) -> str:
    if c is None:
        return "not screened yet"
    reach = "" if c["p_reach"] is None else f", P(reach) {c['p_reach']:.2f}"
    versus = "; ".join(f"vs {name}: final {f}, AUC {a}" for name, (f, a) in c["controls"].items())
    return (f"final {c['final']}, AUC {c['auc']} (x{c['ratio']:.2f}){reach}"
            + (f"; {versus}" if versus else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study_json", type=Path)
    args = parser.parse_args()
    try:
        study = json.loads(args.study_json.read_text())
        tasks = study["tasks"]
        result = choose(study)
    except (OSError, ValueError, KeyError, TypeError) as err:
        sys.exit(f"error: {args.study_json}: not a study report ({err}); run esc study report")
    if not result["table"]:
        sys.exit(f"error: {args.study_json}: no arm has a control; is this the reuse screen's "
                 "report? run esc study report on studies/reuse-screen.toml")
    print("| reuse | " + " | ".join(tasks) + " |")
    print("|---|" + "---|" * len(tasks))
    for name, cells in result["table"].items():
        print(f"| `{name}` | " + " | ".join(describe(c) for c in cells.values()) + " |")
    print()
    print("behind dqn on a task: " + (", ".join(result["behind"]) or "none"))
    if result["unscreened"]:
        print("not screened on every task yet: " + ", ".join(result["unscreened"]))
    runs = f" (its runs, controls included: {', '.join(result['verdict_arms'])})"
    print("to the 16-seed verdict: " + (", ".join(result["taken"]) or "none")
          + (runs if result["taken"] else ""))


if __name__ == "__main__":
    main()
