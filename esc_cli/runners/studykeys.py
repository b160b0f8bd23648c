"""A study file's keys: which each level takes and of what kind, checked before any run is
resolved (:mod:`esc_cli.runners.studyfile` turns the checked file into its runs).

The run options are finetune's own: every option field of
:class:`~esc_cli.downstream.runconfig.FinetuneConfig` but the task's (a task's keys) and
``method`` (an arm's), named as its flag is (``hp`` for ``--hp``), and ``shards``."""

from __future__ import annotations

import re
from types import NoneType
from typing import get_args, get_type_hints

from esc_cli.base.options import flag_name, option_fields
from esc_cli.downstream.runconfig import FinetuneConfig
from esc_cli.methods.registry import BASELINE, METHODS

TASK_FIELDS = ("task", "room_size", "boxes", "max_episode_steps")  # a task's (task: its id)
ARM_FIELDS = ("method",)
RUNS_TEMPLATE = "runs/{task}/{arm}"
REPORTS_TEMPLATE = "{task}"
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # a name that is also a directory


def toml_kind(hint):
    """What a study file's value for a field of type ``hint`` must be: int, float, str or
    dict, or ``"epsilons"`` (a number or a list of them: ``float | tuple[float, ...]``)."""
    kinds = [k for k in get_args(hint) or (hint,) if k is not NoneType]
    return kinds[0] if len(kinds) == 1 else "epsilons"


def _fields(names) -> dict:
    hints = get_type_hints(FinetuneConfig)
    return {flag_name(f): toml_kind(hints[f.name]) for f in option_fields(FinetuneConfig)
            if f.name in names}


RUN_OPTIONS = {**_fields({f.name for f in option_fields(FinetuneConfig)}
                         - {*TASK_FIELDS, *ARM_FIELDS}), "shards": int}
TASK_OPTIONS = {"id": str, **_fields(TASK_FIELDS[1:])}
TOP_KEYS = {"name": str, "set": str, "dir": str, "runs": str, "reports": str, "tasks": dict,
            "arms": dict, **RUN_OPTIONS}
TASK_KEYS = {**TASK_OPTIONS, **RUN_OPTIONS}
ARM_KEYS = {"method": str, "tasks": list, "control": "arms", "set": str, **RUN_OPTIONS}
# finetune's messages name its command-line flags; in a study they are keys
FLAGS = re.compile(r"--(" + "|".join(flag_name(f).replace("_", "-")
                                     for f in option_fields(FinetuneConfig)) + r")\b")


def as_keys(message: str) -> str:
    """finetune's message with its flags named as the study file's keys."""
    return FLAGS.sub(lambda m: m.group(1).replace("-", "_"), message)


def check_keys(data: dict, fail) -> dict[str, tuple[str, ...]]:
    """Check the file's keys, names, tables and templates; returns each arm's controls."""
    _check_kinds(data, TOP_KEYS, "the top level", fail)
    for key in ("name", "tasks", "arms"):
        if key not in data:
            raise fail(key, "missing; a study needs a name, [tasks.NAME] and [arms.NAME]")
    name = data["name"]
    if not NAME.match(name):
        raise fail("name", f"{name!r}: letters, digits, '.', '_' and '-' only (it names "
                   "a directory)")
    tasks, arms = data["tasks"], data["arms"]
    for what, table, keys in (("tasks", tasks, TASK_KEYS), ("arms", arms, ARM_KEYS)):
        if not table:
            raise fail(what, f"empty; give at least one [{what}.NAME]")
        for key, value in table.items():
            if not NAME.match(key):
                raise fail(f"{what}.{key}", "letters, digits, '.', '_' and '-' only (it "
                           "names a directory)")
            if not isinstance(value, dict):
                raise fail(f"{what}.{key}", f"expected a table [{what}.{key}]")
            _check_kinds(value, keys, f"{what}.{key}", fail)
    for arm, table in arms.items():
        if "method" not in table:
            raise fail(f"arms.{arm}", f"has no method; give method = \"{BASELINE}\" (or "
                       f"{', '.join(m for m in METHODS if m != BASELINE)})")
        for task in table.get("tasks", []):
            if not isinstance(task, str) or task not in tasks:
                raise fail(f"arms.{arm}.tasks", f"{task!r}: not a task of this study; its "
                           f"tasks: {', '.join(tasks)}")
    _check_templates(data, fail)
    return {arm: _controls(arm, table["control"], arms, fail)
            for arm, table in arms.items() if "control" in table}


def _check_templates(data: dict, fail) -> None:
    """``runs`` names {task} and {arm} (a study of one task may lay its runs out by arm
    alone: esc pipeline's runs/<method>), ``reports`` names {task}; nothing else."""
    needed = ("arm",) if len(data["tasks"]) == 1 else ("task", "arm")
    for key, default, fields, must in (("runs", RUNS_TEMPLATE, ("task", "arm"), needed),
                                       ("reports", REPORTS_TEMPLATE, ("task",), ("task",))):
        template = data.get(key, default)
        try:
            filled = template.format(**{f: f"<{f}>" for f in fields})
        except (KeyError, IndexError, ValueError):
            raise fail(key, f"{template!r}: may name only "
                       f"{' and '.join('{' + f + '}' for f in fields)}") from None
        if not all(f"<{f}>" in filled for f in must):
            raise fail(key, f"{template!r}: must name "
                       f"{' and '.join('{' + f + '}' for f in must)}")


def _controls(arm: str, given: str | list, arms: dict, fail) -> tuple[str, ...]:
    """An arm's ``control``: one arm or a list of them, each another arm of the study."""
    names = (given,) if isinstance(given, str) else tuple(given)
    for name in names:
        if name not in arms or name == arm:
            raise fail(f"arms.{arm}.control", f"{name!r}: not another arm of this study; its "
                       f"arms: {', '.join(a for a in arms if a != arm)}")
    return names


def _check_kinds(table: dict, known: dict, where: str, fail) -> None:
    for key, value in table.items():
        if key not in known:
            raise fail(where, f"unknown key '{key}'; known keys: {', '.join(known)}")
        kind = known[key]
        if kind == "epsilons":
            values = value if isinstance(value, list) else [value]
            ok = values and all(isinstance(v, int | float) and not isinstance(v, bool)
                                for v in values)
            want = "a probability, or a list of them"
        elif kind == "arms":
            values = [value] if isinstance(value, str) else value
            ok = isinstance(values, list) and values and all(isinstance(v, str) for v in values)
            want = "an arm's name, or a list of them"
        elif kind is int:
            ok, want = isinstance(value, int) and not isinstance(value, bool), "an integer"
        elif kind is float:
            ok, want = isinstance(value, int | float) and not isinstance(value, bool), "a number"
        elif kind is list:
            ok, want = isinstance(value, list), "a list"
        else:
            ok, want = isinstance(value, kind), {str: "a string", dict: "a table"}[kind]
        if not ok:
            raise fail(f"{where}.{key}" if where != "the top level" else key,
                       f"{value!r}: expected {want}")
