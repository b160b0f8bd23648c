"""What the three built-in task envs share: one fixed ``MISSION``, a square room of
``room_size`` (outer wall included, MiniGrid's ``size``), the 7x7 view (cached, byte for byte
MiniGrid's), no see-through walls, and the 6 pre-training actions (MiniGrid's ``done`` is
never offered)."""

from __future__ import annotations

import inspect

import gymnasium as gym
from minigrid.core.mission import MissionSpace
from minigrid.minigrid_env import MiniGridEnv

from esc_cli.pretrain.domains import N_ACTIONS, VIEW, CachedView

DEFAULT_MAX_STEPS = 100
MIN_ROOM_SIZE = 5
# MiniGridEnv's own keyword arguments a task env passes on; the rest it fixes itself
MINIGRID_KWARGS = ("render_mode", "screen_size", "highlight", "tile_size", "agent_pov")


def max_boxes(room_size: int) -> int:
    """put-near's most boxes: the free cells left beside the key, the ball and the agent."""
    return (room_size - 2) ** 2 - 3


class TaskRoomEnv(CachedView, MiniGridEnv):
    """The base of the built-in tasks; a subclass sets ``MISSION`` and writes ``_gen_grid``."""

    MISSION = ""

    def __init__(self, room_size: int, max_steps: int = DEFAULT_MAX_STEPS,
                 fast_obs: bool = True, **kwargs):
        self._check_arguments(room_size, max_steps, kwargs)
        self._init_fast_obs(fast_obs)
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: self.MISSION),
            grid_size=room_size, max_steps=max_steps, see_through_walls=False,
            agent_view_size=VIEW, **kwargs,
        )
        self.action_space = gym.spaces.Discrete(N_ACTIONS)

    def _check_arguments(self, room_size: int, max_steps: int, kwargs: dict) -> None:
        name = type(self).__name__
        unknown = sorted(set(kwargs) - set(MINIGRID_KWARGS))
        if unknown:
            own = [p for p in inspect.signature(type(self).__init__).parameters
                   if p not in ("self", "kwargs")]
            raise TypeError(f"{name}: unknown keyword argument {', '.join(unknown)}; it takes "
                            f"{', '.join([*own, *MINIGRID_KWARGS])}")
        if room_size < MIN_ROOM_SIZE:
            raise ValueError(f"{name}: room_size={room_size} must be at least {MIN_ROOM_SIZE} "
                             "(outer wall included)")
        if max_steps < 1:
            raise ValueError(f"{name}: max_steps={max_steps} must be at least 1")
