"""examples/baseline_choice.py, the baseline screen's rule, on a hand-built study report."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ND = "not distinguishable"


def arm(label, final, auc_verdict, auc):
    return {"label": label, "vs_dqn": final, "auc_vs_dqn": auc_verdict, "auc": auc}


def run_rule(tmp_path, study):
    file = tmp_path / "study.json"
    file.write_text(json.dumps(study))
    return subprocess.run([sys.executable, str(ROOT / "examples/baseline_choice.py"), str(file)],
                          capture_output=True, text=True)


def test_the_rule_takes_changes_helpful_somewhere_and_harmful_nowhere(tmp_path):
    ref = {"label": "dqn", "auc": 0.5}
    study = {"tasks": {
        "a": {"arms": {"dqn": ref, "random": {"auc": 0.1},
                       "tf4": arm("dqn[train_frequency=4]", ND, "ahead", 0.6),
                       "tf10": arm("dqn[train_frequency=10]", "ahead", ND, 0.55),
                       "lr": arm("dqn[learning_rate=0.001]", ND, "ahead", 0.9),
                       "flat": arm("dqn[batch_size=128]", ND, ND, 0.5)},
              "missing": ["late"]},
        "b": {"arms": {"dqn": ref,
                       "tf4": arm("dqn[train_frequency=4]", ND, ND, 0.5),
                       "tf10": arm("dqn[train_frequency=10]", ND, "ahead", 0.75),
                       "lr": arm("dqn[learning_rate=0.001]", "behind", ND, 0.45),
                       "flat": arm("dqn[batch_size=128]", ND, ND, 0.5),
                       "late": arm("dqn[hidden=128,128]", "ahead", "ahead", 0.8),
                       "combined_tf10": arm("dqn[train_frequency=10]", ND, "ahead", 0.7)},
              "missing": []}}}
    result = run_rule(tmp_path, study)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    # tf4 (mean AUC x1.10) and tf10 (x1.30) both qualify; they set one field: tf10 is taken.
    # lr is harmful on b (final behind); flat is helpful nowhere; late is not screened on a.
    assert "taken: tf10 (field dqn plus these)\n" in out
    assert "| `lr` | helpful: AUC x1.80 (final not distinguishable, AUC ahead) | harmful" in out
    assert "| `late` | not screened yet | helpful: AUC x1.60" in out
    assert "not screened on every task yet: late" in out
    assert ("best row per task (secondary, not the choice): a: lr (AUC x1.80); "
            "b: late (AUC x1.60)") in out
    assert "combination `combined_tf10`: a: not run yet; b: helpful" in out
    assert "combined_tf10" not in out.split("taken:")[0]  # a combination is not a row
    assert "confirm at 16 seeds: tf10 (the one taken change)" in out


def two_taken(combined_final):
    """tf4 (mean AUC x1.2) and t4k (x1.1) both taken; the combination's final on b given."""
    ref = {"label": "dqn", "auc": 0.5}
    rows = {"tf4": ("dqn[train_frequency=4]", (0.7, 0.5)),
            "t4k": ("dqn[target=4000]", (0.5, 0.6)),
            "lr": ("dqn[learning_rate=0.001]", (0.5, 0.4))}  # harmful on b: not taken
    tasks = {}
    for i, task in enumerate(("a", "b")):
        arms = {"dqn": ref, **{r: arm(label, ND, "ahead" if aucs[i] > 0.5 else ND, aucs[i])
                               for r, (label, aucs) in rows.items()}}
        if combined_final is not None:
            arms["combined"] = arm("dqn[train_frequency=4,target=4000]",
                                   combined_final if task == "b" else ND, ND, 0.55)
        # a combined... row with an untaken change too: printed, never the combination
        arms["combined-with-lr"] = arm("dqn[train_frequency=4,target=4000,learning_rate=0.001]",
                                       "ahead", "ahead", 0.9)
        tasks[task] = {"arms": arms, "missing": []}
    return {"tasks": tasks}


def test_the_rule_confirms_the_combination_unless_it_is_harmful(tmp_path):
    out = run_rule(tmp_path, two_taken(None)).stdout
    assert "taken: t4k, tf4" in out
    assert "confirm at 16 seeds: not yet: screen the taken changes combined" in out
    out = run_rule(tmp_path, two_taken(ND)).stdout
    assert "confirm at 16 seeds: combined (the combination, harmful on no task)" in out
    out = run_rule(tmp_path, two_taken("behind")).stdout
    assert "confirm at 16 seeds: tf4 (combined is harmful on a task;" in out
    assert "combination `combined-with-lr`: a: helpful" in out  # shown, not confirmed


def test_the_rule_refuses_a_file_that_is_not_a_report(tmp_path):
    result = run_rule(tmp_path, {"nope": 1})
    assert result.returncode != 0 and "not a study report" in result.stderr
