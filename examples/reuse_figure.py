"""One figure of AUC relative to dqn from several study reports that share dqn's runs: a panel
per task, each reuse with its interval and its controls hollow just below it (as
``esc study report``'s study-auc.png draws one study).

    python examples/reuse_figure.py OUT.png results/reuse-screen/study.json \
        results/variants-screen/study.json [--arms e3b-vae,fb,mix-annealed,...]

Ratios from two reports are on one scale only if their dqn is the same run: on every task the
reports share, dqn's seeds, final success and AUC must agree, or the script says which
reports differ and writes nothing. An arm name that two reports both hold is kept from
each, suffixed with its study's name, unless its numbers are the same in both (the same
runs, kept by id in each: a shared control), then once. ``--arms`` keeps only the arms
named (their controls come with them); by default every arm but dqn and random.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from esc_cli.analysis.studyplots import plot_auc_ratio

REFERENCE, FLOOR = "dqn", "random"
SAME = ("seeds", "final_success", "auc")  # what makes two reports' dqn one run


def merge(reports: list[dict], keep: set[str] | None) -> tuple[dict, dict]:
    """The reports' arms in one result (dqn once per task) and every arm's controls."""
    tasks: dict[str, dict] = {}
    controls: dict[str, list[str]] = {}
    first_dqn: dict[str, tuple[str, dict]] = {}
    holders: dict[str, set[tuple]] = {}  # arm -> its distinct numbers over the reports
    for report in reports:
        for arm in {a for entry in report["tasks"].values() for a in entry["arms"]}:
            holders.setdefault(arm, set()).add(numbers_of(report, arm))
    for report in reports:
        study = report["study"]
        for task, entry in report["tasks"].items():
            arms = tasks.setdefault(task, {"arms": {}})["arms"]
            dqn = entry["arms"].get(REFERENCE)
            if dqn is not None:
                seen = first_dqn.setdefault(task, (study, dqn))
                if any(seen[1].get(k) != dqn.get(k) for k in SAME):
                    raise SystemExit(f"error: {seen[0]} and {study} have different dqn runs "
                                     f"on {task}: their ratios are not on one scale")
                arms[REFERENCE] = seen[1]
            rename = {a: (f"{a} ({study})" if len(holders[a]) > 1 else a)
                      for a in entry["arms"] if a not in (REFERENCE, FLOOR)}
            for arm, name in rename.items():
                numbers = entry["arms"][arm]
                if keep is not None and arm not in keep and not any(
                        arm in entry["arms"].get(k, {}).get("vs_control", {}) for k in keep):
                    continue
                arms[name] = numbers
                for control in numbers.get("vs_control", {}):
                    found = controls.setdefault(name, [])
                    if rename.get(control, control) not in found:
                        found.append(rename.get(control, control))
    return {"tasks": tasks}, {arm: tuple(c) for arm, c in controls.items()}


def numbers_of(report: dict, arm: str) -> tuple:
    """What tells an arm's runs in one report from another's: per task, SAME's values."""
    return tuple(sorted((task, *(entry["arms"][arm].get(k) for k in SAME))
                        for task, entry in report["tasks"].items() if arm in entry["arms"]))


def read_report(path: Path) -> dict:
    """A study report (esc study report's study.json), or one line saying what is wrong."""
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SystemExit(f"error: {path}: cannot read it as JSON ({error.__class__.__name__})"
                         "; make it with esc study report STUDY.toml") from None
    if not (isinstance(report, dict) and isinstance(report.get("tasks"), dict)
            and isinstance(report.get("study"), str)):
        raise SystemExit(f"error: {path}: not a study report (no study name or tasks); "
                         "make it with esc study report STUDY.toml")
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("reports", type=Path, nargs="+")
    parser.add_argument("--arms", default=None, help="comma-separated arms to keep")
    args = parser.parse_args(argv)
    reports = [read_report(path) for path in args.reports]
    keep = set(args.arms.split(",")) if args.arms else None
    result, controls = merge(reports, keep)
    if not any(len(e["arms"]) > 1 for e in result["tasks"].values()):
        raise SystemExit("error: no arm beside dqn in these reports (check --arms)")
    plot_auc_ratio(args.out, " + ".join(r["study"] for r in reports), result, controls)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
