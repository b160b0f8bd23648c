"""esc study: a smoke study on real tiny pieces run, stopped by SIGTERM and resumed; kept runs
read back; --only; every bad input one line with nothing written; two Ray nodes with the
worker node's raylet killed mid-study; the shipped studies resolve to the committed kept
runs and report the committed numbers."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from test_signals import descendants, wait_for  # noqa: E402 (the same helpers)
from typer.testing import CliRunner

from esc_cli.base.artifacts import PARTIAL_MARK, EscError, open_artifact, partial_dir
from esc_cli.base.verify import verify_one
from esc_cli.cli import app
from esc_cli.downstream.finetune import FinetuneConfig, prepare_run
from esc_cli.methods.registry import METHODS as KNOWN_METHODS
from esc_cli.runners.studyfile import input_ids, load_study

ROOT = Path(__file__).resolve().parents[1]
ESC = [sys.executable, "-m", "esc_cli"]
SMALL_HP = ("hp = { learning_starts = 50, hidden = [16, 16], batch_size = 8, "
            "target_network_frequency = 100 }")


def smoke_study(set_path: Path, steps: int = 1500, extra: str = "") -> str:
    return f"""
name = "smoke"
set = "{set_path}"
dir = "kept"
seeds = 2
steps = {steps}
eval_every = 500
eval_episodes = 2
{SMALL_HP}

[tasks.put-near]
room_size = 6
boxes = 1
max_episode_steps = 50

[arms.dqn]
method = "dqn"

[arms.dqn-embodied]
method = "dqn-embodied"
hp = {{ v_hidden = [16, 16] }}
{extra}"""


def write_study(directory: Path, text: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "smoke.toml").write_text(text)
    return directory / "smoke.toml"


def esc(*args, cwd: Path, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run([*ESC, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "200"})
    if check:
        assert done.returncode == 0, done.stdout + done.stderr
    return done


def states(file: Path, cwd: Path) -> dict[str, str]:
    """Each run's state, from ``esc study status --json`` run in-process in ``cwd``."""
    with contextlib.chdir(cwd):
        result = CliRunner().invoke(app, ["study", "status", str(file), "--json"])
    assert result.exit_code == 0, result.output
    runs = json.loads(result.output)["runs"]
    assert all(set(r) >= {"task", "arm", "id", "state"} for r in runs)
    return {f"{r['task']}/{r['arm']}": r["state"] for r in runs}


def curves(kept: Path) -> dict[str, str]:
    return {arm.name: (arm / "curves.csv").read_text()
            for arm in sorted((kept / "runs" / "put-near").iterdir())}


@pytest.fixture(scope="module")
def reference(tiny_set, tmp_path_factory):
    """The smoke study run once, never interrupted, on this machine: its kept runs."""
    where = tmp_path_factory.mktemp("reference")
    file = write_study(where, smoke_study(tiny_set.path))
    esc("study", "run", file, "--workers", "2", "--no-tensorboard", cwd=where)
    return where / "kept"


# -- the shipped studies ---------------------------------------------------------------------
def test_paper_verdict_is_complete_for_goal_and_pickup_and_put_near_is_missing():
    runs = json.loads(esc("study", "status", "studies/paper-verdict.toml", "--json",
                          cwd=ROOT).stdout)["runs"]
    by_task: dict[str, set] = {}
    for run in runs:
        by_task.setdefault(run["task"], set()).add(run["state"])
        if run["state"] == "complete":  # the committed kept run, with the id the file gives
            manifest = json.loads((ROOT / run["path"] / "manifest.json").read_text())
            assert manifest["id"] == run["id"]
            assert run["path"] == f"results/paper-verdict/runs/{run['task']}/{run['arm']}"
    assert by_task == {"goal": {"complete"}, "pickup-grey-box": {"complete"},
                       "put-near": {"missing"}}
    # put-near's runs were never kept, but the file gives them the ids the committed
    # put-near reports were made from
    ids = {r["id"] for r in runs if r["task"] == "put-near"}
    made_from = set()
    for report in ("put-near", "put-near-ablations"):
        manifest = json.loads((ROOT / "results/paper-verdict" / report
                               / "manifest.json").read_text())
        made_from |= {ref["id"] for ref in manifest["inputs"].values()}
    assert ids == made_from


def test_budget_study_is_complete():
    runs = json.loads(esc("study", "status", "studies/budget-500k.toml", "--json",
                          cwd=ROOT).stdout)["runs"]
    assert {(r["task"], r["state"]) for r in runs} == {("goal", "complete"),
                                                       ("pickup-grey-box", "complete")}


NUMBERS = ("final_success", "ci_low", "ci_high", "iqm", "iqm_ci_low", "iqm_ci_high", "auc",
           "auc_ci_low", "auc_ci_high", "auc_iqm", "steps_to_threshold", "seeds",
           "prob_improvement", "runs")


def test_paper_verdict_report_reproduces_the_committed_numbers(tmp_path):
    out = tmp_path / "report"
    esc("study", "report", "studies/paper-verdict.toml", "--out", out, cwd=ROOT)
    study = json.loads((out / "study.json").read_text())
    for task in ("goal", "pickup-grey-box"):
        fresh = json.loads((out / task / "summary.json").read_text())
        committed = json.loads((ROOT / "results/paper-verdict" / task
                                / "summary.json").read_text())
        assert list(fresh["methods"]) == list(committed["methods"])
        for method, numbers in committed["methods"].items():
            for key in NUMBERS:
                if key in numbers:
                    assert fresh["methods"][method][key] == numbers[key], (task, method, key)
            arm = study["tasks"][task]["arms"][method]
            assert arm["final_success"] == numbers["final_success"]
            assert (arm["ci_low"], arm["ci_high"]) == (numbers["ci_low"], numbers["ci_high"])
        assert fresh["comparisons"] == committed["comparisons"]
        for claim, judged in committed["claims"].items():
            assert fresh["claims"][claim]["verdict"] == judged["verdict"]
            assert fresh["claims"][claim]["pairs"] == judged["pairs"]
        # dqn-embodied's verdict against dqn in study.json is eval's comparison
        assert (study["tasks"][task]["arms"]["dqn-embodied"]["vs_dqn"]
                == committed["comparisons"]["dqn"])
    assert study["tasks"]["put-near"]["arms"] == {}
    assert len(study["tasks"]["put-near"]["missing"]) == 7
    assert (out / "study.png").stat().st_size > 0 and "## pickup-grey-box" in (
        out / "study.md").read_text()
    # each arm's AUC over dqn's: the ratio of the two arms' AUCs, inside its interval
    arms = study["tasks"]["goal"]["arms"]
    ratio = arms["dqn-embodied"]["auc_vs_dqn_ratio"]
    assert ratio["value"] == pytest.approx(arms["dqn-embodied"]["auc"] / arms["dqn"]["auc"])
    assert ratio["ci_low"] < ratio["value"] < ratio["ci_high"]
    assert "auc_vs_dqn_ratio" not in arms["dqn"]
    assert (out / "study-auc.png").stat().st_size > 0
    # reported again with another rule, the study's earlier reports are replaced, not refused
    esc("study", "report", "studies/paper-verdict.toml", "--out", out, "--min-seeds", "20",
        cwd=ROOT)
    for task in ("goal", "pickup-grey-box"):
        again = json.loads((out / task / "summary.json").read_text())
        assert again["min_seeds"] == 20
        assert set(again["comparisons"].values()) == {"too few seeds"}


def test_the_study_ids_are_finetunes_ids(tiny_set, tiny_fb, tmp_path):
    """The ids read from the set's lineage are the ones prepare_run makes, for every method
    (dqn-fb's fb given by its arm)."""
    fb = {m: f'fb = "{tiny_fb[0].path}"\n' for m in KNOWN_METHODS if "fb" in KNOWN_METHODS[m].needs}
    arms = "\n".join(f'[arms.{m}]\nmethod = "{m}"\n{fb.get(m, "")}' for m in KNOWN_METHODS)
    file = write_study(tmp_path, f'name = "ids"\nset = "{tiny_set.path}"\nseeds = 3\n'
                       f'eval_epsilon = [0, 0.05]\nprotocol = "paper"\n'
                       f'hp = {{ hidden = [16, 16] }}\n[tasks.goal]\nroom_size = 6\n{arms}')
    study = load_study(file)
    assert len(study.cells) == len(KNOWN_METHODS)
    for cell in study.cells:
        set_path = tiny_set.path if cell.config.method != "random" else None
        *_, writer = prepare_run(cell.config, set_path, tmp_path / "x", False, {})
        assert writer.id == cell.id, cell.arm
    assert input_ids("dqn", None) == {}
    plain = FinetuneConfig(task="goal", method="dqn", seeds=3, room_size=6,
                           eval_epsilon=(0.0, 0.05),
                           hyper={"hidden": "16,16", "n_step": 1, "double": False,
                                  "loss": "mse", "max_grad_norm": 0.0, "obs_encoding": "raw",
                                  "learning_starts": 1000})
    assert prepare_run(plain, None, tmp_path / "y", False, {})[3].id == study.cells[1].id
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_an_arm_with_a_set_of_its_own_reads_it_and_keeps_its_id(tiny_set, tiny_dataset,
                                                                 tmp_path):
    """An arm's ``set`` wins over the study's for its runs alone: its id and set path are
    those finetune gives on that set, the other arms keep the study's."""
    from esc_cli.pretrain.embodied_set import BuildSetConfig, build_set

    other, _ = build_set(BuildSetConfig(k=6, max_iter=5), tiny_dataset.path,
                         tiny_set.input_artifact("sf").path, out=tmp_path / "other", quiet=True)
    file = write_study(tmp_path / "study", smoke_study(tiny_set.path, extra=(
        '[arms.none]\nmethod = "dqn-embodied"\nhp = { v_role = "none" }\n'
        f'set = "{other.path}"')))
    cells = {cell.arm: cell for cell in load_study(file).cells}
    assert cells["none"].set_path == other.path
    assert cells["dqn-embodied"].set_path == tiny_set.path
    for cell in cells.values():
        *_, writer = prepare_run(cell.config, cell.set_path, tmp_path / "x", False, {})
        assert writer.id == cell.id, cell.arm
    on_study_set = load_study(write_study(tmp_path / "plain", file.read_text().replace(
        f'set = "{other.path}"', "")))
    assert {c.arm: c.id for c in on_study_set.cells}["none"] != cells["none"].id
    assert input_ids("dqn-embodied", other)["set"] == other.id != tiny_set.id
    assert not (tmp_path / "x").exists()


# -- a smoke study: run, SIGTERM, resume ---------------------------------------------------------
def test_a_study_stopped_by_sigterm_resumes_and_keeps_its_runs(tiny_set, tmp_path, reference):
    file = write_study(tmp_path, smoke_study(tiny_set.path))
    assert states(file, tmp_path) == {"put-near/dqn": "missing",
                                      "put-near/dqn-embodied": "missing"}
    dry = esc("study", "run", file, "--dry-run", cwd=tmp_path)
    assert "estimate" in dry.stdout and "2 runs to do" in dry.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["smoke.toml"]  # nothing written

    work = tmp_path / "artifacts" / "studies" / "smoke" / "put-near"
    checkpoints = [work / f".{arm}.partial" / "checkpoint.pt" for arm in ("dqn", "dqn-embodied")]
    proc = subprocess.Popen([*ESC, "study", "run", str(file), "--workers", "2",
                             "--no-tensorboard"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: any(c.is_file() for c in checkpoints), 240, "a first checkpoint")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, out + err
    assert "interrupted (SIGTERM)" in err and "Traceback" not in err
    stopped = states(file, tmp_path)
    assert "partial" in stopped.values() and "complete" not in stopped.values()
    # a partial run says the step its checkpoint holds, and the estimate counts only the rest
    with contextlib.chdir(tmp_path):
        listed = json.loads(CliRunner().invoke(app, ["study", "status", str(file),
                                                     "--json"]).output)["runs"]
    steps = [r["step"] for r in listed if r["state"] == "partial" and r["step"] is not None]
    assert steps and all(s in (500, 1000) for s in steps), listed  # checkpointed evaluations
    shown = esc("study", "status", file, cwd=tmp_path).stdout
    assert f"partial at {steps[0]:,} of 1,500" in shown
    assert not (tmp_path / "kept" / "runs" / "put-near").exists() or not any(
        (tmp_path / "kept" / "runs" / "put-near").iterdir())

    esc("study", "run", file, "--workers", "2", "--no-tensorboard", cwd=tmp_path)
    assert set(states(file, tmp_path).values()) == {"complete"}
    kept = tmp_path / "kept"
    assert curves(kept) == curves(reference)  # resumed: the curves of a study never stopped
    for arm in ("dqn", "dqn-embodied"):
        run = open_artifact(kept / "runs" / "put-near" / arm, kind="run")
        assert run.manifest["runtime"]["weights"] is False and verify_one(run.path).ok
        assert (work / arm / "model.safetensors").is_file()  # the full run stays in artifacts/
        assert not (work / arm / "progress.json").exists()  # the partial's own file


def test_kept_runs_are_read_back_without_the_full_runs(tiny_set, tmp_path, reference):
    """A study committed with its kept runs and finished elsewhere: no artifacts/ here."""
    shutil.copytree(reference, tmp_path / "kept")
    file = write_study(tmp_path, smoke_study(tiny_set.path))
    assert set(states(file, tmp_path).values()) == {"complete"}
    again = esc("study", "run", file, cwd=tmp_path)
    assert "every run is complete" in again.stderr
    assert not (tmp_path / "artifacts").exists()
    esc("study", "report", file, cwd=tmp_path)
    study = json.loads((tmp_path / "kept" / "study.json").read_text())
    arms = study["tasks"]["put-near"]["arms"]
    assert set(arms) == {"dqn", "dqn-embodied"} and arms["dqn-embodied"]["seeds"] == 2
    assert arms["dqn-embodied"]["vs_dqn"] == "too few seeds"
    assert arms["dqn-embodied"]["auc_vs_dqn"] == "too few seeds"
    assert arms["dqn-embodied"]["pays_off"] is False and "pays_off" not in arms["dqn"]
    by_step: dict[int, list[float]] = {}  # dqn-embodied's curves.csv, by hand
    with (tmp_path / "kept" / "runs" / "put-near" / "dqn-embodied" / "curves.csv").open() as f:
        for row in csv.DictReader(f):
            by_step.setdefault(int(row["step"]), []).append(float(row["success_rate"]))
    reached = [s for s, v in sorted(by_step.items())
               if sum(v) / len(v) >= arms["dqn"]["final_success"]]
    assert arms["dqn-embodied"]["steps_to_dqn_final"] == (reached[0] if reached else None)
    assert 0.0 <= arms["dqn-embodied"]["p_reach"] <= 1.0 and "p_reach" not in arms["dqn"]
    assert "AUC vs dqn" in (tmp_path / "kept" / "study.md").read_text()
    assert "P(reach)" in (tmp_path / "kept" / "study.md").read_text()
    summary = json.loads((tmp_path / "kept" / "put-near" / "summary.json").read_text())
    assert set(summary["methods"]) == {"dqn", "dqn-embodied"}
    assert (tmp_path / "kept" / "study.png").is_file()


def test_only_runs_the_runs_named(tiny_set, tmp_path):
    extra = '\n[arms.random]\nmethod = "random"\n'
    file = write_study(tmp_path, smoke_study(tiny_set.path, steps=200, extra=extra).replace(
        "eval_every = 500", "eval_every = 100"))
    esc("study", "run", file, "--only", "put-near/random", cwd=tmp_path)
    assert states(file, tmp_path) == {"put-near/dqn": "missing",
                                      "put-near/dqn-embodied": "missing",
                                      "put-near/random": "complete"}
    only = json.loads(esc("study", "status", file, "--json", "--only", "put-near/dqn*",
                          cwd=tmp_path).stdout)["runs"]
    assert [r["arm"] for r in only] == ["dqn", "dqn-embodied"]
    bad = esc("study", "run", file, "--only", "goal/dqn", cwd=tmp_path, check=False)
    assert bad.returncode == 2 and "--only goal/dqn: no such run" in bad.stderr


def test_an_arm_in_shards_is_the_same_experiment_as_its_whole_run(tiny_set, tmp_path):
    """shards = 2: two runs of one seed each, kept under the arm's directory, reported as one
    arm with the whole run's numbers; adding shards to a complete arm keeps it complete."""
    text = smoke_study(tiny_set.path, steps=200).replace("eval_every = 500",
                                                          "eval_every = 100")
    text = text[:text.index("[arms.dqn-embodied]")]  # dqn alone: 1 whole run and 2 shards
    whole_file = write_study(tmp_path / "whole", text)
    sharded_file = write_study(tmp_path / "sharded", text.replace(
        '[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = "dqn"\nshards = 2'))
    assert states(sharded_file, sharded_file.parent) == {"put-near/dqn": "missing"}
    parts = json.loads(esc("study", "status", sharded_file, "--json",
                           cwd=sharded_file.parent).stdout)["runs"]
    assert [(r["arm"], r["part"]) for r in parts] == [("dqn", "seeds-0-0"), ("dqn", "seeds-1-1")]
    # a whole run begun before shards were added is resumed whole, not split
    with contextlib.chdir(sharded_file.parent):
        dqn = next(c for c in load_study(sharded_file).cells if c.arm == "dqn")
        marker = partial_dir(dqn.work) / PARTIAL_MARK
        marker.parent.mkdir(parents=True)
        marker.write_text(json.dumps({"id": dqn.id}))
        assert states(sharded_file, sharded_file.parent)["put-near/dqn"] == "partial"
        shutil.rmtree(marker.parent)
    one = json.loads(esc("study", "status", sharded_file, "--json", "--only",
                         "put-near/dqn/seeds-1-1", cwd=sharded_file.parent).stdout)["runs"]
    assert [(r["arm"], r["part"]) for r in one] == [("dqn", "seeds-1-1")]
    for file in (whole_file, sharded_file):
        esc("study", "run", file, "--workers", "2", "--no-tensorboard", cwd=file.parent)
    kept = sharded_file.parent / "kept" / "runs" / "put-near" / "dqn"
    assert sorted(p.name for p in kept.iterdir()) == ["seeds-0-0", "seeds-1-1"]
    assert [open_artifact(kept / p).config["seeds"] for p in ("seeds-0-0", "seeds-1-1")] == [1, 1]
    whole_curve = list(csv.DictReader((whole_file.parent / "kept" / "runs" / "put-near" / "dqn"
                                       / "curves.csv").open()))
    shard_curves = [row for part in ("seeds-0-0", "seeds-1-1")
                    for row in csv.DictReader((kept / part / "curves.csv").open())]
    assert sorted(shard_curves, key=lambda r: (int(r["step"]), int(r["seed"]))) == sorted(
        whole_curve, key=lambda r: (int(r["step"]), int(r["seed"])))
    summaries = {}
    for file in (whole_file, sharded_file):
        with contextlib.chdir(file.parent):
            result = CliRunner().invoke(app, ["study", "report", str(file), "--min-seeds", "2"])
        assert result.exit_code == 0, result.output
        arms = json.loads((file.parent / "kept" / "study.json").read_text())["tasks"][
            "put-near"]["arms"]
        summaries[file.parent.name] = {arm: {k: v for k, v in a.items() if k != "label"}
                                       for arm, a in arms.items()}
    assert summaries["sharded"] == summaries["whole"]
    # shards added to an arm whose whole run is complete: complete as it is, nothing to run
    whole_file.write_text(whole_file.read_text().replace(
        '[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = "dqn"\nshards = 2'))
    assert states(whole_file, whole_file.parent) == {"put-near/dqn": "complete"}


# -- bad input: one line, exit 2, nothing started or written -------------------------------------
BAD = {
    "unknown task": ("[tasks.put-near]", "[tasks.gaol]", "tasks.gaol", "gaol: unknown task"),
    "unknown method": ('method = "dqn"', 'method = "dqm"', "put-near/dqn: method dqm: unknown",
                       None),
    "unknown hp key": ("[arms.dqn]\nmethod = \"dqn\"", "[arms.dqn]\nmethod = \"dqn\"\n"
                       "hp = { learning_rat = 1 }", "put-near/dqn: hp learning_rat: not a "
                       "hyperparameter of dqn", None),
    "an arm without a method": ('[arms.dqn]\nmethod = "dqn"', "[arms.dqn]\nseeds = 3",
                                "arms.dqn: has no method", None),
    "an unknown key": ("eval_episodes = 2", "eval_episodes = 2\nevaluations = 3",
                       "the top level: unknown key 'evaluations'", None),
    "an unknown arm key": ('[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = "dqn"\n'
                           "stepz = 10", "arms.dqn: unknown key 'stepz'", None),
    "invalid TOML": ("seeds = 2", "seeds = = 2", "not valid TOML", "line 5"),
    "shards that do not divide the seeds": ("seeds = 2", "seeds = 2\nshards = 3",
                                            "put-near/dqn: shards = 3: must be at least 1 and "
                                            "divide its 2 seeds", None),
    "a set that does not exist": ('dir = "kept"', 'dir = "kept"', "set: ", "no such directory"),
    "a control that is not an arm": ('[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = '
                                     '"dqn"\ncontrol = "dqn-embodid"', "arms.dqn.control: "
                                     "'dqn-embodid': not another arm of this study", None),
    "an arm its own control": ('[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = "dqn"\n'
                               'control = ["dqn"]', "arms.dqn.control: 'dqn': not another arm",
                               None),
    "an arm's set that does not exist": ('[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod '
                                         '= "dqn"\nset = "no-set"', "arms.dqn.set: ",
                                         "no such directory"),
    "a control that is not a name": ('[arms.dqn]\nmethod = "dqn"', '[arms.dqn]\nmethod = '
                                     '"dqn"\ncontrol = 3', "arms.dqn.control: 3: expected an "
                                     "arm's name, or a list of them", None),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_writes_nothing(case, tiny_set, tmp_path):
    old, new, message, also = BAD[case]
    text = smoke_study(tiny_set.path)
    if case == "a set that does not exist":
        text = text.replace(str(tiny_set.path), str(tmp_path / "no-set"))
    assert old in text
    file = write_study(tmp_path, text.replace(old, new, 1))
    for command in ("run", "status", "report"):
        result = CliRunner().invoke(app, ["study", command, str(file)])
        assert result.exit_code == 2, result.output
        assert message in result.output and (also is None or also in result.output)
        assert len(result.output.strip().splitlines()) == 1 and "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["smoke.toml"]


def test_a_set_that_fails_its_check_is_refused(tiny_set, tmp_path):
    damaged = tmp_path / "set"
    shutil.copytree(tiny_set.path, damaged)
    with (damaged / "prototypes.safetensors").open("ab") as f:
        f.write(b"0")
    file = write_study(tmp_path / "study", smoke_study(damaged))
    result = CliRunner().invoke(app, ["study", "run", str(file)])
    assert result.exit_code == 2 and "set: " in result.output and "damaged" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in (tmp_path / "study").iterdir()) == ["smoke.toml"]


def test_a_kept_run_of_another_config_is_refused(tiny_set, tmp_path, reference):
    shutil.copytree(reference, tmp_path / "kept")
    file = write_study(tmp_path, smoke_study(tiny_set.path, steps=2000))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    for command in ("run", "status", "report"):
        result = CliRunner().invoke(app, ["study", command, str(file)])
        assert result.exit_code == 2, result.output
        assert "kept/runs/put-near/dqn: holds run" in result.output
        assert "differ in steps" in result.output
        assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


# -- two Ray nodes, the worker node's raylet killed mid-study -----------------------------------
def checkpointed_on(groups: Path, pids: set[int]) -> bool:
    """Whether a group whose task runs in one of ``pids`` (by its attempts file) has a
    checkpoint and is still partial."""
    from esc_cli.runners.raybackend import attempts

    for s in (0, 1):
        checkpoint = groups / f".seeds-{s}-{s}.partial" / "checkpoint.pt"
        with contextlib.suppress(OSError, ValueError, KeyError):  # a line half written
            tried = attempts(groups / f"seeds-{s}-{s}")
            if tried and tried[-1]["pid"] in pids and checkpoint.is_file():
                return True
    return False


@pytest.mark.xdist_group("ray")  # with every test that starts Ray (tests/test_ray.py)
def test_a_study_on_two_ray_nodes_survives_a_lost_node(tiny_set, tmp_path, reference):
    pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    fast_health = {"health_check_initial_delay_ms": 0, "health_check_period_ms": 500,
                   "health_check_failure_threshold": 3}
    cluster = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "include_dashboard": False, "_system_config": fast_health})
    worker = cluster.add_node(num_cpus=1)
    try:
        cluster.wait_for_nodes()
        raylet = worker.all_processes["raylet"][0].process
        file = write_study(tmp_path, smoke_study(tiny_set.path))
        groups = (tmp_path / "artifacts" / "studies" / "smoke" / "put-near" / ".dqn.partial"
                  / "groups")
        proc = subprocess.Popen(
            [*ESC, "study", "run", str(file), "--only", "put-near/dqn", "--backend", "ray",
             "--ray-address", cluster.address, "--seeds-per-task", "1", "--no-tensorboard"],
            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # the group on the worker node has checkpointed and trains on: then the node goes
            # (the head's group may be done by then; the worker node's starts later)
            wait_for(lambda: proc.poll() is not None
                     or checkpointed_on(groups, descendants(raylet.pid)),
                     240, "the worker node's group's first checkpoint")
            assert proc.poll() is None, "the study ended before the node could be killed"
            lost = [raylet.pid, *descendants(raylet.pid)]  # the node: raylet and its workers
            for pid in lost:
                os.kill(pid, signal.SIGKILL)
            out, err = proc.communicate(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, out + err
    finally:
        cluster.shutdown()
    kept = tmp_path / "kept" / "runs" / "put-near" / "dqn"
    assert (kept / "curves.csv").read_text() == (reference / "runs" / "put-near" / "dqn" /
                                                 "curves.csv").read_text()
    run = open_artifact(kept, kind="run")
    assert run.id == open_artifact(reference / "runs" / "put-near" / "dqn").id
    assert run.manifest["runtime"]["backend"] == "ray"
    assert sum(run.manifest["runtime"]["retries"].values()) >= 1, run.manifest["runtime"]
    assert run.metrics["retries"] >= 1


def test_a_count_bonus_over_the_set_gets_the_set_and_finetunes_id(tiny_set, tmp_path):
    """A dqn (or er, dqn-vae) arm with a count bonus over prototypes or random groups is run
    with the study's set and records it, as esc finetune --set does; over views it needs none."""
    bonus = {"prototype": ("dqn", "er"), "random": ("dqn-vae",), "view": ("dqn",)}
    arms = "\n".join(f'[arms.{m}-{over}]\nmethod = "{m}"\nhp = {{ bonus = 0.01, bonus_over = '
                     f'"{over}" }}\n' for over, methods in bonus.items() for m in methods)
    file = write_study(tmp_path, f'name = "ids"\nset = "{tiny_set.path}"\nseeds = 2\n'
                       f'hp = {{ hidden = [16, 16] }}\n[tasks.goal]\nroom_size = 6\n{arms}')
    study = load_study(file)
    assert len(study.cells) == 4
    for cell in study.cells:
        uses_set = not cell.arm.endswith("-view")
        assert (cell.set_path is not None) == uses_set, cell.arm
        *_, writer = prepare_run(cell.config, tiny_set.path if uses_set else None,
                                 tmp_path / cell.arm, False, {})
        assert writer.id == cell.id, cell.arm
        assert ("set" in writer.inputs) == uses_set, cell.arm


def test_a_count_bonus_over_prototypes_without_a_set_is_one_line(tmp_path):
    file = write_study(tmp_path, 'name = "noset"\nseeds = 2\n[tasks.goal]\n[arms.bonus]\n'
                       'method = "dqn"\nhp = { bonus = 0.01 }\n')
    for command in ("run", "status"):
        result = CliRunner().invoke(app, ["study", command, str(file)])
        assert result.exit_code == 2, result.output
        assert 'goal/bonus: hp bonus_over = "prototype" counts over a set' in result.output
        assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["smoke.toml"]  # write_study's name


@pytest.mark.parametrize("file", sorted((ROOT / "studies").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_study_loads_and_its_kept_runs_carry_its_ids(file, monkeypatch):
    # status refuses a kept run whose id is not the one the file gives (a kept run copied
    # between studies, as variants-screen's dqn and random rows are, must match too)
    monkeypatch.chdir(ROOT)
    from esc_cli.runners.study import status
    set_dir = tomllib.loads(file.read_text()).get("set")
    if set_dir and not (file.parent / set_dir).is_dir():  # a set that a script builds
        assert "pretrained/paper-adv/set" in set_dir  # (examples/paper_adv_pretrain.sh): the
        with pytest.raises(EscError, match="set: .*no such directory"):  # file names it
            load_study(file)
        return
    rows = status(load_study(file))
    assert rows
    for row in rows:
        if row.state == "complete" and (row.path / "manifest.json").is_file():
            assert json.loads((row.path / "manifest.json").read_text())["id"] == row.cell.id
