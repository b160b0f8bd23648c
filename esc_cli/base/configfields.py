"""Config fields added after artifacts were kept: how a stage's dataclass records them.

A field made with :func:`added` is left out of the recorded config (and so of the id) while
it holds its default, so every artifact made before the field existed keeps its id; set to
anything else, it is recorded like any field."""

from __future__ import annotations

from dataclasses import asdict, field, fields


def added(default):
    """A dataclass field added after artifacts were kept (see the module docstring)."""
    return field(default=default, metadata={"omit_default": True})


def recorded(config) -> dict:
    """The dataclass ``config`` as a manifest records it: every field, except the fields
    made with :func:`added` that hold their default."""
    values = asdict(config)
    for f in fields(config):
        if f.metadata.get("omit_default") and values[f.name] == f.default:
            del values[f.name]
    return values
