"""The pre-training domains: layout generator properties, exact rebuild, the fast view."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from minigrid.core.world_object import Box, Key
from minigrid.minigrid_env import MiniGridEnv

from esc_cli.pretrain.domains import (
    N_DOMAINS,
    DomainEnv,
    free_cells_connected,
    layout_of,
    make_domains,
)


@pytest.fixture(scope="module")
def specs():
    return make_domains(seed=0)


def test_150_domains_from_15_layouts_and_10_placements(specs):
    assert len(specs) == N_DOMAINS == 150
    pairs = {(s["layout"], s["placement"]) for s in specs}
    assert pairs == {(layout, p) for layout in range(15) for p in range(10)}
    assert all(layout_of(s["domain"]) == (s["layout"], s["placement"]) for s in specs)


def test_room_split_is_1_4_10(specs):
    rooms_of_layout = {s["layout"]: s["rooms"] for s in specs}
    assert sorted(rooms_of_layout.values()) == [1] + [2] * 4 + [4] * 10
    # the placement varies the objects, never the layout
    for layout in range(15):
        same = [s for s in specs if s["layout"] == layout]
        assert len({json.dumps([s["width"], s["height"], s["walls"]]) for s in same}) == 1


def test_layouts_differ(specs):
    layouts = {json.dumps([s["width"], s["height"], s["walls"], s["connections"]]) for s in specs}
    assert len(layouts) == 15


def test_objects_blue_keys_blue_doors_balls_with_yellow_never_green_key_or_box(specs):
    for s in specs:
        kinds = {(kind, color) for kind, color, _, _ in s["objects"]}
        assert ("ball", "yellow") in kinds
        assert all(kind in ("key", "ball") for kind, _ in kinds)
        assert all(color == "blue" for kind, color in kinds if kind == "key")
    for d in (0, 7, 33, 149):
        env = DomainEnv(specs[d])
        env.reset(seed=1)
        cells = [env.grid.get(i, j) for i in range(env.width) for j in range(env.height)]
        assert not any(isinstance(c, Box) for c in cells)
        assert not any(isinstance(c, Key) and c.color == "green" for c in cells)
        doors = [c for c in cells if c is not None and c.type == "door"]
        assert all(c.color == "blue" and not c.is_locked for c in doors)


def test_every_room_is_reachable(specs):
    for s in specs:
        assert free_cells_connected(s), s["domain"]


def test_reachability_check_catches_a_cut_off_room(specs):
    two_rooms = next(s for s in specs if s["rooms"] == 2)
    x, y = two_rooms["connections"][0]
    blocked = {**two_rooms, "objects": [["ball", "red", x, y]]}  # a ball in the doorway
    assert not free_cells_connected(blocked)


def test_same_seed_same_domains_other_seed_other_domains(specs):
    assert make_domains(seed=0) == specs
    assert make_domains(seed=1) != specs


def test_spec_rebuilds_the_env_exactly(specs):
    spec = json.loads(json.dumps(specs[42]))  # through JSON, as the manifest stores it
    a, b = DomainEnv(spec), DomainEnv(specs[42])
    a.reset(seed=3)
    b.reset(seed=3)
    assert np.array_equal(a.grid.encode(), b.grid.encode())
    assert a.agent_pos == b.agent_pos and a.agent_dir == b.agent_dir


def test_gymnasium_check_env():
    env = DomainEnv(make_domains(seed=0, n=6)[5], max_steps=20)
    check_env(env, skip_render_check=True)
    assert env.action_space.n == 6
    assert env.observation_space["image"].shape == (7, 7, 3)


def test_fast_view_matches_minigrid_gen_obs_byte_for_byte(specs):
    rng = np.random.default_rng(0)
    for d in range(0, 150, 10):
        env = DomainEnv(specs[d], max_steps=60)
        obs, _ = env.reset(seed=d)
        for _ in range(600):
            assert np.array_equal(obs["image"], MiniGridEnv.gen_obs(env)["image"])
            obs, reward, terminated, truncated, _ = env.step(int(rng.integers(6)))
            assert reward == 0.0
            if terminated or truncated:
                obs, _ = env.reset()


def test_episode_truncates_at_max_steps(specs):
    env = DomainEnv(specs[3], max_steps=5)
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]
