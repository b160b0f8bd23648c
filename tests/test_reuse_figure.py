"""examples/reuse_figure.py: several study reports that share dqn's runs in one figure of AUC
relative to dqn, on hand-built reports."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "reuse_figure.py"
DQN = {"label": "dqn", "seeds": 8, "final_success": 0.6, "auc": 0.5, "auc_ci_low": 0.45,
       "auc_ci_high": 0.55}


def arm(value: float, control: str | None = None) -> dict:
    row = {"label": "x", "seeds": 8, "final_success": 0.5, "auc": 0.5 * value,
           "auc_vs_dqn_ratio": {"value": value, "ci_low": value - 0.1, "ci_high": value + 0.1}}
    if control:
        row["vs_control"] = {control: {"final": "ahead", "auc": "ahead"}}
    return row


def report(study: str, dqn: dict, **arms) -> dict:
    return {"study": study, "tasks": {"goal": {"arms": {"dqn": dqn, "random": arm(0.1), **arms}}}}


def module():
    spec = importlib.util.spec_from_file_location("reuse_figure", SCRIPT)
    loaded = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loaded)
    return loaded


def run(tmp_path: Path, *reports, args=()) -> subprocess.CompletedProcess:
    paths = []
    for i, body in enumerate(reports):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(body if isinstance(body, str) else json.dumps(body))
    return subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "out.png"), *map(str, paths),
                           *args], capture_output=True, text=True)


def test_two_reports_on_one_dqn_merge_with_their_controls_and_clashing_names_suffixed():
    a = report("screen", DQN, fb=arm(0.4, "fb-untrained"), **{"fb-untrained": arm(0.3)},
               mix=arm(1.1, "dqn"))
    b = report("adv", DQN, mix=arm(1.2, "mix-none"), **{"mix-none": arm(1.0)})
    result, controls = module().merge([a, b], keep=None)
    arms = result["tasks"]["goal"]["arms"]
    assert sorted(arms) == ["dqn", "fb", "fb-untrained", "mix (adv)", "mix (screen)", "mix-none"]
    assert controls == {"fb": ("fb-untrained",), "mix (screen)": ("dqn",),
                        "mix (adv)": ("mix-none",)}
    kept, _ = module().merge([a, b], keep={"fb"})
    assert sorted(kept["tasks"]["goal"]["arms"]) == ["dqn", "fb", "fb-untrained"]  # + control


def test_a_control_both_reports_hold_with_the_same_numbers_is_kept_once():
    a = report("verdict", DQN, mix=arm(1.1, "mix-none"), **{"mix-none": arm(1.2)})
    b = report("adv", DQN, mix=arm(1.0, "mix-none"), **{"mix-none": arm(1.2)})
    result, controls = module().merge([a, b], keep=None)
    assert sorted(result["tasks"]["goal"]["arms"]) == ["dqn", "mix (adv)", "mix (verdict)",
                                                      "mix-none"]
    assert controls == {"mix (verdict)": ("mix-none",), "mix (adv)": ("mix-none",)}


def test_the_figure_is_written(tmp_path):
    done = run(tmp_path, report("screen", DQN, fb=arm(0.4, "fb-untrained"),
                                **{"fb-untrained": arm(0.3)}))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "out.png").stat().st_size > 0


def test_reports_on_different_dqn_runs_are_refused_in_one_line(tmp_path):
    other = {**DQN, "auc": 0.51}
    done = run(tmp_path, report("screen", DQN, fb=arm(0.4)), report("verdict", other, fb=arm(0.5)))
    assert done.returncode != 0
    assert done.stderr.strip() == ("error: screen and verdict have different dqn runs on goal: "
                                   "their ratios are not on one scale")
    assert not (tmp_path / "out.png").exists()


def test_a_damaged_or_foreign_report_is_one_line(tmp_path):
    for body in ('{"study": "x", "tasks": ', json.dumps({"runs": []})):
        done = run(tmp_path, body)
        assert done.returncode != 0 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert "esc study report" in done.stderr
        assert not (tmp_path / "out.png").exists()


def test_no_arm_left_by_arms_is_one_line(tmp_path):
    done = run(tmp_path, report("screen", DQN, fb=arm(0.4)), args=("--arms", "nothing"))
    assert done.returncode != 0 and "--arms" in done.stderr
    assert not (tmp_path / "out.png").exists()
