"""`esc eval`: compare the learning curves of runs of one task, with bootstrap intervals.

:mod:`esc_cli.analysis.runcurves` reads the runs (``curves.csv``: one row per seed per
evaluation) and groups them by their method; a run of one of our ablations (a non-default
``ABLATIONS`` hyperparameter) is its own group, labelled ``method[name=value]``, so it is
compared with Algorithm 2 like a baseline. Two different run artifacts of one group are
pooled (their seeds are joined, in seed order) when they are the same experiment on
different seeds. For every method the seeds form a matrix ``success (seeds, evals)``; its
mean over seeds is the curve.
:mod:`esc_cli.analysis.stats` gives the 95% bootstrap intervals over seeds (SciPy, BCa
where defined) of the curve, the final success, the AUC and their IQMs, and the
probability of improvement of dqn-embodied over each baseline; verdicts need
``min_seeds`` seeds per method.

The report artifact holds ``curves.png``, ``profiles.png``, ``curves.csv``,
``summary.json`` and ``summary.md``; :func:`summary_markdown` turns a ``summary.json`` dict
back into the markdown (table and sentences), so the pipeline can print it. Its ``cpus``
(also the manifest's ``metrics.cpus``) lists the kinds of CPU the runs were made on; eval
warns in one line when two of them differ, since the same run id is bit-identical only on
the same kind of CPU and torch.
"""

from __future__ import annotations

import csv
import json
import math
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from rich.markup import escape

from esc_cli.analysis import stats
from esc_cli.analysis.claims import paper_claims
from esc_cli.analysis.reportmd import summary_markdown
from esc_cli.analysis.reportplots import plot_curves, plot_profiles
from esc_cli.analysis.runcurves import MethodCurves, eval_epsilon, load_runs, mixed_cpus, run_cpus
from esc_cli.analysis.runlabels import CONFIDENCE, is_ours, shared_options
from esc_cli.analysis.verdicts import compare, comparisons, on_the_floor
from esc_cli.base.artifacts import Artifact, EscError
from esc_cli.base.console import console
from esc_cli.base.writer import ArtifactWriter
from esc_cli.methods.registry import BASELINE, RANDOM
from esc_cli.methods.registry import PAPER_METHOD as METHOD

CURVE_COLUMNS = ("method", "step", "mean", "ci_low", "ci_high", "seeds")
FILES = ("curves.png", "profiles.png", "curves.csv", "summary.json", "summary.md")

@dataclass(frozen=True)
class EvalConfig:
    threshold: float = 0.5  # success rate whose first crossing gives steps_to_threshold
    bootstrap_samples: int = 2000  # B, resamples of the seeds
    seed: int = 0  # seed of the bootstrap resampling
    min_seeds: int = 10  # seeds per method below which no verdict is given
    # which of a run's curves to read: the one scored at this epsilon (a run scored at
    # several has one curve each); None: each run's first (curves.csv)
    eval_epsilon: float | None = None

    def validate(self) -> None:
        if not (math.isfinite(self.threshold) and 0.0 <= self.threshold <= 1.0):
            raise EscError(f"--threshold {self.threshold}: must be a success rate in 0..1")
        if self.bootstrap_samples < 1:
            raise EscError(f"--bootstrap-samples {self.bootstrap_samples}: must be at least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")
        if self.min_seeds < 1:
            raise EscError(f"--min-seeds {self.min_seeds}: must be at least 1")
        eps = self.eval_epsilon
        if eps is not None and not (math.isfinite(eps) and 0.0 <= eps <= 1.0):
            raise EscError(f"--eval-epsilon {eps:g}: must be a probability in 0..1")

    def id_config(self) -> dict:
        """What the report's id hashes: every field, eval_epsilon only when given (so the
        reports made before it keep their ids)."""
        config = asdict(self)
        if config["eval_epsilon"] is None:
            del config["eval_epsilon"]
        return config


# -- statistics ----------------------------------------------------------------------------
def method_rng(seed: int, method: str) -> np.random.Generator:
    """Each method's (and statistic's) own stream, so adding a run of another method
    changes no number."""
    return np.random.default_rng([seed, zlib.crc32(method.encode())])


def steps_to_threshold(steps: np.ndarray, mean: np.ndarray, threshold: float) -> int | None:
    """The first evaluation step where the mean success over seeds is >= threshold."""
    reached = np.flatnonzero(mean >= threshold)
    return int(steps[reached[0]]) if reached.size else None


def eval_episodes(curves: MethodCurves) -> int | None:
    """Episodes per evaluation of the method's runs (None if a run does not say)."""
    counts = {run.config.get("eval_episodes") for run in curves.runs}
    return counts.pop() if len(counts) == 1 and None not in counts else None


def summarize_method(curves: MethodCurves, config: EvalConfig) -> dict:
    """Curve (mean and band per step) and the summary numbers of one method."""
    success = curves.success  # (n_seeds, n_evals)
    b, seed, name = config.bootstrap_samples, config.seed, curves.method
    mean = success.mean(axis=0)  # (n_evals,)
    low, high, method = stats.interval(success, "mean", b, method_rng(seed, name))
    final, auc = success[:, -1], success.mean(axis=1)  # (n_seeds,) each
    auc_low, auc_high, _ = stats.interval(auc, "mean", b, method_rng(seed, name + ":auc"))
    iqm_low, iqm_high, _ = stats.interval(final, "iqm", b, method_rng(seed, name + ":iqm"))
    auc_iqm_low, auc_iqm_high, _ = stats.interval(auc, "iqm", b,
                                                  method_rng(seed, name + ":auc-iqm"))
    curves.stats = {"mean": mean, "ci_low": low, "ci_high": high}
    episodes = eval_episodes(curves)
    return {
        "final_success": float(mean[-1]),
        "ci_low": float(low[-1]),
        "ci_high": float(high[-1]),
        "iqm": float(stats.iqm(final)),
        "iqm_ci_low": float(iqm_low),
        "iqm_ci_high": float(iqm_high),
        "auc": float(mean.mean()),
        "auc_ci_low": float(auc_low),
        "auc_ci_high": float(auc_high),
        "auc_iqm": float(stats.iqm(auc)),
        "auc_iqm_ci_low": float(auc_iqm_low),
        "auc_iqm_ci_high": float(auc_iqm_high),
        "interval_method": method,
        "steps_to_threshold": steps_to_threshold(curves.steps, mean, config.threshold),
        "seeds": int(success.shape[0]),
        "final_step": int(curves.steps[-1]),
        "evaluations": int(success.shape[1]),
        "eval_episodes": episodes,
        "binomial_se_final": None if episodes is None else stats.binomial_se(final, episodes),
        "runs": [run.id for run in curves.runs],
        "ours": is_ours(curves.method),
    }


def improvement(methods: dict[str, MethodCurves], config: EvalConfig) -> dict[str, dict]:
    """P(dqn-embodied > baseline) on final success, for each baseline."""
    if METHOD not in methods:
        return {}
    ours = methods[METHOD].success[:, -1]
    return {b: stats.prob_improvement(ours, c.success[:, -1], config.bootstrap_samples,
                                      method_rng(config.seed, f"{METHOD}>{b}"))
            for b, c in methods.items() if b != METHOD}




def against_random(methods: dict[str, MethodCurves], summaries: dict, config: EvalConfig
                   ) -> None:
    """Each method's ``vs_random`` verdict by eval's rule (and ``vs_random_prob_improvement``,
    P(method > random) on final success), written into its summary; nothing without random."""
    if RANDOM not in methods:
        return
    floor = methods[RANDOM].success[:, -1]
    for name, curves in methods.items():
        if name == RANDOM:
            continue
        p = stats.prob_improvement(curves.success[:, -1], floor, config.bootstrap_samples,
                                   method_rng(config.seed, f"{name}>{RANDOM}"))
        summaries[name]["vs_random"] = compare(summaries[name], summaries[RANDOM], p,
                                               config.min_seeds)
        summaries[name]["vs_random_prob_improvement"] = p








def write_curves_csv(path: Path, methods: dict[str, MethodCurves]) -> int:
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(CURVE_COLUMNS)
        rows = 0
        for method, curves in methods.items():
            st = curves.stats
            for j, step in enumerate(curves.steps):
                numbers = [round(float(st[k][j]), 6) for k in ("mean", "ci_low", "ci_high")]
                writer.writerow([method, int(step), *numbers, len(curves.seeds)])
                rows += 1
    return rows


def read_summary(report: Artifact) -> dict:
    """A report artifact's summary.json."""
    return json.loads((report.path / "summary.json").read_text())


def holds_every_field(report: Artifact) -> bool:
    """Whether a report's summary has every field this esc writes: each learning method's
    ``p_reach`` beside dqn (a report made before P(reach) existed has none)."""
    methods = read_summary(report)["methods"]
    if BASELINE not in methods:
        return True
    return all("p_reach" in s for name, s in methods.items() if name not in (BASELINE, RANDOM))


def against_dqn_reach(methods: dict[str, MethodCurves], summaries: dict, config: EvalConfig
                      ) -> None:
    """Each learning method's ``steps_to_dqn_final`` (the first evaluation where its mean
    success reaches dqn's final mean) and ``p_reach`` (the share of seed resamples of both in
    which that happens by half of dqn's steps), written into its summary; nothing without
    dqn."""
    if BASELINE not in methods:
        return
    dqn = methods[BASELINE]
    final, half = summaries[BASELINE]["final_success"], summaries[BASELINE]["final_step"] / 2
    for name, curves in methods.items():
        if name in (BASELINE, RANDOM):
            continue
        summaries[name]["steps_to_dqn_final"] = steps_to_threshold(
            curves.steps, curves.success.mean(axis=0), final)
        summaries[name]["p_reach"] = stats.p_reach(
            curves.success, dqn.success, curves.steps, config.bootstrap_samples,
            method_rng(config.seed, f"{name}>{BASELINE}:reach"), by=half)


def summarize(task: str, methods: dict[str, MethodCurves], config: EvalConfig) -> dict:
    """summary.json: each method's numbers, the verdicts, the claims and the runs' CPUs."""
    method_summaries = {m: summarize_method(c, config) for m, c in methods.items()}
    if METHOD in method_summaries:
        method_summaries[METHOD]["prob_improvement"] = improvement(methods, config)
    against_random(methods, method_summaries, config)
    against_dqn_reach(methods, method_summaries, config)
    runs = [run for curves in methods.values() for run in curves.runs]
    scored = {eval_epsilon(run, config.eval_epsilon) for run in runs} - {None}
    summary = {
        "task": task,
        "threshold": config.threshold,
        "confidence": CONFIDENCE,
        "bootstrap_samples": config.bootstrap_samples,
        "seed": config.seed,
        "min_seeds": config.min_seeds,
        "eval_epsilon": scored.pop() if scored else 1.0,
        "shared_options": sorted(shared_options(runs)),
        "cpus": run_cpus(runs),
        "methods": method_summaries,
        "on_the_floor": on_the_floor(method_summaries),
    }
    summary["comparisons"] = comparisons(summary)
    summary["claims"] = paper_claims(
        {m: c.success[:, -1] for m, c in methods.items()}, method_summaries,
        config.bootstrap_samples, lambda name: method_rng(config.seed, name), compare,
        config.min_seeds)
    for claim in summary["claims"].values():
        claim["on_the_floor"] = bool(summary["on_the_floor"])
    return summary


# -- the stage -----------------------------------------------------------------------------
def input_names(methods: dict[str, MethodCurves]) -> dict[str, Artifact]:
    """Manifest inputs: run:<method>, or run:<method>:<i> for pooled runs (sorted by id)."""
    inputs = {}
    for method, curves in methods.items():
        if len(curves.runs) == 1:
            inputs[f"run:{method}"] = curves.runs[0]
        else:
            inputs.update({f"run:{method}:{i}": run for i, run in enumerate(curves.runs)})
    return inputs


def evaluate(
    config: EvalConfig,
    run_paths: list[Path],
    out: Path | None = None,
    force: bool = False,
    replace: bool = False,
) -> tuple[Artifact, bool]:
    """Run the stage; returns the report artifact and whether it already existed (skipped).
    ``replace``: a report of other runs or another rule at ``out`` is replaced (one of the
    same id is reused); without it, refused."""
    config.validate()
    task, methods = load_runs(run_paths, config.eval_epsilon)
    cpus = run_cpus([run for curves in methods.values() for run in curves.runs])
    if mixed_cpus(cpus):
        kinds = escape("; ".join(cpus))
        console.print(f"[yellow]warning:[/yellow] the runs were made on different kinds of "
                      f"CPU ({kinds}); float kernels differ between them, so their curves "
                      "are other samples, not the same numbers (docs/artifacts.md)",
                      highlight=False, soft_wrap=True)

    def writer_for(force: bool) -> ArtifactWriter:
        return ArtifactWriter("report", config.id_config(), inputs=input_names(methods),
                              out=out, force=force)

    writer = writer_for(force)
    try:
        existing = writer.existing()
    except EscError:
        if not replace:
            raise
        writer, existing = writer_for(True), None
    if existing is not None and holds_every_field(existing):
        return existing, True
    if existing is not None:  # the same runs and rule, summarised by an esc that wrote
        writer = writer_for(True)  # fewer fields (no P(reach)): summarised again
    summary = summarize(task, methods, config)
    method_summaries = summary["methods"]
    partial = writer.begin()
    rows = write_curves_csv(partial / "curves.csv", methods)
    plot_curves(partial / "curves.png", task, methods, config.threshold)
    plot_profiles(partial / "profiles.png", task, methods)
    (partial / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (partial / "summary.md").write_text(summary_markdown(summary))
    writer.metrics = {"task": task, "methods": len(methods), "cpus": cpus}
    for method, s in method_summaries.items():
        writer.metrics[f"{method}.final_success"] = s["final_success"]
        writer.metrics[f"{method}.auc"] = s["auc"]
    writer.shapes = {"curves.csv": [rows, len(CURVE_COLUMNS)]}
    writer.dtypes = {"curves.csv": "csv"}
    return writer.commit(), False
