"""esc pipeline --scale smoke end to end: every stage, real pieces, then a rerun that reuses."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from esc_cli.artifacts import open_artifact
from esc_cli.cli import app
from esc_cli.finetune import METHODS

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
