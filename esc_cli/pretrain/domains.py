"""The 150 reward-free pre-training domains (Sec. 4 (1)-(2)): 15 layouts x 10 placements.

A *layout* fixes the grid size, the interior walls and where the rooms connect: layout 0
has 1 room, layouts 1-4 have 2 rooms, layouts 5-14 have 4 rooms. A *placement* fixes the
objects: which connections carry a blue door (open or closed, never locked, so every room
stays reachable), blue keys, and balls of several colours with at least one yellow ball.
Never a green key and never a box: those stay unseen for the downstream tasks.

Everything is drawn from one seed. A domain is described by a plain JSON-able ``spec``
dict that :class:`DomainEnv` rebuilds exactly, so the dataset's manifest can carry it.

Domain ``d`` is layout ``d % 15`` with placement ``d // 15``: the first 15 domains already
span every layout, so ``--domains N`` with a small N still mixes 1, 2 and 4 rooms.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from gymnasium import spaces
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Door, Key
from minigrid.minigrid_env import MiniGridEnv

N_LAYOUTS = 15
N_PLACEMENTS = 10
N_DOMAINS = N_LAYOUTS * N_PLACEMENTS
N_ACTIONS = 6  # left, right, forward, pickup, drop, toggle (MiniGrid's `done` is not used)
VIEW = 7
BALL_COLORS = ("red", "yellow", "purple", "grey", "blue")
ROOMS_OF_LAYOUT = [1] + [2] * 4 + [4] * 10


def layout_of(domain: int) -> tuple[int, int]:
    """(layout, placement) of domain index ``domain``."""
    return domain % N_LAYOUTS, domain // N_LAYOUTS


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *keys]))


def make_layout(seed: int, layout: int) -> dict:
    """Grid size, full-length interior walls and one connection cell per wall segment."""
    rng = _rng(seed, 1, layout)
    rooms = ROOMS_OF_LAYOUT[layout]
    if rooms == 1:
        width, height = (int(v) for v in rng.integers(7, 13, size=2))
        return {"rooms": 1, "width": width, "height": height, "walls": [], "connections": []}
    if rooms == 2:
        width, height = (int(v) for v in rng.integers(9, 17, size=2))
        if rng.random() < 0.5:
            x = int(rng.integers(3, width - 3))
            walls = [["v", x]]
            connections = [[x, int(rng.integers(1, height - 1))]]
        else:
            y = int(rng.integers(3, height - 3))
            walls = [["h", y]]
            connections = [[int(rng.integers(1, width - 1)), y]]
        return {"rooms": 2, "width": width, "height": height, "walls": walls,
                "connections": connections}
    width, height = (int(v) for v in rng.integers(11, 20, size=2))
    x = int(rng.integers(4, width - 4))
    y = int(rng.integers(4, height - 4))
    connections = [
        [x, int(rng.integers(1, y))],  # vertical wall, upper segment
        [x, int(rng.integers(y + 1, height - 1))],  # vertical wall, lower segment
        [int(rng.integers(1, x)), y],  # horizontal wall, left segment
        [int(rng.integers(x + 1, width - 1)), y],  # horizontal wall, right segment
    ]
    return {"rooms": 4, "width": width, "height": height, "walls": [["v", x], ["h", y]],
            "connections": connections}


def _wall_cells(spec: dict) -> set[tuple[int, int]]:
    width, height = spec["width"], spec["height"]
    cells = {(i, 0) for i in range(width)} | {(i, height - 1) for i in range(width)}
    cells |= {(0, j) for j in range(height)} | {(width - 1, j) for j in range(height)}
    for axis, at in spec["walls"]:
        if axis == "v":
            cells |= {(at, j) for j in range(height)}
        else:
            cells |= {(i, at) for i in range(width)}
    return cells - {tuple(c) for c in spec["connections"]}


def free_cells_connected(spec: dict) -> bool:
    """Whether every non-wall cell not holding an object is reachable from every other.

    Doors count as passable (they are never locked); objects count as obstacles.
    """
    blocked = _wall_cells(spec) | {(o[2], o[3]) for o in spec["objects"]}
    free = {
        (i, j)
        for i in range(spec["width"])
        for j in range(spec["height"])
        if (i, j) not in blocked
    }
    start = next(iter(free))
    seen, todo = {start}, deque([start])
    while todo:
        i, j = todo.popleft()
        for nxt in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if nxt in free and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return len(seen) == len(free)


def make_domain(seed: int, domain: int) -> dict:
    """The full spec of one domain: its layout plus one object placement."""
    layout, placement = layout_of(domain)
    spec = {"domain": domain, "layout": layout, "placement": placement, **make_layout(seed, layout)}
    rng = _rng(seed, 2, layout, placement)
    doors = [[x, y, bool(rng.random() < 0.5)] for x, y in spec["connections"] if rng.random() < 0.6]
    n_keys = int(rng.integers(1, 3))
    ball_colors = ["yellow"] + [str(c) for c in rng.choice(BALL_COLORS, int(rng.integers(0, 4)))]
    kinds = [("key", "blue")] * n_keys + [("ball", c) for c in ball_colors]
    walls = _wall_cells(spec)
    near_connection = {
        (x + dx, y + dy) for x, y in spec["connections"] for dx in (-1, 0, 1) for dy in (-1, 0, 1)
    }
    candidates = [
        (i, j)
        for i in range(1, spec["width"] - 1)
        for j in range(1, spec["height"] - 1)
        if (i, j) not in walls and (i, j) not in near_connection
    ]
    while True:  # redraw until no object cuts a room off (almost always the first draw)
        picks = rng.choice(len(candidates), size=len(kinds), replace=False)
        objects = [[t, c, *candidates[k]] for (t, c), k in zip(kinds, picks, strict=True)]
        spec.update(doors=doors, objects=[[t, c, int(x), int(y)] for t, c, x, y in objects])
        if free_cells_connected(spec):
            return spec


def make_domains(seed: int, n: int = N_DOMAINS) -> list[dict]:
    return [make_domain(seed, d) for d in range(n)]


_EMPTY = (OBJECT_TO_IDX["empty"], 0, 0)
_WALL = (OBJECT_TO_IDX["wall"], COLOR_TO_IDX["grey"], 0)
_PAD = VIEW - 1  # padding around the cached grid so every view slice stays in bounds
# flat cell order of MiniGrid's view for each agent direction (it rotates left dir + 1 times)
_ROTATION = [np.rot90(np.arange(VIEW * VIEW).reshape(VIEW, VIEW), -(d + 1)).reshape(-1)
             for d in range(4)]
_VISIBLE: dict[bytes, np.ndarray] = {}  # see-behind map (49 bools) -> visibility mask (49,)
_EMPTY_CELL = np.array(_EMPTY, np.uint8)


class CachedView:
    """A cached, vectorised equivalent of MiniGrid's ``gen_obs`` for a MiniGridEnv subclass.

    The grid is encoded once per reset; each step re-encodes only the cell in front of the
    agent, the one pickup, drop and toggle can change. The tests check it byte for byte
    against ``MiniGridEnv.gen_obs``. Valid for envs whose grid changes nowhere else.
    """

    def _init_fast_obs(self, fast_obs: bool) -> None:
        self.fast_obs = fast_obs
        self._cached_grid = None

    def _encode_all(self) -> None:
        width, height = self.grid.width, self.grid.height
        self._enc = np.empty((width + 2 * _PAD, height + 2 * _PAD, 3), dtype=np.uint8)
        self._enc[:] = _WALL
        self._see = np.zeros((width + 2 * _PAD, height + 2 * _PAD), dtype=bool)
        for i in range(width):
            for j in range(height):
                self._encode_cell(i, j)
        self._cached_grid = self.grid

    def _encode_cell(self, i: int, j: int) -> None:
        cell = self.grid.get(i, j)
        self._enc[i + _PAD, j + _PAD] = _EMPTY if cell is None else cell.encode()
        self._see[i + _PAD, j + _PAD] = cell is None or cell.see_behind()

    def gen_obs(self):
        if not self.fast_obs:
            return MiniGridEnv.gen_obs(self)
        return {"image": cached_view(self), "direction": self.agent_dir, "mission": self.mission}


def cached_view(env: MiniGridEnv) -> np.ndarray:
    """The 7x7x3 view from ``env``'s cached encoding: the rotation as one index, the
    visibility mask memoised per see-behind pattern (a few hundred patterns recur)."""
    if env._cached_grid is not env.grid:
        env._encode_all()
    else:
        env._encode_cell(*env.front_pos)
    top_x, top_y, _, _ = env.get_view_exts()
    x0, y0 = top_x + _PAD, top_y + _PAD
    window = (slice(x0, x0 + VIEW), slice(y0, y0 + VIEW))
    order = _ROTATION[env.agent_dir]
    image = env._enc[window].reshape(VIEW * VIEW, 3)[order]  # (49, 3), MiniGrid's order
    see = env._see[window].reshape(VIEW * VIEW)[order]  # (49,)
    key = see.tobytes()
    visible = _VISIBLE.get(key)
    if visible is None:
        visible = _VISIBLE[key] = np.array(
            visibility(see.reshape(VIEW, VIEW).tolist()), dtype=np.uint8).reshape(-1)
    image = (image * visible[:, None]).reshape(VIEW, VIEW, 3)
    image[VIEW // 2, VIEW - 1] = env.carrying.encode() if env.carrying else _EMPTY_CELL
    return image


class DomainEnv(CachedView, MiniGridEnv):
    """One reward-free pre-training domain, rebuilt exactly from its ``spec``.

    The default 7x7x3 egocentric view (MiniGrid's, computed by :class:`CachedView`) and
    6 actions.
    """

    def __init__(self, spec: dict, max_steps: int = 100, fast_obs: bool = True, **kwargs):
        self.spec_ = spec
        self._init_fast_obs(fast_obs)
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "explore"),
            width=spec["width"],
            height=spec["height"],
            max_steps=max_steps,
            see_through_walls=False,
            agent_view_size=VIEW,
            **kwargs,
        )
        self.action_space = spaces.Discrete(N_ACTIONS)

    def _gen_grid(self, width: int, height: int) -> None:
        spec = self.spec_
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        for axis, at in spec["walls"]:
            if axis == "v":
                self.grid.vert_wall(at, 0, height)
            else:
                self.grid.horz_wall(0, at, width)
        for x, y in spec["connections"]:
            self.grid.set(x, y, None)
        for x, y, is_open in spec["doors"]:
            self.grid.set(x, y, Door("blue", is_open=is_open))
        for kind, color, x, y in spec["objects"]:
            self.grid.set(x, y, Key(color) if kind == "key" else Ball(color))
        self.place_agent()
        self.mission = "explore"

    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        return obs, 0.0, terminated, truncated, info  # reward-free


def visibility(see_behind: list[list[bool]]) -> list[list[bool]]:
    """MiniGrid's ``Grid.process_vis`` on a 7x7 see-behind map indexed [i][j]."""
    n = len(see_behind)
    mask = [[False] * n for _ in range(n)]
    mask[n // 2][n - 1] = True
    for j in range(n - 1, -1, -1):
        for i in range(n - 1):
            if mask[i][j] and see_behind[i][j]:
                mask[i + 1][j] = True
                if j > 0:
                    mask[i + 1][j - 1] = True
                    mask[i][j - 1] = True
        for i in range(n - 1, 0, -1):
            if mask[i][j] and see_behind[i][j]:
                mask[i - 1][j] = True
                if j > 0:
                    mask[i - 1][j - 1] = True
                    mask[i][j - 1] = True
    return mask
