"""The pre-trained pieces shipped under pretrained/: finetune runs from them on a fresh
checkout (no dataset there), wherever the checkout lies; damage is one line naming the file."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esc_cli.base import console
from esc_cli.base.artifacts import open_artifact
from esc_cli.base.verify import verify_one
from esc_cli.cli import app

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
SHIPPED = ["small", "paper"]  # the scales whose vae, sf and set are in the repository
PIECES = ("vae", "sf", "set")  # what pretrained/<scale>/ ships (the dataset is rebuilt)


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def finetune(set_path: Path, out: Path, method: str = "dqn-embodied"):
    return invoke("finetune", "--task", "put-near", "--method", method, "--set", set_path,
                  "--seeds", 1, "--steps", 300, "--eval-every", 300, "--eval-episodes", 1,
                  "--hp", "learning_starts=100", "--no-tensorboard", "--out", out)


def shipped_files(root: Path) -> list[Path]:
    """The files under ``root`` that the repository ships: git's tracked ones in a checkout
    (a dataset rebuilt there by collect is ignored, not shipped), else all but a dataset."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--", "."], cwd=root,
                                capture_output=True, text=True)
    except FileNotFoundError:  # no git on this machine
        listed = None
    if listed is not None and listed.returncode == 0 and listed.stdout:
        return [root / name for name in listed.stdout.split("\0") if name]
    return [f for f in root.rglob("*") if f.is_file() and "dataset" not in f.parts]


def copy_shipped(scale: str, dest: Path) -> Path:
    """A fresh clone's ``pretrained/<scale>`` at ``dest``: the vae, sf and set only, so a
    dataset rebuilt in this checkout (README: er needs it) does not leak into the tests."""
    for kind in PIECES:
        shutil.copytree(PRETRAINED / scale / kind, dest / kind)
    return dest


@pytest.mark.parametrize("scale", SHIPPED)
def test_the_shipped_pieces_are_intact_and_small(scale):
    root = PRETRAINED / scale
    for kind in PIECES:
        assert open_artifact(root / kind, kind=kind).kind == kind
        assert verify_one(root / kind).ok, kind
    files = shipped_files(root)
    assert files, root
    # too big to ship: collect rebuilds it (README), and .gitignore keeps a rebuilt one out
    assert not any(f.relative_to(root).parts[0] == "dataset" for f in files)
    assert sum(f.stat().st_size for f in files) < 20 * 2**20


@pytest.mark.parametrize("scale", SHIPPED)
@pytest.mark.parametrize("method", ["dqn-embodied", "dqn-vae"])
def test_finetune_runs_from_the_shipped_set_in_a_moved_checkout(tmp_path, scale, method):
    """A fresh clone lies anywhere: the lineage (set -> sf -> vae) is found by relative path,
    and the absent dataset is a one-line note, not an error."""
    moved = copy_shipped(scale, tmp_path / "elsewhere" / "pretrained" / scale)
    result = finetune(moved / "set", tmp_path / "run", method)
    assert result.exit_code == 0, result.output
    assert "is not here; " + method + " does not need it (er does)" in result.output
    run = open_artifact(tmp_path / "run", kind="run")
    set_art = open_artifact(moved / "set", kind="set")
    if method == "dqn-embodied":
        assert run.inputs["set"]["id"] == set_art.id


def test_the_fixed_adversary_set_ships_beside_paper_and_runs_from_a_moved_checkout(tmp_path):
    """pretrained/paper-adv/ holds its own sf and set only: its vae is paper/'s, found by
    relative path from a moved checkout, as is the (absent) dataset."""
    root, own = PRETRAINED / "paper-adv", ("sf", "set")
    for kind in own:
        assert verify_one(root / kind).ok, kind
    assert sum(f.stat().st_size for f in shipped_files(root)) < 20 * 2**20
    elsewhere = tmp_path / "elsewhere" / "pretrained"
    copy_shipped("paper", elsewhere / "paper")
    for kind in own:
        shutil.copytree(root / kind, elsewhere / "paper-adv" / kind)
    result = finetune(elsewhere / "paper-adv" / "set", tmp_path / "run")
    assert result.exit_code == 0, result.output
    run = open_artifact(tmp_path / "run", kind="run")
    assert run.inputs["set"]["id"] == open_artifact(root / "set", kind="set").id


@pytest.mark.parametrize("scale", SHIPPED)
def test_er_without_the_dataset_names_it_and_how_to_rebuild(tmp_path, scale):
    clone = copy_shipped(scale, tmp_path / "pretrained" / scale)
    result = finetune(clone / "set", tmp_path / "run", "er")
    assert result.exit_code == 2
    assert "its dataset input" in result.output and "esc collect" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("scale", SHIPPED)
@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_a_damaged_shipped_sf_is_one_line_naming_the_file(tmp_path, scale, damage):
    copy = copy_shipped(scale, tmp_path / scale)
    weights = copy / "sf" / "model.safetensors"
    if damage == "missing":
        weights.unlink()
    else:
        weights.write_bytes(weights.read_bytes()[:1000])
    result = finetune(copy / "set", tmp_path / "run")
    assert result.exit_code == 2, result.output
    assert "model.safetensors" in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("scale", SHIPPED)
def test_info_shows_where_each_shipped_input_came_from(tmp_path, scale, monkeypatch):
    moved = copy_shipped(scale, tmp_path / "pretrained" / scale)
    monkeypatch.setattr(console.console, "width", 400)  # one table row a line
    result = invoke("info", moved / "set")
    assert result.exit_code == 0, result.output
    lines = {line.split("│")[1].strip(): line for line in result.output.splitlines()
             if line.count("│") >= 3}
    assert f"found at {moved / 'sf'}" in lines["input sf"]
    assert f"found at {moved / 'vae'}" in lines["input vae"]
    assert f"not found (looked at {moved / 'dataset'})" in lines["input dataset"]
