"""``esc/PickupGreyBox-v0``: pick up the grey box among a box of another colour and a yellow
ball (boxes never appear in pre-training). Reward ``1 - 0.9 * t / T`` on the pick-up, which
is success and ends the episode."""

from __future__ import annotations

from minigrid.core.constants import COLOR_NAMES
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Box

from esc_cli.envs.taskbase import DEFAULT_MAX_STEPS, TaskRoomEnv


class PickupGreyBoxEnv(TaskRoomEnv):
    """One room with a grey box, a box of another colour and a yellow ball."""

    MISSION = "pick up the grey box"

    def __init__(self, room_size: int = 6, max_steps: int = DEFAULT_MAX_STEPS,
                 fast_obs: bool = True, **kwargs):
        super().__init__(room_size, max_steps, fast_obs, **kwargs)

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.target = Box("grey")
        self.place_obj(self.target)
        other = self._rand_elem([c for c in COLOR_NAMES if c != "grey"])
        self.place_obj(Box(other))
        self.place_obj(Ball("yellow"))
        self.place_agent()
        self.mission = self.MISSION

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        success = action == self.actions.pickup and self.carrying is self.target
        if success:
            reward, terminated = self._reward(), True
        info["success"] = bool(success)
        return obs, reward, terminated, truncated, info
