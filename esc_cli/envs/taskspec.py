"""What ``--task`` names: the three built-in tasks (sizes and defaults checked here, the envs
built from them) or any registered MiniGrid / BabyAI id, which keeps its own reward; success
there means the episode ended with a positive reward."""

from __future__ import annotations

import inspect
import types
from dataclasses import dataclass

import gymnasium as gym
from minigrid.minigrid_env import MiniGridEnv

from esc_cli.base.artifacts import EscError
from esc_cli.envs.goal import GoalEnv
from esc_cli.envs.pickup_grey_box import PickupGreyBoxEnv
from esc_cli.envs.put_near import PutNearEnv
from esc_cli.envs.taskbase import DEFAULT_MAX_STEPS, MIN_ROOM_SIZE, max_boxes
from esc_cli.pretrain.domains import _PAD, VIEW, CachedView, cached_view

ENV_CLASSES = {"goal": GoalEnv, "pickup-grey-box": PickupGreyBoxEnv, "put-near": PutNearEnv}
BUILTIN_TASKS = tuple(ENV_CLASSES)


def _default(cls: type, name: str) -> int:
    return inspect.signature(cls).parameters[name].default


# the envs' own defaults (grid size including the outer wall, MiniGrid's `size`)
DEFAULT_SIZE = {name: _default(cls, "room_size") for name, cls in ENV_CLASSES.items()}
DEFAULT_BOXES = _default(PutNearEnv, "boxes")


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
        if size < MIN_ROOM_SIZE:
            raise EscError(f"--room-size {size}: must be at least {MIN_ROOM_SIZE} "
                           "(walls included)")
        if boxes is not None and name != "put-near":
            raise EscError(f"--boxes applies to put-near only, not to {name}")
        if name == "put-near":
            boxes = DEFAULT_BOXES if boxes is None else boxes
            if not 0 <= boxes <= max_boxes(size):
                raise EscError(f"--boxes {boxes}: must be 0 to {max_boxes(size)} "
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
    if spec.name in ENV_CLASSES:
        boxes = {"boxes": spec.boxes} if spec.name == "put-near" else {}
        return ENV_CLASSES[spec.name](room_size=spec.size, max_steps=spec.max_steps, **boxes)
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
