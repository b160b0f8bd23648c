"""esc ls on a real smoke pipeline's output: the table, --json, --kind, the lineage tree,
incomplete stages with their resume command, damaged manifests, and bad paths."""

from __future__ import annotations

import json
import shutil
import sys

import pytest
from typer.testing import CliRunner

from esc_cli.base.artifacts import COMMAND_ENV
from esc_cli.base.device import torch_threads
from esc_cli.cli import app
from esc_cli.downstream import finetune as ft
from esc_cli.methods.registry import PAPER_METHODS as METHODS

pytestmark = pytest.mark.xdist_group("smoke_pipeline")  # built once, on one worker

runner = CliRunner()
WIDE = {"COLUMNS": "250"}  # the table's cells do not fold


def ls(*args):
    return runner.invoke(app, ["ls", *map(str, args)], env=WIDE)


def rows(*args) -> list[dict]:
    result = ls(*args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_table_lists_every_artifact_with_its_words(smoke_pipeline):
    out, _ = smoke_pipeline
    result = ls(out)
    assert result.exit_code == 0, result.output
    text = result.stdout
    for column in ("kind", "id", "path", "created", "config", "metric"):
        assert column in text
    lines = {line.split("│")[3].strip(): line for line in text.splitlines() if "│" in line
             and line.count("│") > 5}  # path -> row
    assert set(lines) == {"dataset", "vae", "sf", "set", "report",
                          *(f"runs/{m}" for m in METHODS)}
    assert "3 × 700, seed 0" in lines["dataset"] and "2.1k samples" in lines["dataset"]
    assert "K=16" in lines["set"]
    assert "dqn-embodied · put-near · 2 seeds × 2k" in lines["runs/dqn-embodied"]
    assert "final success 0." in lines["runs/dqn"]
    assert "probe 0." in lines["sf"] and "elbo -" in lines["vae"]
    assert "5 methods · put-near" in lines["report"] and "dqn-embodied" in lines["report"]


def test_json_rows_and_kind(smoke_pipeline):
    out, _ = smoke_pipeline
    listed = {r["path"]: r for r in rows(out)}
    assert len(listed) == 5 + len(METHODS)
    assert all(r["status"] == "complete" and len(r["short_id"]) == 12 for r in listed.values())
    ids = {path: r["id"] for path, r in listed.items()}
    # each row's parent: its input of the longest chain
    assert listed["vae"]["parent"] == ids["dataset"]
    assert listed["sf"]["parent"] == ids["vae"]
    assert listed["set"]["parent"] == ids["sf"]
    assert listed["runs/dqn-embodied"]["parent"] == ids["set"]
    assert listed["runs/dqn-vae"]["parent"] == ids["vae"]
    assert listed["runs/er"]["parent"] == ids["dataset"]
    assert listed["runs/dqn"]["parent"] is None  # dqn takes no pre-trained input
    assert listed["report"]["parent"] == ids["runs/dqn-embodied"]
    assert listed["runs/dqn"]["config"] == "dqn · put-near · 2 seeds × 2k"
    runs = rows(out, "--kind", "run")
    assert sorted(r["path"] for r in runs) == sorted(f"runs/{m}" for m in METHODS)


def depth(line: str) -> int:
    """How deep a tree line sits: where its text starts after the guides."""
    return len(line) - len(line.lstrip("│├└─ "))


def test_tree_shows_the_lineage(smoke_pipeline):
    out, _ = smoke_pipeline
    result = ls(out, "--tree")
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()

    def line_of(path: str) -> int:
        found = [i for i, line in enumerate(lines) if f"  {path}  " in line
                 and "↳" not in line]
        assert len(found) == 1, (path, result.stdout)  # each artifact's entry appears once
        return found[0]

    chain = ["dataset", "vae", "sf", "set", "runs/dqn-embodied", "report"]
    at = [line_of(p) for p in chain]
    assert at == sorted(at)  # in this order, each one level below the one before
    assert [depth(lines[i]) for i in at] == [depth(lines[at[0]]) + 4 * k for k in range(6)]
    assert depth(lines[line_of("runs/dqn-vae")]) == depth(lines[line_of("vae")]) + 4
    assert depth(lines[line_of("runs/er")]) == depth(lines[line_of("dataset")]) + 4
    assert depth(lines[line_of("runs/dqn")]) == depth(lines[at[0]])  # a root of its own
    # the report's other inputs: a reference under each of the four other runs
    refs = [line for line in lines if "↳ report" in line]
    assert len(refs) == 4 and all("(shown under runs/dqn-embodied)" in r for r in refs)
    sub = ls(out, "--tree", "--kind", "set").stdout.splitlines()
    assert "  set  " in sub[1] and any("runs/dqn-embodied" in line for line in sub)
    assert not any("  vae  " in line for line in sub)


@pytest.fixture
def copied(smoke_pipeline, tmp_path):
    """A copy of the pipeline's output, to change (the input paths in its manifests still
    point at the original, which only the lineage walks of other stages would follow)."""
    out, _ = smoke_pipeline
    copy = tmp_path / "pipe"
    shutil.copytree(out, copy)
    return copy


def test_incomplete_stage_is_listed_with_its_resume_command(copied, monkeypatch,
                                                           finetune_interrupt):
    command = ["esc", "finetune", "--task", "put-near", "--method", "dqn-no-text",
               "--steps", "600", "--out", str(copied / "runs" / "cut")]
    monkeypatch.setenv(COMMAND_ENV, json.dumps(command))  # as the esc entry point sets it
    config = ft.FinetuneConfig(task="put-near", method="dqn-no-text", seeds=1, steps=600,
                               eval_every=200, eval_episodes=2,
                               hyper={"learning_starts": 50, "hidden": (8,), "batch_size": 8})
    finetune_interrupt.at(500)
    with torch_threads(1), pytest.raises(KeyboardInterrupt):
        ft.finetune(config, out=copied / "runs" / "cut", quiet=True)
    assert (copied / "runs" / ".cut.partial").is_dir()
    (cut,) = [r for r in rows(copied) if r["status"] == "incomplete"]
    assert cut["path"] == "runs/cut" and cut["kind"] == "run"
    assert cut["resume"] == " ".join(command) + " --resume"
    assert cut["config"] == f"incomplete (resume with {cut['resume']})"
    assert "incomplete (resume with esc finetune" in ls(copied).stdout
    # a partial directory that recorded no command: what to rerun, in words
    (copied / ".vae2.partial").mkdir()
    (copied / ".vae2.partial" / "partial.json").write_text(json.dumps({"kind": "vae"}))
    (vae2,) = [r for r in rows(copied) if r["path"] == "vae2"]
    assert vae2["resume"] == f"the same esc train-vae command --resume --out {copied / 'vae2'}"


def test_damaged_manifests_are_listed_as_damaged(copied):
    (copied / "set" / "manifest.json").write_text("{ not json")
    (copied / "vae" / "model.safetensors").unlink()
    listed = {r["path"]: r for r in rows(copied)}
    assert listed["set"]["status"] == "damaged" and "not valid JSON" in listed["set"]["metric"]
    assert listed["vae"]["status"] == "damaged"
    assert "model.safetensors is missing" in listed["vae"]["metric"]
    assert listed["sf"]["status"] == "complete"
    tree = ls(copied, "--tree")
    assert tree.exit_code == 0 and "damaged" in tree.stdout  # the tree is drawn all the same


def test_entry_point_records_the_command(monkeypatch, tmp_path):
    from esc_cli import cli

    monkeypatch.setenv(COMMAND_ENV, "")
    monkeypatch.setattr(sys, "argv", ["esc", "ls", str(tmp_path)])
    with pytest.raises(SystemExit):
        cli.main()
    import os

    assert json.loads(os.environ[COMMAND_ENV]) == ["esc", "ls", str(tmp_path)]


@pytest.mark.parametrize("args, message", [
    (["MISSING"], "no such directory"),
    (["FILE"], "is a file"),
    (["DIR", "--kind", "model"], "--kind model: unknown"),
])
def test_bad_input_is_one_line(tmp_path, args, message):
    (tmp_path / "a-file").write_text("x")
    args = [str(tmp_path / "missing") if a == "MISSING" else str(tmp_path / "a-file")
            if a == "FILE" else str(tmp_path) if a == "DIR" else a for a in args]
    result = ls(*args)
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1 and message in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_an_empty_directory_says_so(tmp_path):
    result = ls(tmp_path)
    assert result.exit_code == 0 and "no artifacts under" in result.output
    assert rows(tmp_path) == []
