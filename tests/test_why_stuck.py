"""examples/why_stuck.py: the task events it counts, on real pickup-grey-box envs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

import why_stuck  # noqa: E402

from esc_cli.envs import TaskEnv, resolve_task  # noqa: E402


def test_toggling_the_grey_box_destroys_it():
    """MiniGrid's Box.toggle replaces the box by its contents (nothing here)."""
    task = TaskEnv(resolve_task("pickup-grey-box"))
    for seed in range(200):
        task.reset(seed=seed)
        env = task.env
        if env.grid.get(*env.front_pos) is env.target:
            break
    else:
        raise AssertionError("no layout with the grey box in front of the agent")
    assert not why_stuck.target_gone(env)
    *_, term, trunc, info = task.step(5)  # toggle
    assert why_stuck.target_gone(env) and not term and not info["success"]


def test_random_policy_events():
    out = subprocess.run([sys.executable, str(ROOT / "examples/why_stuck.py"), "--random",
                          "--task", "pickup-grey-box", "--episodes", "40"],
                         capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert result["episodes"] == 40 and result["stuck_share"] == 0.0
    assert 0 < result["box_destroyed_share"] < 1 and 0 < result["wrong_pickup_share"] < 1
