"""esc eval: the bootstrap on known data, the report's numbers and files, bad inputs."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats as stats_module
from typer.testing import CliRunner

from esc_cli.analysis import report as stage
from esc_cli.analysis import runcurves, stats
from esc_cli.analysis.runlabels import run_label
from esc_cli.base.artifacts import open_artifact
from esc_cli.base.writer import ArtifactWriter
from esc_cli.cli import app

runner = CliRunner()
STEPS = [10_000, 20_000, 30_000, 40_000]


def make_run(root, method, curves, task="put-near", first_seed=0, steps=STEPS, name=None,
             extra_config=None, runtime=None):
    """A run artifact with a synthetic curves.csv: curves[i] is seed first_seed+i's curve."""
    config = {"method": method, "task": task, "text_dim": 384, "seed": first_seed,
              "seeds": len(curves), **(extra_config or {})}
    writer = ArtifactWriter("run", config, out=root / (name or f"{method}-{first_seed}"),
                            runtime=runtime or {})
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


# -- the statistics on known data ----------------------------------------------------------
def test_equal_seeds_give_a_single_point_interval_at_the_mean():
    success = np.tile([0.0, 0.25, 0.5, 1.0], (7, 1))  # (7 seeds, 4 evals)
    low, high, _ = stats.interval(success, "mean", 2000, np.random.default_rng(0))
    np.testing.assert_array_equal(low, success[0])
    np.testing.assert_array_equal(high, success[0])


def hand_bca(x: np.ndarray, statistic, samples: int, rng) -> tuple[float, float]:
    """BCa by the textbook (Efron & Tibshirani 1993, 14.3): bias z0 from the share of
    resamples below the estimate, acceleration from the jackknife."""
    from scipy.stats import norm

    theta = statistic(x)
    boot = np.array([statistic(x[rng.integers(0, len(x), len(x))]) for _ in range(samples)])
    z0 = norm.ppf((boot < theta).mean())
    jack = np.array([statistic(np.delete(x, i)) for i in range(len(x))])
    d = jack.mean() - jack
    a = (d ** 3).sum() / (6 * ((d ** 2).sum()) ** 1.5)
    z = norm.ppf([0.025, 0.975])
    alpha = norm.cdf(z0 + (z0 + z) / (1 - a * (z0 + z)))
    return tuple(np.quantile(boot, alpha))


@pytest.mark.parametrize("statistic", ["mean", "iqm"])
def test_bca_interval_matches_a_hand_computation(statistic):
    x = np.array([0.0, 0.05, 0.1, 0.1, 0.2, 0.3, 0.35, 0.5, 0.55, 0.7, 0.9, 1.0])
    fn = {"mean": np.mean, "iqm": lambda v: stats_module.trim_mean(v, 0.25)}[statistic]
    low, high, method = stats.interval(x, statistic, 20_000, np.random.default_rng(3))
    ref_low, ref_high = hand_bca(x, fn, 20_000, np.random.default_rng(4))
    assert method == "BCa"
    assert low == pytest.approx(ref_low, abs=0.02) and high == pytest.approx(ref_high, abs=0.02)


def test_interval_matches_the_normal_approximation():
    """200 seeds, half 0 and half 1: 0.5 +- 1.96 * sqrt(0.25 / 200) = [0.431, 0.569]."""
    success = np.repeat([0.0, 1.0], 100)
    low, high, _ = stats.interval(success, "mean", 4000, np.random.default_rng(2))
    half = 1.96 * math.sqrt(0.25 / 200)
    assert abs(low - (0.5 - half)) < 0.012 and abs(high - (0.5 + half)) < 0.012


def test_iqm_by_hand():
    x = np.array([1.0, 0.0, 0.6, 0.1, 0.5, 0.2, 0.4, 0.3])  # sorted: 0 .1 | .2 .3 .4 .5 | .6 1
    assert stats.iqm(x) == pytest.approx((0.2 + 0.3 + 0.4 + 0.5) / 4)


def test_probability_of_improvement_by_hand():
    x, y = np.array([0.5, 0.2, 0.2]), np.array([0.2, 0.1])
    # pairs: .5 beats both (2); each .2 ties .2 (1/2) and beats .1 (1): (2 + 1.5 + 1.5) / 6
    pi = stats.prob_improvement(x, y, 2000, np.random.default_rng(0))
    assert pi["value"] == pytest.approx(5 / 6)
    assert pi["ci_low"] <= pi["value"] <= pi["ci_high"] <= 1.0
    apart = stats.prob_improvement(np.ones(10), np.zeros(10), 2000, np.random.default_rng(0))
    assert (apart["value"], apart["ci_low"], apart["ci_high"]) == (1.0, 1.0, 1.0)


def test_performance_profile_and_binomial_se_by_hand():
    final = np.array([0.0, 0.5, 0.5, 1.0])
    np.testing.assert_array_equal(stats.performance_profile(final, [0.0, 0.5, 0.6, 1.0]),
                                  [1.0, 0.75, 0.25, 0.25])
    # sqrt(p (1 - p) / 20): 0, sqrt(.25 / 20) twice, 0 -> mean sqrt(.0125) / 2
    assert stats.binomial_se(final, 20) == pytest.approx(math.sqrt(0.0125) / 2)


def test_summary_numbers_and_comparison_rule():
    curves = runcurves.MethodCurves(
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
    ours = {"seeds": 10, "ci_low": 0.5, "ci_high": 0.7}
    above, below, even = ({"ci_low": 0.6, "ci_high": 0.9}, {"ci_low": 0.1, "ci_high": 0.4},
                          {"ci_low": 0.3, "ci_high": 0.7})
    lower, higher = {"seeds": 10, "ci_low": 0.1, "ci_high": 0.49}, {"seeds": 10, "ci_low": 0.71,
                                                                  "ci_high": 0.9}
    assert stage.compare(ours, lower, above, 10) == "ahead"
    assert stage.compare(ours, lower, even, 10) == "not distinguishable"  # needs both
    assert stage.compare(ours, higher, below, 10) == "behind"
    assert stage.compare(ours, higher, even, 10) == "not distinguishable"
    touching = {"seeds": 10, "ci_low": 0.1, "ci_high": 0.5}
    assert stage.compare(ours, touching, above, 10) == "not distinguishable"  # overlap
    assert stage.compare(ours, lower, above, 11) == "too few seeds"


def test_the_auc_rule_and_issue_23s_goal_by_hand():
    from esc_cli.analysis.verdicts import pays_off

    # the same rule on the AUC's intervals: final-success intervals are not read
    ours = {"seeds": 16, "ci_low": 0.0, "ci_high": 1.0, "auc_ci_low": 0.5, "auc_ci_high": 0.7}
    dqn = {"seeds": 16, "ci_low": 0.0, "ci_high": 1.0, "auc_ci_low": 0.1, "auc_ci_high": 0.4}
    above, even = {"ci_low": 0.6, "ci_high": 0.9}, {"ci_low": 0.3, "ci_high": 0.7}
    assert stage.compare(ours, dqn, above, 10, of="auc_") == "ahead"
    assert stage.compare(ours, dqn, above, 10) == "not distinguishable"  # final: overlap
    assert stage.compare(ours, dqn, even, 10, of="auc_") == "not distinguishable"
    assert stage.compare(dqn, ours, {"ci_low": 0.1, "ci_high": 0.4}, 10, of="auc_") == "behind"
    # AUC ahead, final not behind, dqn's final reached by half of dqn's steps with P >= 0.9
    assert pays_off("ahead", "not distinguishable", 0.95)
    assert pays_off("ahead", "ahead", 0.9)  # exactly 0.9 counts
    assert not pays_off("ahead", "ahead", 0.54)  # reaches in half the resamples only
    assert not pays_off("ahead", "behind", 1.0)  # ends behind
    assert not pays_off("not distinguishable", "ahead", 1.0)  # AUC not ahead
    assert not pays_off("ahead", "ahead", None)  # no dqn to reach
    assert not pays_off("too few seeds", "too few seeds", 1.0)


# -- the report --------------------------------------------------------------------------
def test_report_files_hold_the_known_numbers(tmp_path, runs):
    out = tmp_path / "report"
    result = invoke_eval("--runs", *(r.path for r in runs.values()), "--min-seeds", "2",
                         "--out", out)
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
    assert (ours["iqm"], ours["iqm_ci_low"], ours["iqm_ci_high"]) == (0.75, 0.75, 0.75)
    er = methods["er"]
    assert er["final_success"] == 0.75 and er["auc"] == 0.375 and er["iqm"] == 0.75
    assert 0.5 <= er["ci_low"] <= 0.625 and 0.875 <= er["ci_high"] <= 1.0
    assert er["steps_to_threshold"] == 30_000
    # dqn's final mean is 0.25, half its steps 20k: dqn-embodied and dqn-vae always reach it
    # by then, dqn-no-text never; er's 4 seeds are 0 or 0.5 at 20k, so a resample reaches
    # 0.25 with at least 2 of 4 draws at 0.5: P = 11/16
    assert "p_reach" not in methods["dqn"]
    assert ours["steps_to_dqn_final"] == 10_000 and ours["p_reach"] == 1.0
    assert methods["dqn-vae"]["p_reach"] == 1.0 and methods["dqn-no-text"]["p_reach"] == 0.0
    assert methods["dqn-no-text"]["steps_to_dqn_final"] is None
    assert er["steps_to_dqn_final"] == 20_000 and er["p_reach"] == pytest.approx(11 / 16, abs=0.05)
    assert "P(reach)" in (out / "summary.md").read_text()
    pi = ours["prob_improvement"]
    assert (pi["dqn"]["value"], pi["dqn-vae"]["value"], pi["er"]["value"]) == (1.0, 0.0, 0.5)
    assert pi["er"]["ci_low"] < 0.5 < pi["er"]["ci_high"]
    assert summary["min_seeds"] == 2
    assert methods["dqn"]["steps_to_threshold"] is None
    assert methods["dqn-vae"]["steps_to_threshold"] == 10_000
    assert summary["comparisons"] == {"dqn": "ahead", "er": "not distinguishable",
                                      "dqn-vae": "behind", "dqn-no-text": "too few seeds"}

    md = (out / "summary.md").read_text()
    assert md == stage.summary_markdown(summary)
    assert "| dqn-embodied | 4 | 0.750 | [0.750, 0.750] | 0.750 | [0.750, 0.750] | 0.562 |" in md
    assert "Verdict rule: with at least 2 seeds per method" in md
    assert "dqn-embodied is ahead of dqn:" in md
    assert "dqn-embodied is not distinguishable from er:" in md
    assert "dqn-embodied is behind dqn-vae:" in md
    assert "dqn-embodied against dqn-no-text: too few seeds for a verdict (1)" in md
    assert (out / "profiles.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    default = invoke_eval(*(r.path for r in runs.values()), "--out", tmp_path / "default")
    assert default.exit_code == 0, default.output
    verdicts = json.loads((tmp_path / "default" / "summary.json").read_text())["comparisons"]
    assert set(verdicts.values()) == {"too few seeds"}  # 4 seeds or fewer: below 10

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
    again = invoke_eval(*(r.path for r in reversed(runs.values())), "--min-seeds", "2",
                        "--out", out, "--json")
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["id"] == report.id


def test_threshold_never_reached_is_null_and_options_change_the_id(tmp_path, runs):
    out = tmp_path / "r"
    result = invoke_eval("--runs", runs["dqn-embodied"].path, runs["dqn-vae"].path,
                         "--threshold", "0.9", "--bootstrap-samples", "500", "--seed", "3",
                         "--out", out, "--json")
    assert result.exit_code == 0, result.output
    manifest = json.loads(result.stdout)
    assert manifest["config"] == {"threshold": 0.9, "bootstrap_samples": 500, "seed": 3,
                                  "min_seeds": 10}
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
    _, methods = runcurves.load_runs([second.path, first.path])  # pooled in seed order
    assert methods["dqn"].seeds.tolist() == [0, 1, 2, 3]
    assert methods["dqn"].success[:, 1].tolist() == [0.5, 0.5, 0, 0]


def test_ablation_runs_are_their_own_group_compared_with_algorithm_2(tmp_path, runs):
    root = tmp_path / "runs"
    psi = make_run(root, "dqn-embodied", [[0, 0, 0, 0]] * 4, name="psi",
                   extra_config={"hyper": {"v_input": "psi", "q_target_mix": 1.0}})
    mix = make_run(root, "dqn-embodied", [[1, 1, 1, 1]] * 4, name="mix",
                   extra_config={"hyper": {"v_input": "prototype", "q_target_mix": 0.5}})
    out = tmp_path / "r"
    result = invoke_eval("--runs", runs["dqn-embodied"].path, psi.path, mix.path,
                         runs["dqn"].path, "--out", out)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["methods"]) == ["dqn-embodied", "dqn-embodied[q_target_mix=0.5]",
                                        "dqn-embodied[v_input=psi]", "dqn"]
    verdicts = stage.comparisons(summary)  # Algorithm 2 (final .75, 4 equal seeds) against each
    assert verdicts["dqn-embodied[v_input=psi]"] == "too few seeds"  # 4 < min_seeds 10
    summary["min_seeds"] = 4
    verdicts = stage.comparisons(summary)
    assert verdicts["dqn-embodied[v_input=psi]"] == "ahead"
    assert verdicts["dqn-embodied[q_target_mix=0.5]"] == "behind"
    assert run_label({"method": "dqn", "hyper": {"gamma": 0.9}}) == "dqn"


def test_the_papers_claims_are_judged_by_evals_rule(tmp_path):
    root = tmp_path / "runs"
    finals = {"dqn-embodied": 1.0, "dqn": 0.75, "er": 0.5, "dqn-vae": 0.0, "dqn-no-text": 0.75}
    paths = [make_run(root, m, [[0, 0, 0, final]] * 10).path for m, final in finals.items()]
    psi = make_run(root, "dqn-embodied", [[0, 0, 0, 0]] * 10, name="psi",
                   extra_config={"hyper": {"v_input": "psi"}})  # a variant takes no part
    out = tmp_path / "r"
    result = invoke_eval("--runs", *paths, psi.path, "--out", out)
    assert result.exit_code == 0, result.output
    claims = json.loads((out / "summary.json").read_text())["claims"]
    assert {c: v["verdict"] for c, v in claims.items()} == {
        "dqn-no-text fails": "not distinguishable",  # 0.75 against dqn's 0.75
        "er worse than dqn": "holds",
        "dqn-vae worst": "holds",
        "dqn-embodied best": "holds",  # above every baseline, the psi variant not counted
    }
    assert sorted(claims["dqn-vae worst"]["pairs"]) == ["dqn", "dqn-embodied", "dqn-no-text",
                                                        "er"]
    md = (out / "summary.md").read_text()
    assert "| er worse than dqn | holds | er behind dqn (P = 0.00 [0.00, 0.00]) |" in md
    # the fixture's dqn-no-text has one seed: claims that need it get no verdict
    only_two = make_run(root, "dqn-no-text", [[0, 0, 0, 0]], name="one", first_seed=50)
    out2 = tmp_path / "r2"
    assert invoke_eval("--runs", *paths[:4], only_two.path, "--out", out2).exit_code == 0
    claims = json.loads((out2 / "summary.json").read_text())["claims"]
    assert claims["dqn-no-text fails"]["verdict"] == "too few seeds"
    assert claims["er worse than dqn"]["verdict"] == "holds"


def test_a_claim_with_methods_not_run_is_judged_only_once_settled(tmp_path):
    root = tmp_path / "runs"
    # no er: dqn-embodied is behind dqn, so "dqn-embodied best" already does not hold;
    # dqn-vae is behind every method present, but er could still change "dqn-vae worst"
    finals = {"dqn-embodied": 0.25, "dqn": 0.75, "dqn-vae": 0.0, "dqn-no-text": 0.75}
    paths = [make_run(root, m, [[0, 0, 0, final]] * 10).path for m, final in finals.items()]
    out = tmp_path / "r"
    result = invoke_eval("--runs", *paths, "--out", out)
    assert result.exit_code == 0, result.output
    claims = json.loads((out / "summary.json").read_text())["claims"]
    assert sorted(claims) == ["dqn-embodied best", "dqn-no-text fails"]
    best = claims["dqn-embodied best"]
    assert best["verdict"] == "does not hold" and best["missing"] == ["er"]
    assert sorted(best["pairs"]) == ["dqn", "dqn-no-text", "dqn-vae"]
    assert "missing" not in claims["dqn-no-text fails"]
    md = (out / "summary.md").read_text()
    assert "| dqn-embodied best | does not hold | " in md and "; not run: er |" in md


def test_a_claim_does_not_hold_when_one_comparison_goes_the_other_way():
    from esc_cli.analysis.claims import judge
    assert judge(["ahead", "ahead"], "ahead") == "holds"
    assert judge(["ahead", "not distinguishable"], "ahead") == "not distinguishable"
    assert judge(["ahead", "behind", "not distinguishable"], "ahead") == "does not hold"
    assert judge(["behind", "too few seeds"], "behind") == "too few seeds"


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
        (["--min-seeds", "0"], "--min-seeds 0"),
    ],
)
def test_bad_options_are_refused(tmp_path, runs, args, message):
    out = tmp_path / "r"
    assert_refused(invoke_eval(runs["dqn"].path, *args, "--out", out), message, tmp_path, out)


def test_runs_scored_by_different_eval_policies_are_refused(tmp_path, runs):
    noisy = make_run(tmp_path / "runs", "dqn", [[0, 0, 0, 1]] * 2, first_seed=10, name="e",
                     extra_config={"eval_epsilon": 0.05})
    out = tmp_path / "r"
    assert_refused(invoke_eval("--runs", runs["dqn-embodied"].path, noisy.path, "--out", out),
                   "scored with different --eval-epsilon", tmp_path, out)
    same = make_run(tmp_path / "runs", "dqn-embodied", [[0, 0, 1, 1]] * 2, name="f",
                    extra_config={"eval_epsilon": 0.05})
    result = invoke_eval("--runs", same.path, noisy.path, "--out", out)
    assert result.exit_code == 0, result.output
    assert json.loads((out / "summary.json").read_text())["eval_epsilon"] == 0.05
    assert "epsilon = 0.05 (--eval-epsilon)" in (out / "summary.md").read_text()


XEON = {"cpu": "Intel(R) Xeon(R) Platinum 8370C CPU @ 2.80GHz", "cpu_capability": "AVX512"}
EPYC = {"cpu": "AMD EPYC 7763 64-Core Processor", "cpu_capability": "AVX2"}


def forget_cpu(run):
    """The run as one kept before runtime recorded the machine (runtime is not in the id)."""
    manifest = json.loads((run.path / "manifest.json").read_text())
    for key in ("cpu", "cpu_capability", "torch"):
        manifest["runtime"].pop(key, None)
    (run.path / "manifest.json").write_text(json.dumps(manifest))
    return open_artifact(run.path, kind="run")


def test_eval_warns_once_when_the_runs_came_from_different_cpus(tmp_path):
    root = tmp_path / "runs"
    ours = make_run(root, "dqn-embodied", [[0, 0.5, 1, 1]] * 2, runtime=XEON)
    dqn = make_run(root, "dqn", [[0, 0, 0.5, 0.5]] * 2, runtime=EPYC)
    old = forget_cpu(make_run(root, "random", [[0, 0, 0, 0]] * 2))
    out = tmp_path / "r"
    result = invoke_eval("--runs", ours.path, dqn.path, old.path, "--out", out)
    assert result.exit_code == 0, result.output
    warnings = [line for line in result.output.splitlines() if "warning:" in line]
    assert len(warnings) == 1 and "different kinds of CPU" in warnings[0]
    assert "AMD EPYC 7763 64-Core Processor (AVX2)" in warnings[0] and "AVX512" in warnings[0]
    cpus = ["AMD EPYC 7763 64-Core Processor (AVX2)",
            "Intel(R) Xeon(R) Platinum 8370C CPU @ 2.80GHz (AVX512)", "unknown"]
    assert json.loads((out / "summary.json").read_text())["cpus"] == cpus
    assert open_artifact(out).metrics["cpus"] == cpus
    json_out = invoke_eval("--runs", ours.path, dqn.path, old.path, "--out", out, "--json")
    assert json_out.exit_code == 0 and "warning:" in json_out.stderr
    assert json.loads(json_out.stdout)["metrics"]["cpus"] == cpus


def test_eval_does_not_warn_on_one_cpu_or_runs_that_do_not_say(tmp_path):
    root = tmp_path / "runs"
    ours = make_run(root, "dqn-embodied", [[0, 0.5, 1, 1]] * 2, runtime=EPYC)
    dqn = make_run(root, "dqn", [[0, 0, 0.5, 0.5]] * 2, runtime=EPYC)
    old = forget_cpu(make_run(root, "er", [[0, 0, 0, 0]] * 2, runtime=XEON))
    result = invoke_eval("--runs", ours.path, dqn.path, old.path, "--out", tmp_path / "r")
    assert result.exit_code == 0, result.output
    assert "warning:" not in result.output
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["cpus"] == ["AMD EPYC 7763 64-Core Processor (AVX2)", "unknown"]
    assert not runcurves.mixed_cpus(summary["cpus"])
