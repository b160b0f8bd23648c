"""esc eval: the bootstrap on known data, the report's numbers and files, bad inputs."""

from __future__ import annotations

import csv
import json
import math
from collections import Counter

import numpy as np
import pytest
from typer.testing import CliRunner

from esc_cli import report as stage
from esc_cli.artifacts import ArtifactWriter, open_artifact
from esc_cli.cli import app

runner = CliRunner()
STEPS = [10_000, 20_000, 30_000, 40_000]


def make_run(root, method, curves, task="put-near", first_seed=0, steps=STEPS, name=None,
             extra_config=None):
    """A run artifact with a synthetic curves.csv: curves[i] is seed first_seed+i's curve."""
    config = {"method": method, "task": task, "text_dim": 384, "seed": first_seed,
              "seeds": len(curves), **(extra_config or {})}
    writer = ArtifactWriter("run", config, out=root / (name or f"{method}-{first_seed}"))
    partial = writer.begin()
    with (partial / "curves.csv").open("w", newline="") as file:
        out = csv.writer(file)
        out.writerow(["seed", "step", "success_rate", "mean_return"])
        for i, curve in enumerate(curves):
            for step, success in zip(steps, curve, strict=True):
                out.writerow([first_seed + i, step, success, 10.0 * success])
    return writer.commit()


@pytest.fixture
def runs(tmp_path):
    """Five methods whose numbers are known exactly (success rates are multiples of 1/4)."""
    root = tmp_path / "runs"
    return {
        # every seed the same: mean (.25 .5 .75 .75), a single-point interval at every step
        "dqn-embodied": make_run(root, "dqn-embodied", [[0.25, 0.5, 0.75, 0.75]] * 4),
        # mean (0 .25 .5 .75), final seeds .5 and 1: the interval spans .75
        "er": make_run(root, "er", [[0, 0, 0.25, 0.5], [0, 0.5, 0.75, 1.0]] * 2),
        # clearly worse everywhere
        "dqn": make_run(root, "dqn", [[0, 0, 0.25, 0.25]] * 3),
        # clearly better everywhere
        "dqn-vae": make_run(root, "dqn-vae", [[1.0, 1.0, 1.0, 1.0]] * 2),
        # a single seed: no interval to compare
        "dqn-no-text": make_run(root, "dqn-no-text", [[0, 0, 0, 0]]),
    }


def invoke_eval(*args):
    return runner.invoke(app, ["eval", *map(str, args)])


# -- the bootstrap on known data ---------------------------------------------------------
def test_equal_seeds_give_a_single_point_interval_at_the_mean():
    success = np.tile([0.0, 0.25, 0.5, 1.0], (7, 1))  # (7 seeds, 4 evals)
    boot = stage.bootstrap_seed_means(success, 2000, np.random.default_rng(0))
    low, high = stage.percentile_interval(boot)
    assert boot.shape == (2000, 4)
    np.testing.assert_array_equal(low, success[0])
    np.testing.assert_array_equal(high, success[0])


def test_bootstrap_resamples_seeds_with_replacement():
    """Seeds (0, 0, 1): the mean of a resample of 3 is Binomial(3, 1/3) / 3 exactly."""
    success = np.array([[0.0], [0.0], [1.0]])
    boot = stage.bootstrap_seed_means(success, 20_000, np.random.default_rng(1))[:, 0]
    freq = Counter(np.round(boot * 3).astype(int).tolist())
    exact = {k: math.comb(3, k) * (1 / 3) ** k * (2 / 3) ** (3 - k) for k in range(4)}
    for k, p in exact.items():
        assert abs(freq[k] / 20_000 - p) < 0.015, (k, freq[k], p)
    low, high = stage.percentile_interval(boot)
    # P(mean = 1) = 1/27 > 2.5%, P(mean = 0) = 8/27: the 95% interval is [0, 1]
    assert (low, high) == (0.0, 1.0)


def test_bootstrap_interval_matches_the_normal_approximation():
    """200 seeds, half 0 and half 1: 0.5 +- 1.96 * sqrt(0.25 / 200) = [0.431, 0.569]."""
    success = np.repeat([[0.0], [1.0]], 100, axis=0)
    boot = stage.bootstrap_seed_means(success, 2000, np.random.default_rng(2))
    low, high = stage.percentile_interval(boot)
    half = 1.96 * math.sqrt(0.25 / 200)
    assert abs(low[0] - (0.5 - half)) < 0.012 and abs(high[0] - (0.5 + half)) < 0.012


def test_summary_numbers_and_comparison_rule():
    curves = stage.MethodCurves(
        "dqn-embodied", [], np.arange(4), np.array(STEPS),
        np.array([[0.0, 0.5, 0.5, 1.0], [0.0, 0.5, 1.0, 1.0], [0.0, 0.0, 0.5, 1.0],
                  [0.0, 0.5, 0.5, 0.5]]),
    )
    config = stage.EvalConfig(threshold=0.5)
    s = stage.summarize_method(curves, config)
    assert s["final_success"] == 0.875 and s["auc"] == pytest.approx((0 + 1.5 + 2.5 + 3.5) / 16)
    assert s["steps_to_threshold"] == 30_000  # mean (0, .375, .625, .875): first >= .5
    assert s["ci_low"] <= s["final_success"] <= s["ci_high"] and s["ci_high"] == 1.0
    assert s["auc_ci_low"] < s["auc"] < s["auc_ci_high"]
    assert stage.summarize_method(curves, config) == s  # same seed, same numbers
    curves.success = np.random.default_rng(0).uniform(size=(10, 4))  # no ties: seed matters
    by_seed = [stage.summarize_method(curves, stage.EvalConfig(seed=k)) for k in (0, 0, 1)]
    assert by_seed[0] == by_seed[1] and by_seed[0]["ci_low"] != by_seed[2]["ci_low"]
    ours = {"seeds": 4, "ci_low": 0.5, "ci_high": 0.7}
    assert stage.compare(ours, {"seeds": 4, "ci_low": 0.1, "ci_high": 0.49}) == "ahead"
    assert stage.compare(ours, {"seeds": 4, "ci_low": 0.71, "ci_high": 0.9}) == "behind"
    assert stage.compare(ours, {"seeds": 4, "ci_low": 0.1, "ci_high": 0.5}) == (
        "not distinguishable")  # touching intervals overlap
    assert stage.compare(ours, {"seeds": 1, "ci_low": 0.1, "ci_high": 0.1}) == "too few seeds"


# -- the report --------------------------------------------------------------------------
def test_report_files_hold_the_known_numbers(tmp_path, runs):
    out = tmp_path / "report"
    result = invoke_eval("--runs", *(r.path for r in runs.values()), "--out", out)
    assert result.exit_code == 0, result.output
    report = open_artifact(out, kind="report")
    assert sorted(report.inputs) == sorted(f"run:{m}" for m in runs)
    assert {ref["id"] for ref in report.inputs.values()} == {r.id for r in runs.values()}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "put-near" and summary["threshold"] == 0.5
    methods = summary["methods"]
    assert list(methods) == ["dqn-embodied", "dqn", "er", "dqn-vae", "dqn-no-text"]
    ours = methods["dqn-embodied"]
    assert (ours["final_success"], ours["ci_low"], ours["ci_high"]) == (0.75, 0.75, 0.75)
    assert ours["auc"] == 0.5625 and ours["steps_to_threshold"] == 20_000 and ours["seeds"] == 4
    er = methods["er"]
    assert er["final_success"] == 0.75 and er["auc"] == 0.375
    assert er["ci_low"] == 0.5 and er["ci_high"] == 1.0 and er["steps_to_threshold"] == 30_000
    assert methods["dqn"]["steps_to_threshold"] is None
    assert methods["dqn-vae"]["steps_to_threshold"] == 10_000
    assert summary["comparisons"] == {"dqn": "ahead", "er": "not distinguishable",
                                      "dqn-vae": "behind", "dqn-no-text": "too few seeds"}

    md = (out / "summary.md").read_text()
    assert md == stage.summary_markdown(summary)
    assert "| dqn-embodied | 4 | 0.750 | [0.750, 0.750] | 0.562 |" in md
    assert "dqn-embodied is ahead of dqn:" in md
    assert "dqn-embodied is not distinguishable from er:" in md
    assert "dqn-embodied is behind dqn-vae:" in md
    assert "dqn-embodied and dqn-no-text cannot be compared" in md

    with (out / "curves.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert list(rows[0]) == list(stage.CURVE_COLUMNS) and len(rows) == 5 * len(STEPS)
    er_rows = [r for r in rows if r["method"] == "er"]
    assert [int(r["step"]) for r in er_rows] == STEPS
    assert [float(r["mean"]) for r in er_rows] == [0.0, 0.25, 0.5, 0.75]
    assert all(float(r["ci_low"]) <= float(r["mean"]) <= float(r["ci_high"]) for r in rows)
    assert {r["seeds"] for r in er_rows} == {"4"}
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # the same runs in another order: the same id, and skipped
    again = invoke_eval(*(r.path for r in reversed(runs.values())), "--out", out, "--json")
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["id"] == report.id


def test_threshold_never_reached_is_null_and_options_change_the_id(tmp_path, runs):
    out = tmp_path / "r"
    result = invoke_eval("--runs", runs["dqn-embodied"].path, runs["dqn-vae"].path,
                         "--threshold", "0.9", "--bootstrap-samples", "500", "--seed", "3",
                         "--out", out, "--json")
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    assert manifest["config"] == {"threshold": 0.9, "bootstrap_samples": 500, "seed": 3}
    methods = json.loads((out / "summary.json").read_text())["methods"]
    assert methods["dqn-embodied"]["steps_to_threshold"] is None
    assert methods["dqn-vae"]["steps_to_threshold"] == 10_000
    assert "| never |" in (out / "summary.md").read_text()


def test_without_dqn_embodied_the_sentences_say_so(tmp_path, runs):
    out = tmp_path / "r"
    result = invoke_eval("--runs", runs["dqn"].path, runs["er"].path, "--out", out)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["comparisons"] == {}
    assert "dqn-embodied is not among the runs (dqn, er)" in (out / "summary.md").read_text()


def test_runs_of_one_method_on_disjoint_seeds_are_pooled(tmp_path):
    root = tmp_path / "runs"
    first = make_run(root, "dqn", [[0, 0.5, 1, 1]] * 2, first_seed=0)
    second = make_run(root, "dqn", [[0, 0, 0, 0]] * 2, first_seed=2)
    out = tmp_path / "r"
    result = invoke_eval("--runs", second.path, first.path, "--out", out)
    assert result.exit_code == 0, result.output
    s = json.loads((out / "summary.json").read_text())["methods"]["dqn"]
    assert s["seeds"] == 4 and s["final_success"] == 0.5 and s["auc"] == 0.3125
    assert s["runs"] == sorted([first.id, second.id])
    assert sorted(open_artifact(out).inputs) == ["run:dqn:0", "run:dqn:1"]


# -- bad inputs: one line, exit 2, nothing written -----------------------------------------
def assert_refused(result, message, tmp_path, out):
    assert result.exit_code == 2, result.output
    assert message in result.output, result.output
    assert "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) <= 3  # one line, soft-wrapped at most
    assert not out.exists()
    assert not [p for p in tmp_path.rglob("*partial*")]


def test_empty_run_list_is_refused(tmp_path):
    out = tmp_path / "r"
    assert_refused(invoke_eval("--runs", "--out", out), "no runs given", tmp_path, out)
    assert_refused(invoke_eval("--out", out), "no runs given", tmp_path, out)


def test_duplicated_run_is_refused(tmp_path, runs):
    out = tmp_path / "r"
    path = runs["dqn"].path
    assert_refused(invoke_eval("--runs", path, runs["er"].path, path, "--out", out),
                   "is the same run", tmp_path, out)


def test_runs_of_different_tasks_are_refused(tmp_path, runs):
    other = make_run(tmp_path / "runs", "dqn", [[0, 0, 0, 1]] * 2, task="goal", name="goal")
    out = tmp_path / "r"
    assert_refused(invoke_eval("--runs", runs["dqn-embodied"].path, other.path, "--out", out),
                   "the runs are of 2 different tasks", tmp_path, out)


def test_runs_of_one_task_with_other_sizes_are_refused(tmp_path, runs):
    root = tmp_path / "runs"
    small = make_run(root, "dqn", [[0, 0, 0, 1]] * 2, name="s", extra_config={"boxes": 1})
    large = make_run(root, "er", [[0, 0, 0, 1]] * 2, name="l", extra_config={"boxes": 2})
    out = tmp_path / "r"
    assert_refused(invoke_eval(small.path, large.path, "--out", out),
                   "(put-near boxes=1: ", tmp_path, out)
    spec = {"name": "put-near", "size": 6, "boxes": 1}
    a = make_run(root, "dqn", [[0, 0, 0, 1]] * 2, name="a", extra_config={"task": spec})
    b = make_run(root, "er", [[0, 0, 0, 1]] * 2, name="b",
                 extra_config={"task": {**spec, "size": 8}})
    assert_refused(invoke_eval(a.path, b.path, "--out", out),
                   "put-near boxes=1 size=6: ", tmp_path, out)
    same = make_run(root, "er", [[0, 0, 0, 1]] * 2, name="c", extra_config={"task": spec})
    result = invoke_eval(a.path, same.path, "--out", out)  # a resolved spec as the task
    assert result.exit_code == 0, result.output
    assert json.loads((out / "summary.json").read_text())["task"] == "put-near"


def test_methods_ending_at_other_steps_get_a_note(tmp_path, runs):
    short = make_run(tmp_path / "runs", "dqn", [[0, 0.5]] * 2, name="short", steps=[5, 10])
    out = tmp_path / "r"
    result = invoke_eval(runs["dqn-embodied"].path, short.path, "--out", out)
    assert result.exit_code == 0, result.output
    assert "end at different steps (dqn-embodied 40,000, dqn 10)" in (
        out / "summary.md").read_text()


def test_overlapping_seeds_and_other_configs_are_not_pooled(tmp_path, runs):
    root = tmp_path / "runs"
    overlap = make_run(root, "dqn", [[0, 0, 0, 1]] * 2, first_seed=2)  # seeds 2, 3 vs 0..2
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn"].path, overlap.path, "--out", out),
                   "both hold dqn seed 2", tmp_path, out)
    other = make_run(root, "dqn", [[0, 0, 0, 1]], first_seed=9, extra_config={"lr": 1e-3})
    assert_refused(invoke_eval(runs["dqn"].path, other.path, "--out", out),
                   "two dqn runs with different configs", tmp_path, out)
    steps = make_run(root, "dqn", [[0, 0, 0, 1]], first_seed=20, steps=[5, 10, 15, 20])
    assert_refused(invoke_eval(runs["dqn"].path, steps.path, "--out", out),
                   "evaluated at different steps", tmp_path, out)


def test_not_a_run_is_refused(tmp_path, runs):
    writer = ArtifactWriter("set", {"k": 1}, out=tmp_path / "set")
    writer.begin()
    not_run = writer.commit()
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn"].path, not_run.path, "--out", out),
                   "is a set artifact, but a run artifact is needed", tmp_path, out)
    assert_refused(invoke_eval(tmp_path / "nope", "--out", out), "no such directory",
                   tmp_path, out)


@pytest.mark.parametrize(
    "content, message",
    [
        ("seed,step,mean_return\n0,10,0.0\n", "lacks the column(s) success_rate"),
        ("seed,step,success_rate,mean_return\n0,10,1.5,0\n", "is not in 0..1"),
        ("seed,step,success_rate,mean_return\n0,10,nan,0\n", "is not in 0..1"),
        ("seed,step,success_rate,mean_return\n0,ten,0.5,0\n", "must be integers"),
        ("seed,step,success_rate,mean_return\n0,10,0.5,0\n0,10,0.5,0\n", "has step 10 twice"),
        ("seed,step,success_rate,mean_return\n0,10,0.5,0\n1,20,0.5,0\n", "other steps"),
        ("seed,step,success_rate,mean_return\n", "has no evaluations"),
    ],
)
def test_damaged_curves_are_refused(tmp_path, runs, content, message):
    """A curves.csv written wrong (its hash in the manifest is of the bad content)."""
    writer = ArtifactWriter("run", {"method": "dqn", "task": "put-near", "text_dim": 384,
                                    "seed": 50, "seeds": 1}, out=tmp_path / "runs" / "bad")
    (writer.begin() / "curves.csv").write_text(content)
    bad = writer.commit()
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn-embodied"].path, bad.path, "--out", out), message,
                   tmp_path, out)


@pytest.mark.parametrize("damage, message", [
    (lambda data: data.replace(b"0.75", b"0.25"), "curves.csv does not match its hash"),
    (lambda data: data[:40], "curves.csv has 40 bytes, its manifest says"),
])
def test_curves_changed_after_the_run_are_refused(tmp_path, runs, damage, message):
    path = runs["dqn-embodied"].path / "curves.csv"
    path.write_bytes(damage(path.read_bytes()))
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn-embodied"].path, runs["dqn"].path, "--out", out),
                   message, tmp_path, out)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--threshold", "1.5"], "--threshold 1.5"),
        (["--bootstrap-samples", "0"], "--bootstrap-samples 0"),
        (["--seed", "-1"], "--seed -1"),
    ],
)
def test_bad_options_are_refused(tmp_path, runs, args, message):
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn"].path, *args, "--out", out), message, tmp_path, out)
