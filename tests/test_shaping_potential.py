"""examples/shaping_potential.py on a real (tiny) ``dqn-embodied --hp v_role=shaping`` run:
Phi, max Q, Q + Phi and the observed return-to-go over the visited views, per seed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from esc_cli.cli import app

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "shaping_potential.py"


def test_shaping_potential_reports_phi_q_and_returns_per_seed(tiny_set, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, [
        "finetune", "--task", "put-near", "--room-size", "6", "--boxes", "1",
        "--method", "dqn-embodied", "--set", str(tiny_set.path), "--seeds", "2",
        "--steps", "300", "--eval-every", "300", "--eval-episodes", "2",
        "--hp", "v_role=shaping", "--hp", "learning_starts=50", "--hp", "hidden=16",
        "--hp", "v_hidden=16", "--hp", "target_network_frequency=100",
        "--no-tensorboard", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    shown = subprocess.run([sys.executable, str(SCRIPT), str(out), "--set", str(tiny_set.path),
                            "--episodes", "2"], capture_output=True, text=True, check=True)
    report = json.loads(shown.stdout)
    assert report["v_role"] == "shaping" and report["episodes_per_seed"] == 2
    assert report["prototypes_total"] == 12  # the tiny set's k
    assert [s["seed"] for s in report["per_seed"]] == [0, 1]
    for seed in report["per_seed"]:
        assert seed["views"] > 0 and 0.0 <= seed["success"] <= 1.0
        for key in ("phi", "max_q", "q_plus_phi", "return_to_go"):
            assert seed[key]["min"] <= seed[key]["mean"] <= seed[key]["max"]
        # Phi is action-independent: the mean of Q + Phi is the sum of the means
        assert abs(seed["q_plus_phi"]["mean"]
                   - seed["phi"]["mean"] - seed["max_q"]["mean"]) < 0.01
        assert seed["return_to_go"]["min"] >= 0.0  # put-near's rewards are 0, 0.1 and 10
        assert abs(seed["error_phi"]["bias"]
                   - (seed["phi"]["mean"] - seed["return_to_go"]["mean"])) < 0.01
        assert 0.0 <= seed["argmax_v_differs"] <= 1.0
        assert 1 <= seed["prototypes_taken"] <= seed["prototypes_all_pairs"] <= 12


def test_shaping_potential_measures_a_dqn_runs_q_with_phi_zero(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, [
        "finetune", "--task", "put-near", "--room-size", "6", "--boxes", "1",
        "--method", "dqn", "--seeds", "2", "--steps", "300", "--eval-every", "300",
        "--eval-episodes", "2", "--hp", "learning_starts=50", "--hp", "hidden=16",
        "--hp", "target_network_frequency=100", "--no-tensorboard", "--out", str(out),
        "--json"])
    assert result.exit_code == 0, result.output
    shown = subprocess.run([sys.executable, str(SCRIPT), str(out), "--episodes", "2"],
                           capture_output=True, text=True, check=True)
    report = json.loads(shown.stdout)
    assert report["method"] == "dqn" and report["prototypes_total"] is None
    for seed in report["per_seed"]:
        assert seed["phi"] == {"mean": 0.0, "min": 0.0, "max": 0.0}
        assert seed["q_plus_phi"] == seed["max_q"]  # Phi = 0: Q's own bias
        assert abs(seed["error_q_plus_phi"]["bias"]
                   - (seed["max_q"]["mean"] - seed["return_to_go"]["mean"])) < 0.01
        assert seed["argmax_v_differs"] is None and seed["prototypes_taken"] is None
