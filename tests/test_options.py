"""Each option is declared once, on its config dataclass: every command built from a config
has one flag per field and no flag that is neither a field nor listed here with its reason;
a study file's run options are finetune's fields."""

from __future__ import annotations

import dataclasses

import pytest
import typer

from esc_cli.base.options import option_fields
from esc_cli.cli import app
from esc_cli.downstream.runconfig import FinetuneConfig
from esc_cli.pretrain.embodied_set import BuildSetConfig
from esc_cli.pretrain.rollout import CollectConfig
from esc_cli.pretrain.sf import SFConfig
from esc_cli.pretrain.vae import VAEConfig
from esc_cli.runners import studykeys

INPUT = "an input artifact: its id enters the config's, its path does not"
RUNTIME = "how the stage runs, not what it computes: not part of the id"
TAIL = {"--verify-inputs", "--out", "--force", "--json", "--help"}  # writes_artifact's, click's
TRAINING = {"--device": RUNTIME, "--checkpoint-every": RUNTIME, "--resume": RUNTIME,
            "--threads": RUNTIME, "--tensorboard": RUNTIME}
# each command built from a config: the config, and its flags that are no field, with why
COMMANDS = {
    "collect": (CollectConfig, {"--workers": RUNTIME, "--backend": RUNTIME,
                                "--ray-address": RUNTIME}),
    "train-vae": (VAEConfig, {"--dataset": INPUT, **TRAINING}),
    "train-sf": (SFConfig, {"--dataset": INPUT, "--vae": INPUT, **TRAINING}),
    "build-set": (BuildSetConfig, {"--dataset": INPUT, "--sf": INPUT, "--device": RUNTIME}),
    "finetune": (FinetuneConfig, {"--set": INPUT, "--threads": RUNTIME, "--resume": RUNTIME,
                                  "--backend": RUNTIME, "--ray-address": RUNTIME,
                                  "--seeds-per-task": RUNTIME, "--tensorboard": RUNTIME}),
}
# config fields that are no flag, with why
NO_FLAG = {
    (SFConfig, "head_hidden"): "the heads' width is fixed; recorded so the id names it",
    (SFConfig, "eval_per_domain"): "the metrics' sample size is fixed; recorded for the id",
    (VAEConfig, "eval_per_domain"): "the metrics' sample size is fixed; recorded for the id",
}


def command(name: str):
    group = typer.main.get_command(app)
    return group.get_command(None, name)


def flags(cmd) -> set[str]:
    return {opt for p in cmd.params for opt in p.opts}


def field_flag(f: dataclasses.Field) -> str:
    return f.metadata.get("flag") or "--" + f.name.replace("_", "-")


@pytest.mark.parametrize("name", COMMANDS)
def test_every_field_has_its_flag_and_every_flag_a_field(name):
    config, own = COMMANDS[name]
    fields = [f for f in dataclasses.fields(config) if (config, f.name) not in NO_FLAG]
    given = flags(command(name))
    missing = [f.name for f in fields if field_flag(f) not in given]
    assert not missing, f"{name}: {config.__name__} fields with no flag: {missing}"
    extra = given - {field_flag(f) for f in fields} - set(own) - TAIL
    assert not extra, f"{name}: flags that are no field of {config.__name__}: {sorted(extra)}"
    assert set(own) <= given, f"{name}: listed flags it no longer has: {set(own) - given}"


def test_the_fields_left_without_a_flag_are_plain_fields():
    for config, name in NO_FLAG:
        assert name not in {f.name for f in option_fields(config)}
        assert name in {f.name for f in dataclasses.fields(config)}


@pytest.mark.parametrize("name", COMMANDS)
def test_a_flag_takes_its_fields_default_and_help(name):
    config, _ = COMMANDS[name]
    by_flag = {opt: p for p in command(name).params for opt in p.opts}
    for f in option_fields(config):
        param = by_flag[field_flag(f)]
        assert param.help == f.metadata["help"] and param.help
        if f.metadata["cli_default"] is not dataclasses.MISSING:
            assert param.default == f.metadata["cli_default"]
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            assert param.required, f"{name} {field_flag(f)}: a field with no default"
        else:
            assert param.default == f.default, f"{name} {field_flag(f)}"


def test_the_tail_is_the_same_on_every_command_that_writes_an_artifact():
    inputs = [*COMMANDS, "diagnose", "eval"]  # all but collect take input artifacts
    tails = {}
    for name in [*inputs, "import minari"]:
        cmd = command(name.split()[0])
        cmd = cmd.get_command(None, name.split()[1]) if " " in name else cmd
        params = {p.opts[0]: (p.help, repr(p.default)) for p in cmd.params}
        tails[name] = {flag: params.get(flag) for flag in TAIL - {"--help"}}
    for name, tail in tails.items():
        has_inputs = name in inputs and name != "collect"
        assert (tail["--verify-inputs"] is not None) == has_inputs, name
        assert tail == {**tails["train-sf"], "--verify-inputs": tail["--verify-inputs"]}, name
        if has_inputs:
            assert tail == tails["train-sf"], name


def test_a_study_files_run_options_are_finetunes_fields():
    fields = {field_flag(f)[2:].replace("-", "_") for f in option_fields(FinetuneConfig)}
    own = {"task", "method", "room_size", "boxes", "max_episode_steps"}  # a task's, an arm's
    assert set(studykeys.RUN_OPTIONS) == fields - own | {"shards"}
    assert set(studykeys.TASK_OPTIONS) == {"id", "room_size", "boxes", "max_episode_steps"}
    assert studykeys.RUN_OPTIONS["eval_epsilon"] == "epsilons"
    assert studykeys.RUN_OPTIONS["hp"] is dict
    assert studykeys.as_keys("--eval-every 0: must be at least 1; --hp x") == (
        "eval_every 0: must be at least 1; hp x")
