"""examples/reuse_choice.py, the reuse screen's rule, on a hand-built study report."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ND = "not distinguishable"


def arm(final, auc_verdict, auc, control=None, p_reach=0.0):
    row = {"vs_dqn": final, "auc_vs_dqn": auc_verdict, "auc": auc, "p_reach": p_reach}
    if control:
        row["vs_control"] = {control: {"final": ND, "auc": "ahead"}}
    return row


def run_rule(tmp_path, study):
    file = tmp_path / "study.json"
    file.write_text(json.dumps(study))
    return subprocess.run([sys.executable, str(ROOT / "examples/reuse_choice.py"), str(file)],
                          capture_output=True, text=True)


def test_reuses_behind_dqn_nowhere_go_to_the_verdict_with_their_controls(tmp_path):
    ref = {"auc": 0.5}
    study = {"tasks": {
        "a": {"arms": {"dqn": ref, "random": {"auc": 0.1},
                       "fb": arm(ND, "ahead", 0.6, "fb-untrained", p_reach=0.93),
                       "vc-fb": arm("behind", ND, 0.45, "fb-untrained"),
                       "fb-untrained": arm(ND, ND, 0.5),
                       "rlpd": arm(ND, ND, 0.5, "layer-norm"),
                       "layer-norm": arm("behind", "behind", 0.3),
                       "e3b-vae": arm("behind", "behind", 0.3, "e3b-random"),
                       "e3b-random": arm("behind", "behind", 0.1)}},
        "b": {"arms": {"dqn": ref,
                       "fb": arm(ND, ND, 0.55, "fb-untrained"),
                       "vc-fb": arm("ahead", "ahead", 0.9, "fb-untrained"),
                       "fb-untrained": arm(ND, "behind", 0.4),
                       "layer-norm": arm(ND, ND, 0.5)}}}}
    result = run_rule(tmp_path, study)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    # fb: behind nowhere -> taken with its control (which is itself behind on b: it goes too);
    # vc-fb: behind on a's final; rlpd: not screened on b; controls are never reuses.
    assert "to the 16-seed verdict: fb (its runs, controls included: fb, fb-untrained)\n" in out
    # e3b-vae is behind on a and not screened on b: out at once
    assert "behind dqn on a task: e3b-vae, vc-fb\n" in out
    assert "not screened on every task yet: rlpd\n" in out
    assert ("| `fb` | final not distinguishable, AUC ahead (x1.20), P(reach) 0.93; "
            "vs fb-untrained: final not distinguishable, AUC ahead |") in out
    assert "| `rlpd` |" in out and "| not screened yet |" in out
    assert "`fb-untrained` |" not in out and "`layer-norm` |" not in out


def test_nothing_taken_and_bad_reports_say_so(tmp_path):
    fb = arm("behind", ND, 0.4)
    fb["vs_control"] = {"fb-untrained": "not complete"}  # the report's word for a missing one
    study = {"tasks": {"a": {"arms": {"dqn": {"auc": 0.5}, "fb": fb}}}}
    result = run_rule(tmp_path, study)
    assert result.returncode == 0, result.stderr
    assert "to the 16-seed verdict: none\n" in result.stdout
    assert "vs fb-untrained: final not complete, AUC not complete" in result.stdout
    no_controls = run_rule(tmp_path, {"tasks": {"a": {"arms": {"dqn": {"auc": 0.5}}}}})
    assert no_controls.returncode != 0 and "no arm has a control" in no_controls.stderr
    (tmp_path / "study.json").write_text("{not json")
    damaged = subprocess.run([sys.executable, str(ROOT / "examples/reuse_choice.py"),
                              str(tmp_path / "study.json")], capture_output=True, text=True)
    assert damaged.returncode != 0
    assert damaged.stderr.count("\n") == 1 and "not a study report" in damaged.stderr
