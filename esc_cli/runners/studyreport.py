"""`esc study report`: ``esc eval``'s report per task, and one view across the tasks.

Per task, the study's complete runs (kept and full alike; an arm with shards once all of
them are complete, pooled by eval) go through :func:`esc_cli.analysis.report.
evaluate` into ``<dir>/<task>/`` (``reports`` in the study file moves it; ``--out DIR``:
``DIR/<task>/``); a report with the same id already there is reused. Across the tasks, into
``<dir>`` (or ``--out``):

- ``study.json``: per task, each arm's final success, IQM and AUC with their intervals, its
  verdict against ``dqn`` (eval's rule, P(arm > dqn) on final success) and, where the study
  has a ``random`` arm, against random; for an arm with a ``control``, its verdicts against
  each control (``vs_control``, ``ahead_of_controls``, ``goal_met``); the paper's four
  claims; the arms not run yet;
- ``study.md``: the same as tables;
- ``study.png``: a row per task, a line per arm (mean success, bootstrap band);
- ``study-auc.png``: a panel per task, each arm's AUC relative to dqn's
  (``auc_vs_dqn_ratio``: mean over seeds of the arm's AUC over dqn's, with its bootstrap
  interval), each arm's controls beside it.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from esc_cli.analysis import stats
from esc_cli.analysis.claims import claims_markdown
from esc_cli.analysis.report import (
    EvalConfig,
    evaluate,
    load_runs,
    method_rng,
    read_summary,
)
from esc_cli.analysis.runlabels import CONFIDENCE, shown
from esc_cli.analysis.studyplots import plot_auc_ratio, plot_study
from esc_cli.analysis.verdicts import compare, pays_off
from esc_cli.base.artifacts import EscError, open_artifact
from esc_cli.methods.registry import BASELINE, RANDOM
from esc_cli.runners.study import status
from esc_cli.runners.studyfile import Study

NUMBERS = ("final_success", "ci_low", "ci_high", "iqm", "iqm_ci_low", "iqm_ci_high", "auc",
           "auc_ci_low", "auc_ci_high")


def holds_report(path: Path) -> bool:
    try:
        return open_artifact(path).kind == "report"
    except EscError:
        return False


def report(study: Study, out: Path | None = None, config: EvalConfig | None = None) -> dict:
    """Write every task's report and the study's view; returns study.json's dict."""
    config = config or EvalConfig()
    config.validate()
    rows = status(study)
    result = {"study": study.name, "file": str(study.file), "tasks": {}}
    curves = {}
    for task in study.tasks:
        task_rows = [r for r in rows if r.cell.task == task]
        # an arm is reported once all its runs are complete (its whole run, or every shard)
        missing = list(dict.fromkeys(r.cell.arm for r in task_rows if r.state != "complete"))
        done = [r for r in task_rows if r.state == "complete" and r.cell.arm not in missing]
        entry = {"missing": missing, "arms": {}}
        result["tasks"][task] = entry
        if not done:
            continue
        target = study.report_dir(task, out)
        # a report there is this study's earlier view of the task (fewer arms, another
        # epsilon): replaced; anything else there is refused by evaluate, as by esc eval
        artifact, _ = evaluate(config, [r.path for r in done], out=target,
                               replace=holds_report(target))
        summary = read_summary(artifact)
        _, methods = load_runs([r.path for r in done], config.eval_epsilon)
        entry["report"] = str(artifact.path)
        for row in done:
            label = next(m for m, s in summary["methods"].items() if row.cell.id in s["runs"])
            entry["arms"][row.cell.arm] = _arm(row.cell, label, summary, methods, config)
        _against_controls(entry["arms"], study.controls, summary, methods, config)
        entry["claims"] = summary.get("claims", {})
        entry["on_the_floor"] = summary.get("on_the_floor")
        curves[task] = _read_curves(artifact.path / "curves.csv", entry["arms"])
    target = out if out is not None else study.dir
    target.mkdir(parents=True, exist_ok=True)
    (target / "study.json").write_text(json.dumps(result, indent=2) + "\n")
    (target / "study.md").write_text(study_markdown(result))
    plot_study(target / "study.png", study.name, curves)
    plot_auc_ratio(target / "study-auc.png", study.name, result, study.controls)
    return result


def _arm(cell, label: str, summary: dict, methods: dict, config: EvalConfig) -> dict:
    """One arm's numbers and verdicts on one task."""
    s = summary["methods"][label]
    arm = {"method": cell.config.method, "label": label, "seeds": s["seeds"],
           **{k: s[k] for k in NUMBERS}}
    if label != BASELINE and BASELINE in methods and cell.config.method != RANDOM:
        (arm["vs_dqn"], arm["vs_dqn_prob_improvement"], arm["auc_vs_dqn"],
         arm["auc_vs_dqn_prob_improvement"]) = _pairwise(label, BASELINE, summary, methods,
                                                         config)
        # the first evaluation where the arm's mean success reaches dqn's final mean, and
        # the share of seed resamples in which it does by half of dqn's steps (eval's)
        arm["steps_to_dqn_final"], arm["p_reach"] = s["steps_to_dqn_final"], s["p_reach"]
        arm["pays_off"] = pays_off(arm["auc_vs_dqn"], arm["vs_dqn"], arm["p_reach"])
        arm["auc_vs_dqn_ratio"] = stats.ratio_of_means(
            methods[label].success.mean(axis=1), methods[BASELINE].success.mean(axis=1),
            config.bootstrap_samples, method_rng(config.seed, f"{label}>{BASELINE}:auc-ratio"))
    if "vs_random" in s:
        arm["vs_random"] = s["vs_random"]
        arm["vs_random_prob_improvement"] = s["vs_random_prob_improvement"]
    return arm


def pairwise(mine, theirs, mine_summary: dict, theirs_summary: dict,
             config: EvalConfig) -> tuple[str, dict, str, dict]:
    """eval's verdict of one method's curves (``MethodCurves``) against another's on final
    success and on each seed's AUC, with P(mine > theirs) of each: (final, P, AUC, P of AUC)."""
    a, b = mine.success, theirs.success  # (seeds, evaluations)
    key = f"{mine.method}>{theirs.method}"
    p = stats.prob_improvement(a[:, -1], b[:, -1], config.bootstrap_samples,
                               method_rng(config.seed, key))
    auc_p = stats.prob_improvement(a.mean(axis=1), b.mean(axis=1), config.bootstrap_samples,
                                   method_rng(config.seed, f"{key}:auc"))
    return (compare(mine_summary, theirs_summary, p, config.min_seeds), p,
            compare(mine_summary, theirs_summary, auc_p, config.min_seeds, of="auc_"), auc_p)


def _pairwise(label: str, other: str, summary: dict, methods: dict,
              config: EvalConfig) -> tuple[str, dict, str, dict]:
    """:func:`pairwise` of two labels of one task's report."""
    return pairwise(methods[label], methods[other], summary["methods"][label],
                    summary["methods"][other], config)


def _against_controls(arms: dict, controls: dict, summary: dict, methods: dict,
                      config: EvalConfig) -> None:
    """Each arm with a ``control`` against it, on one task: ``vs_control`` (per control,
    eval's verdicts on final success and AUC), ``ahead_of_controls`` (AUC ahead of every
    control: the gain is what the arm adds, not what its control keeps) and ``goal_met``
    (``pays_off`` and ahead of its controls); None while a control is not complete."""
    for arm, names in controls.items():
        if arm not in arms:
            continue
        own, verdicts = arms[arm], {}
        for name in names:
            if name not in arms:
                verdicts[name] = "not complete"
                continue
            final, p, auc, auc_p = _pairwise(own["label"], arms[name]["label"], summary,
                                             methods, config)
            verdicts[name] = {"final": final, "auc": auc, "prob_improvement": p,
                              "auc_prob_improvement": auc_p}
        own["vs_control"] = verdicts
        judged = [v for v in verdicts.values() if isinstance(v, dict)]
        own["ahead_of_controls"] = (None if len(judged) < len(names)
                                    else all(v["auc"] == "ahead" for v in judged))
        own["goal_met"] = (None if own["ahead_of_controls"] is None or "pays_off" not in own
                           else own["pays_off"] and own["ahead_of_controls"])


def _read_curves(path: Path, arms: dict) -> dict[str, dict]:
    """arm -> {step, mean, ci_low, ci_high} arrays from a report's curves.csv."""
    by_label: dict[str, list] = {}
    with path.open(newline="") as file:
        for row in csv.DictReader(file):
            by_label.setdefault(row["method"], []).append(row)
    found = {}
    for arm, numbers in arms.items():
        rows = by_label.get(numbers["label"], [])
        if not rows:
            raise EscError(f"{path}: has no curve of {numbers['label']}; the report is damaged")
        found[arm] = {k: np.array([float(r[k]) for r in rows])
                      for k in ("step", "mean", "ci_low", "ci_high")}
        found[arm]["label"] = numbers["label"]
    return found


def _steps(steps) -> str:
    return "never" if steps is None else steps if isinstance(steps, str) else f"{steps:,}"


def _yes_no(flag: bool | None) -> str:
    return "-" if flag is None else "yes" if flag else "no"


def _interval(low: float, high: float) -> str:
    return f"[{low:.3f}, {high:.3f}]"


def study_markdown(result: dict) -> str:
    pct = round(100 * CONFIDENCE)
    lines = [f"# study {result['study']}", "",
             f"From `{result['file']}`. Final success is the mean over seeds at the last "
             f"evaluation, IQM its interquartile mean, AUC the mean success over all "
             f"evaluations; intervals are {pct}% bootstrap intervals over seeds. *AUC / dqn's* "
             "is the arm's mean AUC over dqn's, with the percentile interval over resamples "
             "of both arms' seeds. *vs dqn* is "
             "eval's verdict rule on P(arm > dqn) and the final-success intervals (each task's "
             "report says it in full), *AUC vs dqn* the same rule on each seed's AUC; *vs "
             "random* the same against the uniform policy. *Reaches dqn's final* is the first "
             "evaluation step where the arm's mean success is at least dqn's final mean, and "
             "P(reach) the share of bootstrap resamples of both arms' seeds in which that "
             "happens by half of dqn's steps; *pays off*: AUC ahead of dqn, final success not "
             f"behind, and P(reach) >= {stats.REACH_P:g}.", ""]
    for task, entry in result["tasks"].items():
        lines += [f"## {task}", ""]
        if not entry["arms"]:
            lines += [f"No run is complete yet (missing: {', '.join(entry['missing'])}).", ""]
            continue
        lines += [f"Report: `{entry['report']}`.", "",
                  f"| arm | label | seeds | final success | {pct}% CI | IQM | {pct}% CI | AUC "
                  f"| {pct}% CI | vs dqn | AUC vs dqn | AUC / dqn's | reaches dqn's final "
                  "| P(reach) | pays off | vs random |",
                  "|---|---|---:|---:|---|---:|---|---:|---|---|---|---|---:|---:|---|---|"]
        for arm, a in entry["arms"].items():
            lines.append(
                f"| {arm} | {shown(a['label'])} | {a['seeds']} | {a['final_success']:.3f} "
                f"| {_interval(a['ci_low'], a['ci_high'])} | {a['iqm']:.3f} "
                f"| {_interval(a['iqm_ci_low'], a['iqm_ci_high'])} | {a['auc']:.3f} "
                f"| {_interval(a['auc_ci_low'], a['auc_ci_high'])} "
                f"| {a.get('vs_dqn', '-')} | {a.get('auc_vs_dqn', '-')} "
                f"| {_ratio(a.get('auc_vs_dqn_ratio'))} "
                f"| {_steps(a.get('steps_to_dqn_final', '-'))} | {_prob(a.get('p_reach'))} "
                f"| {_yes_no(a.get('pays_off'))} | {a.get('vs_random', '-')} |")
        lines += _controls_markdown(entry["arms"])
        if entry["missing"]:
            lines += ["", f"Not complete yet: {', '.join(entry['missing'])}."]
        claims = claims_markdown(entry.get("claims", {}))
        if claims:
            lines += ["", "The paper's four claims on this task:", "", *claims]
        lines.append("")
    return "\n".join(lines)


def _ratio(r: dict | None) -> str:
    if not r or r["value"] is None:
        return "-"
    return f"{r['value']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"


def _prob(p) -> str:
    return "-" if p is None else f"{p:.2f}"


def _controls_markdown(arms: dict) -> list[str]:
    """The arms judged against their controls, one row per (arm, control)."""
    rows = []
    for arm, a in arms.items():
        for name, v in a.get("vs_control", {}).items():
            final, auc = (v, v) if isinstance(v, str) else (v["final"], v["auc"])
            rows.append(f"| {arm} | {name} | {final} | {auc} | {_yes_no(a.get('pays_off'))} "
                        f"| {_yes_no(a['ahead_of_controls'])} | {_yes_no(a['goal_met'])} |")
    if not rows:
        return []
    return ["", "Against their controls (each control removes what the arm adds; *goal met*: "
            "pays off against dqn and AUC ahead of every control):", "",
            "| arm | control | final vs control | AUC vs control | pays off "
            "| ahead of controls | goal met |", "|---|---|---|---|---|---|---|", *rows]
