"""Downstream tasks (Sec. 5): MiniGrid envs with the 6 pre-training actions and a text status.

Three built-in tasks, written as MiniGrid envs in MiniGrid's own style:

- ``goal``: two rooms joined by one opening, the agent starts in the left room and must
  reach a goal square in the right one (a layout, and a goal object, never seen in
  pre-training). Reward MiniGrid's ``1 - 0.9 * t / T`` on arrival.
- ``pickup-grey-box``: pick up the grey box among a box of another colour and a yellow
  ball (boxes never appear in pre-training). Reward ``1 - 0.9 * t / T`` on pick-up.
- ``put-near``: "put the green key near the yellow ball" with ``boxes`` coloured boxes
  about. Reward 0.1 the first time the green key is picked up and 10.0 when it is dropped
  on a cell next to (the 8 cells around, as MiniGrid's PutNear) the yellow ball, which is
  success and ends the episode. Wrong pick-ups and drops end nothing.

Any registered MiniGrid / BabyAI gymnasium id works too (:class:`RegisteredTask`), with
its own reward; success there means the episode ended with a positive reward.

Every task is used through :class:`TaskEnv`: ``reset`` and ``step`` return the 7x7x3
uint8 view and the text ``"<mission> and I have nothing"`` /
``"<mission> and I have the <color> <object>"``; ``info["success"]`` says whether the
episode just ended in success. MiniGrid's ``done`` action is never offered.
"""

from __future__ import annotations

import types
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from minigrid.core.constants import COLOR_NAMES, IDX_TO_COLOR, IDX_TO_OBJECT
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Box, Goal, Key
from minigrid.minigrid_env import MiniGridEnv

from esc_cli.base.artifacts import EscError
from esc_cli.pretrain.domains import _PAD, N_ACTIONS, VIEW, CachedView, cached_view

BUILTIN_TASKS = ("goal", "pickup-grey-box", "put-near")
DEFAULT_MAX_STEPS = 100
PICKUP_REWARD = 0.1  # put-near: first pick-up of the green key
SUCCESS_REWARD = 10.0  # put-near: green key dropped next to the yellow ball

# Default sizes (grid size including the outer wall, MiniGrid's `size`). put-near's 6x6 with
# one box is the size on which a plain DQN passes 50% success within 70k-150k steps
# (DESIGN.md, "Measured difficulty"); on 8x8 with 2 boxes 150k steps are not enough.
DEFAULT_SIZE = {"goal": 8, "pickup-grey-box": 6, "put-near": 6}
DEFAULT_BOXES = 1


def status_text(carrying) -> str:
    """The carrying status appended to the mission (paper Sec. 5)."""
    if carrying is None:
        return "and I have nothing"
    return f"and I have the {carrying.color} {carrying.type}"


def status_from_view(view: np.ndarray) -> str:
    """The same status read from a view alone: MiniGrid draws the carried object in the
    agent's own cell, row 6 (bottom) of column 3 of the 7x7 view."""
    obj, color, _ = (int(v) for v in view[VIEW // 2, VIEW - 1])
    kind = IDX_TO_OBJECT[obj]
    if kind in ("empty", "unseen"):
        return "and I have nothing"
    return f"and I have the {IDX_TO_COLOR[color]} {kind}"


def text_of(mission: str, carrying) -> str:
    return f"{mission} {status_text(carrying)}"


class _TaskEnv(CachedView, MiniGridEnv):
    """What the built-in tasks share: one fixed ``MISSION``, a square room of ``size``, the
    7x7 view (cached), no see-through walls, and the 6 pre-training actions."""

    MISSION = ""

    def __init__(self, size: int, max_steps: int = DEFAULT_MAX_STEPS, fast_obs: bool = True,
                 **kwargs):
        self._init_fast_obs(fast_obs)
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: self.MISSION),
            grid_size=size, max_steps=max_steps, see_through_walls=False,
            agent_view_size=VIEW, **kwargs,
        )
        self.action_space = gym.spaces.Discrete(N_ACTIONS)


class GoalEnv(_TaskEnv):
    """Two rooms split by a vertical wall with one opening; the goal is in the right room."""

    MISSION = "get to the green goal square"

    def __init__(self, size: int = DEFAULT_SIZE["goal"], max_steps: int = DEFAULT_MAX_STEPS,
                 fast_obs: bool = True, **kwargs):
        super().__init__(size, max_steps, fast_obs, **kwargs)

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


class PickupGreyBoxEnv(_TaskEnv):
    """One room with a grey box, a box of another colour and a yellow ball."""

    MISSION = "pick up the grey box"

    def __init__(self, size: int = DEFAULT_SIZE["pickup-grey-box"],
                 max_steps: int = DEFAULT_MAX_STEPS, fast_obs: bool = True, **kwargs):
        super().__init__(size, max_steps, fast_obs, **kwargs)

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


class PutNearEnv(_TaskEnv):
    """Put the green key near the yellow ball, with ``boxes`` coloured boxes about."""

    MISSION = "put the green key near the yellow ball"

    def __init__(self, size: int = DEFAULT_SIZE["put-near"], boxes: int = DEFAULT_BOXES,
                 max_steps: int = DEFAULT_MAX_STEPS, fast_obs: bool = True, **kwargs):
        self.boxes = boxes
        super().__init__(size, max_steps, fast_obs, **kwargs)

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


@dataclass(frozen=True)
class TaskSpec:
    """What ``--task`` (plus its size options) resolves to; JSON-able for the manifest."""

    name: str
    size: int | None = None  # built-in tasks only
    boxes: int | None = None  # put-near only
    max_steps: int | None = None  # built-in tasks only

    def params(self) -> dict:
        return {"size": self.size, "boxes": self.boxes, "max_steps": self.max_steps}


def known_tasks_line() -> str:
    return (f"known tasks: {', '.join(BUILTIN_TASKS)}, or a registered MiniGrid/BabyAI id "
            "such as MiniGrid-Fetch-5x5-N2-v0")


def resolve_task(name: str, size: int | None = None, boxes: int | None = None,
                 max_steps: int | None = None) -> TaskSpec:
    """Check ``--task`` and fill in defaults; one clear EscError for anything wrong."""
    if name in BUILTIN_TASKS:
        size = DEFAULT_SIZE[name] if size is None else size
        if size < 5:
            raise EscError(f"--room-size {size}: must be at least 5 (walls included)")
        if boxes is not None and name != "put-near":
            raise EscError(f"--boxes applies to put-near only, not to {name}")
        if name == "put-near":
            boxes = DEFAULT_BOXES if boxes is None else boxes
            if not 0 <= boxes <= (size - 2) ** 2 - 3:
                raise EscError(f"--boxes {boxes}: must be 0 to {(size - 2) ** 2 - 3} "
                               f"in a {size}x{size} room")
        max_steps = DEFAULT_MAX_STEPS if max_steps is None else max_steps
        if max_steps < 1:
            raise EscError(f"--max-episode-steps {max_steps}: must be at least 1")
        return TaskSpec(name, size, boxes, max_steps)
    if size is not None or boxes is not None or max_steps is not None:
        raise EscError(f"--room-size, --boxes and --max-episode-steps apply to the built-in "
                       f"tasks only ({', '.join(BUILTIN_TASKS)}), not to {name}")
    _check_registered(name)
    return TaskSpec(name)


def _check_registered(name: str) -> None:
    import minigrid  # noqa: F401  (registers the MiniGrid and BabyAI ids)

    spec = gym.registry.get(name)
    entry = str(getattr(spec, "entry_point", "")) if spec else ""
    if spec is None or not entry.startswith("minigrid."):
        raise EscError(f"--task {name}: unknown task; {known_tasks_line()}")


def make_minigrid_env(spec: TaskSpec) -> MiniGridEnv:
    if spec.name == "goal":
        return GoalEnv(size=spec.size, max_steps=spec.max_steps)
    if spec.name == "pickup-grey-box":
        return PickupGreyBoxEnv(size=spec.size, max_steps=spec.max_steps)
    if spec.name == "put-near":
        return PutNearEnv(size=spec.size, boxes=spec.boxes, max_steps=spec.max_steps)
    return RegisteredTask(spec.name).env


class RegisteredTask:
    """A registered MiniGrid / BabyAI id with its own reward and mission string."""

    def __init__(self, env_id: str, fast_obs: bool = True):
        _check_registered(env_id)
        self.wrapped = gym.make(env_id)
        self.env = self.wrapped.unwrapped
        if self.env.agent_view_size != VIEW:
            raise EscError(f"--task {env_id}: has a {self.env.agent_view_size}x"
                           f"{self.env.agent_view_size} view; the pre-trained pieces need 7x7")
        if fast_obs:
            track_grid_changes(self.env)


def track_grid_changes(env: MiniGridEnv) -> None:
    """Give any MiniGrid env the cached fast view, made safe for grids that change anywhere.

    The cached encoding is refreshed for the cell in front of the agent (pick-up, drop,
    toggle) and for every cell written through ``grid.set`` since the last view (moving
    obstacles, objects an env places during an episode); a new grid is encoded in full.
    The tests check it byte for byte against ``MiniGridEnv.gen_obs`` on several ids.
    """
    env.fast_obs, env._cached_grid, env._dirty = True, None, set()
    if env.see_through_walls:  # every cell, padding too, counts as see-behind: all visible

        def encode_all() -> None:
            CachedView._encode_all(env)
            env._see[:] = True

        def encode_cell(i: int, j: int) -> None:
            CachedView._encode_cell(env, i, j)
            env._see[i + _PAD, j + _PAD] = True

        env._encode_all, env._encode_cell = encode_all, encode_cell
    else:
        env._encode_all = types.MethodType(CachedView._encode_all, env)
        env._encode_cell = types.MethodType(CachedView._encode_cell, env)

    def gen_obs():
        if env._cached_grid is env.grid:
            for i, j in env._dirty:
                env._encode_cell(i, j)
        else:  # a new grid (reset): watch its writes from now on
            plain_set, dirty = env.grid.set, env._dirty

            def set_and_mark(i, j, v):
                plain_set(i, j, v)
                dirty.add((i, j))

            env.grid.set = set_and_mark
        env._dirty.clear()
        return {"image": cached_view(env), "direction": env.agent_dir, "mission": env.mission}

    env.gen_obs = gen_obs


class TaskEnv:
    """One task instance: views, texts, rewards and success, over the 6 actions."""

    def __init__(self, spec: TaskSpec):
        self.spec = spec
        if spec.name in BUILTIN_TASKS:
            self.env = make_minigrid_env(spec)
            self._gym = self.env
        else:
            registered = RegisteredTask(spec.name)
            self.env, self._gym = registered.env, registered.wrapped
        self.builtin = spec.name in BUILTIN_TASKS
        self._episode: dict = {"seed": None, "rng": None, "actions": []}

    def _text(self, obs) -> str:
        return text_of(obs["mission"], self.env.carrying)

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, str]:
        rng = None if seed is not None else self.env.np_random.bit_generator.state
        self._episode = {"seed": seed, "rng": rng, "actions": []}  # see snapshot()
        obs, _ = self._gym.reset(seed=seed)
        return obs["image"], self._text(obs)

    def snapshot(self) -> dict:
        """What rebuilds this env's state exactly: how the episode began (its reset seed, or
        the generator's state before a seedless reset) and the actions since."""
        return {**self._episode, "actions": list(self._episode["actions"])}

    def restore(self, snapshot: dict) -> tuple[np.ndarray, str]:
        """Bring a fresh env to ``snapshot``'s state by replaying its episode (at most one
        episode's steps); returns the current view and text."""
        if snapshot["seed"] is None:
            self._gym.reset(seed=0)  # create the generator, then give it the saved state
            self.env.np_random.bit_generator.state = snapshot["rng"]
        view, text = self.reset(seed=snapshot["seed"])
        for action in snapshot["actions"]:
            view, text, *_ = self.step(action)
        return view, text

    def step(self, action: int) -> tuple[np.ndarray, str, float, bool, bool, dict]:
        """(view (7,7,3) uint8, text, reward, terminated, truncated, info with success)."""
        if not 0 <= action < N_ACTIONS:
            raise ValueError(f"action {action} outside the {N_ACTIONS} actions")
        obs, reward, terminated, truncated, info = self._gym.step(action)
        self._episode["actions"].append(int(action))
        if not self.builtin:  # the episode ended with a positive reward
            info = {**info, "success": bool((terminated or truncated) and reward > 0)}
        return obs["image"], self._text(obs), float(reward), terminated, truncated, info
