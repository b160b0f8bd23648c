"""The downstream tasks as gymnasium envs, one per file in MiniGrid's style (``goal``,
``pickup_grey_box``, ``put_near`` on ``taskbase``), registered with gymnasium when this
package is imported; the sizes are keyword arguments::

    import gymnasium
    import esc_cli.envs  # noqa: F401

    env = gymnasium.make("esc/PutNear-v0", room_size=6, boxes=1)

``taskspec`` is what ``--task`` resolves to (the built-in names, their sizes, or a registered
MiniGrid / BabyAI id); ``textenv`` is the wrapper esc trains through, which adds the text
status. Imports the base and pre-training.
"""

from __future__ import annotations

import gymnasium as gym

from esc_cli.envs.taskspec import (
    BUILTIN_TASKS,
    DEFAULT_SIZE,
    RegisteredTask,
    TaskSpec,
    make_minigrid_env,
    resolve_task,
    track_grid_changes,
)
from esc_cli.envs.textenv import TaskEnv, status_from_view, status_text, text_of

# the gymnasium ids (contracts) and their envs
ENV_IDS = {
    "esc/Goal-v0": "esc_cli.envs.goal:GoalEnv",
    "esc/PickupGreyBox-v0": "esc_cli.envs.pickup_grey_box:PickupGreyBoxEnv",
    "esc/PutNear-v0": "esc_cli.envs.put_near:PutNearEnv",
}


def register_envs() -> None:
    """Register the ids with gymnasium; an id already registered is left as it is, so a
    second call (or a reload of this package) neither warns nor fails."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point)


register_envs()

__all__ = ["BUILTIN_TASKS", "DEFAULT_SIZE", "ENV_IDS", "RegisteredTask", "TaskEnv", "TaskSpec",
           "make_minigrid_env", "register_envs", "resolve_task", "status_from_view",
           "status_text", "text_of", "track_grid_changes"]
