"""The built-in tasks as gymnasium envs: `import esc_cli.envs` registers the three ids, a
`gymnasium.make` of each steps exactly as esc's own env, the sizes are keyword arguments, bad
ones are one clear error, and registering twice changes nothing."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import esc_cli.envs
from esc_cli.envs import DEFAULT_SIZE, ENV_IDS, make_minigrid_env, register_envs, resolve_task

TASK_OF = {"esc/Goal-v0": "goal", "esc/PickupGreyBox-v0": "pickup-grey-box",
           "esc/PutNear-v0": "put-near"}
# resolve_task's sizes (as --room-size, --boxes, --max-episode-steps give them) for each id
SIZES = {"esc/Goal-v0": dict(size=6, max_steps=80),
         "esc/PickupGreyBox-v0": dict(size=7, max_steps=40),
         "esc/PutNear-v0": dict(size=7, boxes=2, max_steps=50)}


def test_importing_registers_exactly_the_three_ids():
    assert sorted(k for k in gym.registry if k.startswith("esc/")) == sorted(TASK_OF)
    assert set(ENV_IDS) == set(TASK_OF)


def rollout(env, seed: int, actions) -> list:
    """Every reset's and step's output (views as bytes), resets after each episode's end
    drawing from the env's own generator."""
    obs, _ = env.reset(seed=seed)
    out = [(obs["image"].tobytes(), obs["direction"], obs["mission"])]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(int(action))
        out.append((obs["image"].tobytes(), obs["direction"], float(reward), terminated,
                    truncated, info["success"]))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs["image"].tobytes())
    return out


@pytest.mark.parametrize("env_id", sorted(TASK_OF))
@pytest.mark.parametrize("sized", [False, True])
def test_gymnasium_make_steps_exactly_as_esc_own_env(env_id, sized):
    task = SIZES[env_id] if sized else {}
    kwargs = {"room_size" if key == "size" else key: value for key, value in task.items()}
    actions = np.random.default_rng(0).integers(0, 6, 3000)
    made = rollout(gym.make(env_id, **kwargs), 5, actions)
    own = rollout(make_minigrid_env(resolve_task(TASK_OF[env_id], **task)), 5, actions)
    assert made == own
    assert any(step[2] > 0 for step in made if isinstance(step, tuple) and len(step) == 6)


def test_kwargs_set_the_room_the_boxes_and_the_episode_length():
    env = gym.make("esc/PutNear-v0", room_size=7, boxes=3, max_steps=5)
    env.reset(seed=0)
    grid = env.unwrapped.grid
    assert (grid.width, grid.height) == (7, 7)
    assert sum(1 for cell in grid.grid if cell is not None and cell.type == "box") == 3
    truncated = [env.step(0)[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]
    for env_id, name in TASK_OF.items():  # the defaults are the ones --task gives
        env = gym.make(env_id)
        env.reset(seed=0)
        assert env.unwrapped.width == DEFAULT_SIZE[name]


@pytest.mark.parametrize("env_id", sorted(TASK_OF))
def test_each_env_passes_gymnasiums_checker(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id, kwargs, error, message", [
    ("esc/PutNear-v0", dict(colour="red"), TypeError,
     "unknown keyword argument colour; it takes room_size, boxes, max_steps"),
    ("esc/Goal-v0", dict(size=8), TypeError, "unknown keyword argument size; it takes room_size"),
    ("esc/Goal-v0", dict(boxes=1), TypeError, "unknown keyword argument boxes"),
    ("esc/PickupGreyBox-v0", dict(room_size=4), ValueError, "room_size=4 must be at least 5"),
    ("esc/PutNear-v0", dict(room_size=3), ValueError, "room_size=3 must be at least 5"),
    ("esc/PutNear-v0", dict(room_size=5, boxes=7), ValueError, "boxes=7 must be 0 to 6"),
    ("esc/PutNear-v0", dict(boxes=-1), ValueError, "boxes=-1 must be 0 to"),
    ("esc/Goal-v0", dict(max_steps=0), ValueError, "max_steps=0 must be at least 1"),
])
def test_bad_kwargs_are_one_clear_error(env_id, kwargs, error, message):
    with pytest.raises(error, match=message):
        gym.make(env_id, **kwargs)


def test_registering_twice_is_harmless():
    before = {env_id: gym.registry[env_id] for env_id in TASK_OF}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_envs()
        importlib.reload(esc_cli.envs)
    assert {env_id: gym.registry[env_id] for env_id in TASK_OF} == before
    gym.make("esc/PutNear-v0", room_size=6, boxes=1).reset(seed=0)


def test_the_ids_work_outside_esc_in_a_fresh_interpreter():
    code = ("import gymnasium, esc_cli.envs\n"
            "env = gymnasium.make('esc/PutNear-v0', room_size=6, boxes=1)\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(obs['mission'], obs['image'].shape)")
    result = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "put the green key near the yellow ball (7, 7, 3)"
