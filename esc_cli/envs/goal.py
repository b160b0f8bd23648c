"""``esc/Goal-v0``: two rooms joined by one opening; the agent starts in the left room and
must reach a goal square in the right one (a layout, and a goal object, never seen in
pre-training). Reward MiniGrid's ``1 - 0.9 * t / T`` on arrival, which is success."""

from __future__ import annotations

from minigrid.core.grid import Grid
from minigrid.core.world_object import Goal

from esc_cli.envs.taskbase import DEFAULT_MAX_STEPS, TaskRoomEnv


class GoalEnv(TaskRoomEnv):
    """Two rooms split by a vertical wall with one opening; the goal is in the right room."""

    MISSION = "get to the green goal square"

    def __init__(self, room_size: int = 8, max_steps: int = DEFAULT_MAX_STEPS,
                 fast_obs: bool = True, **kwargs):
        super().__init__(room_size, max_steps, fast_obs, **kwargs)

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        wall_x = width // 2
        self.grid.vert_wall(wall_x, 0, height)
        self.grid.set(wall_x, self._rand_int(1, height - 1), None)  # the opening
        self.place_obj(Goal(), top=(wall_x + 1, 1), size=(width - wall_x - 2, height - 2))
        self.place_agent(top=(1, 1), size=(wall_x - 1, height - 2))
        self.mission = self.MISSION

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["success"] = bool(terminated and reward > 0)
        return obs, reward, terminated, truncated, info
