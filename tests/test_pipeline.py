"""esc pipeline --scale smoke end to end: every stage, real pieces, then a rerun that reuses;
each scale's downstream part is its study file, with the settings (and so the run ids) the
pipeline had before it was a study; bad input is one line with nothing written."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from esc_cli.base.artifacts import open_artifact
from esc_cli.cli import app
from esc_cli.downstream.protocol import DEFAULT_PROTOCOL, get_protocol
from esc_cli.methods.registry import PAPER_METHODS as METHODS
from esc_cli.runners import pipeline
from esc_cli.runners.studyfile import load_study

pytestmark = pytest.mark.xdist_group("smoke_pipeline")  # built once, on one worker

runner = CliRunner()
STAGES = ("dataset", "vae", "sf", "set", "report")


def test_smoke_pipeline_end_to_end_and_rerun_reuses(smoke_pipeline):
    out, result = smoke_pipeline
    assert result.exit_code == 0, result.output
    kinds = {name: open_artifact(out / name).kind for name in STAGES}
    assert kinds == {"dataset": "dataset", "vae": "vae", "sf": "sf", "set": "set",
                     "report": "report"}
    for method in METHODS:
        run = open_artifact(out / "runs" / method, kind="run")
        assert run.config["method"] == method and run.config["task"]
    report = open_artifact(out / "report")
    summary = json.loads((report.path / "summary.json").read_text())
    assert set(summary["methods"]) == set(METHODS)
    assert (report.path / "curves.png").stat().st_size > 0
    assert "| dqn-embodied |" in result.output  # the table at the end
    # lineage: the set was built on this pipeline's sf, which was trained on its vae
    set_ = open_artifact(out / "set")
    assert set_.input_artifact("sf").input_artifact("vae").id == open_artifact(out / "vae").id

    again = runner.invoke(app, ["pipeline", "--scale", "smoke", "--out", str(out)])
    assert again.exit_code == 0, again.output
    assert again.output.count("reused:") == len(STAGES) + len(METHODS)  # a line per stage
    assert open_artifact(out / "report").id == report.id


def test_unknown_scale_is_one_line(tmp_path):
    result = runner.invoke(app, ["pipeline", "--scale", "huge", "--out", str(tmp_path / "p")])
    assert result.exit_code == 2
    assert "--scale huge" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "p").exists()


# each scale's downstream settings before they moved into studies/pipeline-<scale>.toml
# (seeds, steps, eval_every, eval_episodes, task options, the hp every method shares)
DOWNSTREAM = {
    "smoke": (2, 2_000, 1_000, 5, {"room_size": 6, "boxes": 1, "max_episode_steps": 50},
              {"hidden": [64, 64]}),
    "small": (4, 80_000, 10_000, 20, {"room_size": 6, "boxes": 1, "max_episode_steps": 100},
              {"train_frequency": 4}),
    "paper": (100, 300_000, 10_000, 50, {"room_size": 6, "boxes": 1, "max_episode_steps": 100},
              {}),
}


@pytest.mark.parametrize("scale", list(pipeline.SCALES))
def test_each_scale_names_a_study_of_the_five_methods_with_its_settings(scale, tmp_path):
    file = pipeline.SCALES[scale].study_file
    assert file.parent == pipeline.STUDIES and file.name == f"pipeline-{scale}.toml"
    study = load_study(file)  # on the shipped set it names: status works without a pipeline
    assert study.tasks == ("put-near",) and study.arms == METHODS
    seeds, steps, every, episodes, options, hyper = DOWNSTREAM[scale]
    for cell in study.cells:
        c = cell.config
        assert (c.task, c.method, c.seeds, c.steps, c.eval_every, c.eval_episodes) == (
            "put-near", cell.arm, seeds, steps, every, episodes)
        assert (c.room_size, c.boxes, c.max_episode_steps) == tuple(options.values())
        given = {k: ",".join(map(str, v)) if isinstance(v, list) else str(v)
                 for k, v in hyper.items()}  # as --hp gives them
        # under finetune's default protocol's values, as esc finetune without --protocol
        assert c.hyper == {**get_protocol(DEFAULT_PROTOCOL).hyper, **given}
    moved = load_study(file, dir=tmp_path / "out")  # the pipeline's directory in place of dir
    assert [c.kept for c in moved.cells] == [tmp_path / "out" / "runs" / m for m in METHODS]


def test_the_pipeline_runs_are_its_studys_runs(smoke_pipeline):
    out, _ = smoke_pipeline
    study = load_study(pipeline.SCALES["smoke"].study_file, set_path=out / "set", dir=out)
    for cell in study.cells:
        assert cell.kept == out / "runs" / cell.arm
        assert open_artifact(cell.kept, kind="run").id == cell.id


def test_task_swaps_the_studys_task_with_the_options_that_apply():
    file = pipeline.SCALES["small"].study_file
    assert pipeline.study_tasks(file, None) is None
    assert pipeline.study_tasks(file, "put-near") is None
    assert pipeline.study_tasks(file, "goal") == {"goal": {"room_size": 6,
                                                           "max_episode_steps": 100}}
    assert pipeline.study_tasks(file, "MiniGrid-Empty-5x5-v0") == {"MiniGrid-Empty-5x5-v0": {}}


@pytest.mark.parametrize("studies, args, message", [
    ("shipped", ["--task", "gaol"], "--task gaol: unknown task"),
    ("bad", [], "put-near/dqn-embodied: hp learning_rat: not a hyperparameter"),
    ("missing", [], "pipeline-smoke.toml: no such study file"),
])
def test_bad_task_or_study_is_one_line_before_pretraining(studies, args, message, tmp_path,
                                                          monkeypatch):
    if studies != "shipped":  # the scale's study file broken, or not there
        text = pipeline.SCALES["smoke"].study_file.read_text()
        monkeypatch.setattr(pipeline, "STUDIES", tmp_path / "studies")
        (tmp_path / "studies").mkdir()
        if studies == "bad":
            (tmp_path / "studies" / "pipeline-smoke.toml").write_text(
                text.replace("hp = { hidden = [64, 64] }",
                             "hp = { hidden = [64, 64], learning_rat = 1 }"))
    result = runner.invoke(app, ["pipeline", "--scale", "smoke", *args,
                                 "--out", str(tmp_path / "p")])
    assert result.exit_code == 2, result.output
    assert message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert not (tmp_path / "p").exists()
