"""examples/keep_curves.py: a finished run without its weights, still one artifact that
esc verify and esc eval accept, with the same id; nothing is written for a bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from esc_cli.cli import app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
runner = CliRunner()


def keep(*args):
    return subprocess.run([sys.executable, str(EXAMPLES / "keep_curves.py"), *map(str, args)],
                          capture_output=True, text=True)


def test_a_kept_run_verifies_evaluates_and_keeps_its_id(tmp_path):
    run = tmp_path / "run"
    result = runner.invoke(app, [
        "finetune", "--task", "pickup-grey-box", "--method", "dqn", "--seeds", "2",
        "--steps", "200", "--eval-every", "100", "--eval-episodes", "2",
        "--hp", "learning_starts=50", "--hp", "hidden=8", "--out", str(run), "--json"])
    assert result.exit_code == 0, result.output
    kept = tmp_path / "kept"
    assert keep(run, kept).returncode == 0
    assert sorted(p.name for p in kept.iterdir()) == ["curves.csv", "manifest.json"]
    full, slim = (json.loads((d / "manifest.json").read_text()) for d in (run, kept))
    assert slim["id"] == full["id"] and slim["config"] == full["config"]
    assert slim["runtime"]["weights"] is False and list(slim["files"]) == ["curves.csv"]
    assert (kept / "curves.csv").read_bytes() == (run / "curves.csv").read_bytes()
    assert runner.invoke(app, ["verify", str(kept)]).exit_code == 0
    reports = [tmp_path / "from-full", tmp_path / "from-kept"]
    for source, out in zip((run, kept), reports, strict=True):
        assert runner.invoke(app, ["eval", "--runs", str(source), "--out", str(out)]
                             ).exit_code == 0
    assert ((reports[0] / "summary.json").read_text()
            == (reports[1] / "summary.json").read_text())
    shown = subprocess.run([sys.executable, str(EXAMPLES / "greedy_actions.py"), str(kept)],
                           capture_output=True, text=True)
    assert shown.returncode != 0 and "kept without its weights" in shown.stderr
    again = keep(run, kept)  # DEST exists: refused, left as it was
    assert again.returncode == 2 and "exists" in again.stderr


def test_a_damaged_run_is_refused_and_nothing_is_written(tmp_path):
    run = tmp_path / "run"
    result = runner.invoke(app, [
        "finetune", "--task", "goal", "--method", "dqn-no-text", "--seeds", "1",
        "--steps", "100", "--eval-every", "100", "--eval-episodes", "1",
        "--hp", "hidden=8", "--no-tensorboard", "--out", str(run), "--json"])
    assert result.exit_code == 0, result.output
    (run / "curves.csv").write_text("seed,step\n")
    refused = keep(run, tmp_path / "kept")
    assert refused.returncode == 2 and "damaged" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
