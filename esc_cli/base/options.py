"""A stage's options, declared once: on its config dataclass, each field with its help.

    @dataclass(frozen=True)
    class VAEConfig:
        latent_dim: int = option(32, "Size d of the latent phi.")

:func:`option` is a ``dataclasses.field`` whose metadata holds what the command line needs
(the help, and where the flag differs from the field: its name, its type, its default); the
CLI builds each command's options from it (``esc_cli.clicommon.config_options``) and a study
file its run options. A field made with plain ``field`` or a bare default has no option."""

from __future__ import annotations

import dataclasses
from dataclasses import MISSING

HELP = "help"


def option(default=MISSING, help: str = "", *, flag: str | None = None,
           default_factory=MISSING, added: bool = False, cli_type=None,
           cli_default=MISSING, show_default: bool = True):
    """A config field that is also a command-line option.

    ``flag``: its name when not ``--field-name``; ``cli_type`` and ``cli_default``: what the
    command line takes when that is not the field's own (the command turns it into the
    field's value); ``added``: left out of the recorded config at its default, as
    :func:`esc_cli.base.configfields.added`."""
    metadata = {HELP: help, "flag": flag, "cli_type": cli_type, "cli_default": cli_default,
                "show_default": show_default}
    if added:
        metadata["omit_default"] = True
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata=metadata)


def option_fields(cls) -> list[dataclasses.Field]:
    """The fields of the dataclass ``cls`` that are options, in their order."""
    return [f for f in dataclasses.fields(cls) if HELP in f.metadata]


def flag_name(f: dataclasses.Field) -> str:
    """A field's flag without its dashes, as a parameter (and a study file's key) names it:
    ``hp`` for ``--hp``, ``eval_every`` for ``--eval-every``."""
    flag = f.metadata.get("flag") or f.name
    return flag.lstrip("-").replace("-", "_")
