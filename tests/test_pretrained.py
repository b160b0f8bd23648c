"""The pre-trained pieces shipped under pretrained/: finetune runs from them on a fresh
checkout (no dataset there), wherever the checkout lies; damage is one line naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from esc_cli import console
from esc_cli.artifacts import open_artifact, verify_one
from esc_cli.cli import app

PRETRAINED = Path(__file__).resolve().parents[1] / "pretrained"
SHIPPED = ["small", "paper"]  # the scales whose vae, sf and set are in the repository


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def finetune(set_path: Path, out: Path, method: str = "dqn-embodied"):
    return invoke("finetune", "--task", "put-near", "--method", method, "--set", set_path,
                  "--seeds", 1, "--steps", 300, "--eval-every", 300, "--eval-episodes", 1,
                  "--hp", "learning_starts=100", "--no-tensorboard", "--out", out)


@pytest.mark.parametrize("scale", SHIPPED)
def test_the_shipped_pieces_are_intact_and_small(scale):
    root = PRETRAINED / scale
    for kind in ("vae", "sf", "set"):
        assert open_artifact(root / kind, kind=kind).kind == kind
        assert verify_one(root / kind).ok, kind
    assert not (root / "dataset").exists()  # too big to ship: collect rebuilds it
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    assert size < 20 * 2**20


@pytest.mark.parametrize("scale", SHIPPED)
@pytest.mark.parametrize("method", ["dqn-embodied", "dqn-vae"])
def test_finetune_runs_from_the_shipped_set_in_a_moved_checkout(tmp_path, scale, method):
    """A fresh clone lies anywhere: the lineage (set -> sf -> vae) is found by relative path,
    and the absent dataset is a one-line note, not an error."""
    moved = tmp_path / "elsewhere" / "pretrained" / scale
    shutil.copytree(PRETRAINED / scale, moved)
    result = finetune(moved / "set", tmp_path / "run", method)
    assert result.exit_code == 0, result.output
    assert "is not here; " + method + " does not need it (er does)" in result.output
    run = open_artifact(tmp_path / "run", kind="run")
    set_art = open_artifact(moved / "set", kind="set")
    if method == "dqn-embodied":
        assert run.inputs["set"]["id"] == set_art.id


@pytest.mark.parametrize("scale", SHIPPED)
def test_er_without_the_dataset_names_it_and_how_to_rebuild(tmp_path, scale):
    result = finetune(PRETRAINED / scale / "set", tmp_path / "run", "er")
    assert result.exit_code == 2
    assert "its dataset input" in result.output and "esc collect" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("scale", SHIPPED)
@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_a_damaged_shipped_sf_is_one_line_naming_the_file(tmp_path, scale, damage):
    copy = tmp_path / scale
    shutil.copytree(PRETRAINED / scale, copy)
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
    moved = tmp_path / "pretrained" / scale
    shutil.copytree(PRETRAINED / scale, moved)
    monkeypatch.setattr(console.console, "width", 400)  # one table row a line
    result = invoke("info", moved / "set")
    assert result.exit_code == 0, result.output
    lines = {line.split("│")[1].strip(): line for line in result.output.splitlines()
             if line.count("│") >= 3}
    assert f"found at {moved / 'sf'}" in lines["input sf"]
    assert f"found at {moved / 'vae'}" in lines["input vae"]
    assert f"not found (looked at {moved / 'dataset'})" in lines["input dataset"]
