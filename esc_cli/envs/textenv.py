"""The text wrapper every task is used through: :class:`TaskEnv`'s ``reset`` and ``step``
return the 7x7x3 uint8 view and the text ``"<mission> and I have nothing"`` /
``"<mission> and I have the <color> <object>"`` (paper Sec. 5); ``info["success"]`` says
whether the episode just ended in success. The envs themselves know nothing of the text."""

from __future__ import annotations

import numpy as np
from minigrid.core.constants import IDX_TO_COLOR, IDX_TO_OBJECT

from esc_cli.envs.taskspec import BUILTIN_TASKS, RegisteredTask, TaskSpec, make_minigrid_env
from esc_cli.pretrain.domains import N_ACTIONS, VIEW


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
