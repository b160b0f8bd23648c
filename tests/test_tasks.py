"""The downstream tasks: exact fast views, put-near's reward rules, status strings, ids."""

from __future__ import annotations

import numpy as np
import pytest
from minigrid.core.world_object import Ball, Box, Key
from minigrid.minigrid_env import MiniGridEnv

from esc_cli.base.artifacts import EscError
from esc_cli.envs import BUILTIN_TASKS, TaskEnv, resolve_task, status_from_view, status_text
from esc_cli.envs.put_near import PutNearEnv

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE = range(6)


def assert_fast_view_exact(task: str, reset_seed: int, rng_seed: int, steps: int) -> None:
    """Random actions through ``steps`` steps: every view byte for byte MiniGrid's own."""
    env = TaskEnv(resolve_task(task))
    rng = np.random.default_rng(rng_seed)
    view, _ = env.reset(seed=reset_seed)
    for _ in range(steps):
        assert np.array_equal(view, MiniGridEnv.gen_obs(env.env)["image"])
        view, _, _, term, trunc, _ = env.step(int(rng.integers(6)))
        if term or trunc:
            view, _ = env.reset()


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_fast_view_is_minigrids_view_byte_for_byte(name):
    assert_fast_view_exact(name, reset_seed=3, rng_seed=1, steps=400)


@pytest.mark.parametrize("env_id", ["MiniGrid-Dynamic-Obstacles-5x5-v0", "MiniGrid-DoorKey-5x5-v0",
                                    "MiniGrid-Fetch-5x5-N2-v0", "BabyAI-GoToLocal-v0"])
def test_registered_ids_get_an_exact_fast_view(env_id):
    """Moving obstacles, doors, see-through-walls envs: the tracked cache stays exact."""
    assert_fast_view_exact(env_id, reset_seed=1, rng_seed=0, steps=300)


def scripted_put_near() -> PutNearEnv:
    """A 6x6 put-near with known positions: agent (1,2) facing east, key (2,2), ball (4,3)."""
    env = PutNearEnv(room_size=6, boxes=1)
    env.reset(seed=0)
    for i in range(1, 5):
        for j in range(1, 5):
            env.grid.set(i, j, None)
    env.key, env.ball = Key("green"), Ball("yellow")
    env.put_obj(env.key, 2, 2)
    env.put_obj(env.ball, 4, 3)
    env.put_obj(Box("red"), 1, 4)
    env.agent_pos, env.agent_dir = (1, 2), 0
    env._cached_grid = None  # the grid was edited by hand: re-encode the fast view
    return env


def test_put_near_rewards_and_success_on_a_scripted_sequence():
    env = scripted_put_near()
    _, reward, term, _, info = env.step(PICKUP)
    assert (reward, term, info["success"]) == (0.1, False, False)
    assert env.carrying is env.key
    _, reward, term, _, info = env.step(DROP)  # back at (2,2): not next to the ball (4,3)
    assert (reward, term, info["success"]) == (0.0, False, False)
    _, reward, _, _, _ = env.step(PICKUP)
    assert reward == 0.0  # 0.1 only the first time
    env.step(FORWARD)  # (2,2)
    env.step(FORWARD)  # (3,2), facing (4,2): next to the ball at (4,3)
    assert tuple(env.agent_pos) == (3, 2)
    obs, reward, term, _, info = env.step(DROP)
    assert (reward, term, info["success"]) == (10.0, True, True)
    assert np.array_equal(obs["image"], MiniGridEnv.gen_obs(env)["image"])


def test_put_near_wrong_object_and_far_drop_give_nothing():
    env = scripted_put_near()
    env.step(RIGHT)  # facing south: (1,3) is empty
    env.step(FORWARD)  # (1,3), facing (1,4): the red box
    _, reward, term, _, info = env.step(PICKUP)
    assert env.carrying.type == "box" and reward == 0.0 and not term
    env.step(LEFT)  # facing east: (2,3), next to the ball? no: |2-4| = 2
    _, reward, term, _, info = env.step(DROP)
    assert (reward, term, info["success"]) == (0.0, False, False)


def test_status_strings_for_each_carrying_state():
    assert status_text(None) == "and I have nothing"
    assert status_text(Key("green")) == "and I have the green key"
    assert status_text(Ball("yellow")) == "and I have the yellow ball"
    assert status_text(Box("purple")) == "and I have the purple box"
    env = TaskEnv(resolve_task("put-near"))
    view, text = env.reset(seed=0)
    assert text == "put the green key near the yellow ball and I have nothing"
    assert status_from_view(view) == "and I have nothing"
    for obj in (Key("green"), Ball("yellow"), Box("blue")):  # the view shows what is carried
        env.env.carrying = obj
        view = MiniGridEnv.gen_obs(env.env)["image"]
        assert status_from_view(view) == status_text(obj)
        assert env._text({"mission": env.env.mission}).endswith(status_text(obj))


def test_put_near_random_policy_sometimes_succeeds_and_size_is_a_parameter():
    spec = resolve_task("put-near", size=7, boxes=3)
    env = TaskEnv(spec)
    rng = np.random.default_rng(0)
    view, _ = env.reset(seed=0)
    boxes = sum(1 for cell in env.env.grid.grid if cell is not None and cell.type == "box")
    assert env.env.width == 7 and boxes == 3
    successes = 0
    for _ in range(60):
        env.reset()
        while True:
            _, _, reward, term, trunc, info = env.step(int(rng.integers(6)))
            if term or trunc:
                successes += info["success"]
                assert info["success"] == (reward == 10.0)
                break
    assert 0 < successes < 60


def test_registered_id_uses_its_mission_and_positive_reward_as_success():
    env = TaskEnv(resolve_task("MiniGrid-Fetch-5x5-N2-v0"))
    rng = np.random.default_rng(0)
    outcomes = set()
    for episode in range(40):
        view, text = env.reset(seed=episode)
        assert view.shape == (7, 7, 3) and text.endswith("and I have nothing")
        assert text.startswith(env.env.mission)
        while True:
            _, text, reward, term, trunc, info = env.step(int(rng.integers(6)))
            if term or trunc:
                assert info["success"] == (reward > 0)
                outcomes.add(info["success"])
                break
    assert outcomes == {True, False}


@pytest.mark.parametrize("bad, message", [
    (dict(name="nope"), "known tasks: goal, pickup-grey-box, put-near"),
    (dict(name="CartPole-v1"), "unknown task"),
    (dict(name="goal", boxes=2), "put-near only"),
    (dict(name="put-near", size=3), "at least 5"),
    (dict(name="put-near", size=5, boxes=20), "must be 0 to"),
    (dict(name="MiniGrid-Empty-8x8-v0", size=8), "built-in tasks only"),
])
def test_bad_task_options_are_one_clear_error(bad, message):
    with pytest.raises(EscError, match=message):
        resolve_task(**bad)


@pytest.mark.parametrize("task", ["put-near", "MiniGrid-Fetch-5x5-N2-v0"])
def test_a_snapshot_restores_an_env_exactly(task):
    """finetune's checkpoint keeps each env as (how its episode began, actions since);
    a fresh env restored from it goes on step for step, resets included."""
    spec = resolve_task(task)
    env, actions = TaskEnv(spec), np.random.default_rng(0).integers(0, 6, 300)
    view, text = env.reset(seed=3)
    for action in actions[:150]:
        view, text, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            view, text = env.reset()
    snapshot = env.snapshot()
    assert snapshot["seed"] is None and snapshot["actions"]  # mid-episode after a seedless reset
    restored = TaskEnv(spec)
    restored_view, restored_text = restored.restore(snapshot)
    np.testing.assert_array_equal(restored_view, view)
    assert restored_text == text
    for action in actions[150:]:
        a, b = env.step(int(action)), restored.step(int(action))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:5] == b[1:5]
        if a[3] or a[4]:
            np.testing.assert_array_equal(env.reset()[0], restored.reset()[0])
