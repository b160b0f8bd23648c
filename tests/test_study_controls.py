"""``control`` in a study file: ``esc study report`` judges an arm against the arms that
remove what it adds ("its control must not match it"), on hand-built runs whose
numbers are known."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from test_eval import make_run  # noqa: E402 (hand-built runs with a known curves.csv)

from esc_cli.analysis.report import EvalConfig, load_runs, summarize_method  # noqa: E402
from esc_cli.analysis.runlabels import shown  # noqa: E402
from esc_cli.runners.studyreport import (  # noqa: E402
    _against_controls,
    _controls_markdown,
    study_markdown,
)

FLAT = [0.1, 0.1, 0.1, 0.2]


def arms_of(tmp_path, curves: dict[str, list[list[float]]], method: str = "dqn-embodied"):
    """Each arm's runs (8 seeds), their curves as eval reads them, and a summary like eval's."""
    config = EvalConfig(min_seeds=8)
    paths = {}
    for i, (arm, per_seed) in enumerate(curves.items()):
        hp = {"hyper": {"bonus": 0.01 * i}} if i else {}  # a label of its own per arm
        paths[arm] = make_run(tmp_path, "dqn" if arm == "dqn" else method, per_seed, name=arm,
                              extra_config=hp).path
    _, methods = load_runs(list(paths.values()))
    labels = {}
    for arm, path in paths.items():
        labels[arm] = next(label for label, c in methods.items() if c.runs[0].path == path)
    summary = {"methods": {label: summarize_method(c, config) for label, c in methods.items()}}
    arms = {arm: {"label": labels[arm], "pays_off": True} for arm in curves}
    return arms, summary, methods, config


def test_an_arm_ahead_of_its_controls_meets_the_goal_and_one_matched_does_not(tmp_path):
    seeds = range(8)
    ahead = [[0.5, 0.7, 0.8, 0.8 + s / 100] for s in seeds]
    same = [[0.5, 0.7, 0.8, 0.8 + s / 100] for s in seeds]  # the control matches it
    low = [[f - 0.05 * s / 8 for f in FLAT] for s in seeds]
    arms, summary, methods, config = arms_of(tmp_path, {
        "dqn": low, "variant": ahead, "control-low": low, "control-same": same,
        "alone": ahead})
    controls = {"variant": ("control-low", "control-same"), "alone": ("control-low",),
                "dqn": ("late",)}
    _against_controls(arms, controls, summary, methods, config)
    variant = arms["variant"]
    assert variant["vs_control"]["control-low"]["auc"] == "ahead"
    assert variant["vs_control"]["control-low"]["final"] == "ahead"
    assert variant["vs_control"]["control-same"]["auc"] == "not distinguishable"
    assert variant["ahead_of_controls"] is False and variant["goal_met"] is False
    assert arms["alone"]["ahead_of_controls"] is True and arms["alone"]["goal_met"] is True
    # a control not complete yet: no verdict on the goal
    assert arms["dqn"]["vs_control"] == {"late": "not complete"}
    assert arms["dqn"]["ahead_of_controls"] is None and arms["dqn"]["goal_met"] is None
    assert "vs_control" not in arms["control-low"]  # an arm without a control is left as is
    table = "\n".join(_controls_markdown(arms))
    nd = "not distinguishable"
    assert f"| variant | control-same | {nd} | {nd} | yes | no | no |" in table
    assert "| alone | control-low | ahead | ahead | yes | yes | yes |" in table
    assert "| dqn | late | not complete | not complete | yes | - | - |" in table


def test_the_study_table_marks_an_arm_of_ours():
    """A variant is labelled as ours in every report, the study's table included."""
    numbers = {"seeds": 16, "final_success": 0.9, "ci_low": 0.8, "ci_high": 1.0, "iqm": 0.9,
               "iqm_ci_low": 0.8, "iqm_ci_high": 1.0, "auc": 0.7, "auc_ci_low": 0.6,
               "auc_ci_high": 0.8}
    mix = "dqn-embodied[q_target_mix=0.5,q_target_mix_steps=50000]"
    arms = {"dqn": {"label": "dqn", **numbers},
            "dqn-embodied": {"label": "dqn-embodied", **numbers},
            "mix-annealed": {"label": mix, **numbers}}
    result = {"study": "s", "file": "s.toml",
              "tasks": {"goal": {"report": "r", "arms": arms, "missing": []}}}
    table = study_markdown(result)
    assert f"| mix-annealed | {mix} (ours) | 16 |" in table
    assert "| dqn-embodied | dqn-embodied | 16 |" in table  # the paper's method is not ours
    assert shown("dqn[n_step=3]") == "dqn[n_step=3]"  # a protocol option is not ours either
