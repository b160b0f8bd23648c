"""``esc/PutNear-v0``: "put the green key near the yellow ball" with ``boxes`` coloured boxes
about. Reward 0.1 the first time the green key is picked up and 10.0 when it is dropped on a
cell next to (the 8 cells around, as MiniGrid's PutNear) the yellow ball, which is success
and ends the episode. Wrong pick-ups and drops end nothing (unlike MiniGrid's PutNear)."""

from __future__ import annotations

from minigrid.core.constants import COLOR_NAMES
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Box, Key

from esc_cli.envs.taskbase import DEFAULT_MAX_STEPS, TaskRoomEnv, max_boxes

PICKUP_REWARD = 0.1  # the first pick-up of the green key
SUCCESS_REWARD = 10.0  # the green key dropped next to the yellow ball


class PutNearEnv(TaskRoomEnv):
    """Put the green key near the yellow ball, with ``boxes`` coloured boxes about.

    The default 6x6 with one box is the size on which a plain DQN passes 50 % success within
    70k-150k steps (docs/finetune.md); on 8x8 with 2 boxes 150k steps are not enough.
    """

    MISSION = "put the green key near the yellow ball"

    def __init__(self, room_size: int = 6, boxes: int = 1, max_steps: int = DEFAULT_MAX_STEPS,
                 fast_obs: bool = True, **kwargs):
        self.boxes = boxes
        super().__init__(room_size, max_steps, fast_obs, **kwargs)

    def _check_arguments(self, room_size: int, max_steps: int, kwargs: dict) -> None:
        super()._check_arguments(room_size, max_steps, kwargs)
        if not 0 <= self.boxes <= max_boxes(room_size):
            raise ValueError(f"PutNearEnv: boxes={self.boxes} must be 0 to "
                             f"{max_boxes(room_size)} in a {room_size}x{room_size} room")

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.key = Key("green")
        self.ball = Ball("yellow")
        self.place_obj(self.key)
        self.place_obj(self.ball)
        for _ in range(self.boxes):
            self.place_obj(Box(self._rand_elem(COLOR_NAMES)))
        self.place_agent()
        self.key_picked = False
        self.mission = self.MISSION

    def step(self, action):
        carried_before = self.carrying
        obs, _, terminated, truncated, info = super().step(action)
        reward, success = 0.0, False
        if action == self.actions.pickup and self.carrying is self.key and not self.key_picked:
            self.key_picked = True
            reward = PICKUP_REWARD
        if action == self.actions.drop and carried_before is self.key and self.carrying is None:
            kx, ky = self.key.cur_pos
            bx, by = self.ball.cur_pos
            if abs(kx - bx) <= 1 and abs(ky - by) <= 1:
                reward, success, terminated = SUCCESS_REWARD, True, True
        info["success"] = success
        return obs, reward, terminated, truncated, info
