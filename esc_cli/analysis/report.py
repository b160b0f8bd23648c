"""`esc eval`: compare the learning curves of runs of one task, with bootstrap intervals.

Each run artifact (made by ``esc finetune``) holds ``curves.csv``: one row per seed per
evaluation (``seed, step, success_rate, mean_return``). Runs are grouped by their method;
a run of one of our ablations (a non-default ``ABLATIONS`` hyperparameter) is its own
group, labelled ``method[name=value]``, so it is compared with Algorithm 2 like a
baseline. Two different run artifacts of one group are pooled (their seeds are joined, in
seed order) when they are the same experiment on different seeds. For every method the
seeds form a matrix ``success (seeds, evals)``; its mean over seeds is the curve.
:mod:`esc_cli.analysis.stats` gives the 95% bootstrap intervals over seeds (SciPy, BCa
where defined) of the curve, the final success, the AUC and their IQMs, and the
probability of improvement of dqn-embodied over each baseline; verdicts need
``min_seeds`` seeds per method.

The report artifact holds ``curves.png``, ``profiles.png``, ``curves.csv``,
``summary.json`` and ``summary.md``. :func:`summary_markdown` turns a ``summary.json`` dict
back into the markdown (table and sentences), so the pipeline can print it.
"""

from __future__ import annotations

import csv
import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from esc_cli.analysis import stats
from esc_cli.analysis.claims import paper_claims
from esc_cli.analysis.reportmd import summary_markdown
from esc_cli.analysis.reportplots import plot_curves, plot_profiles
from esc_cli.analysis.runlabels import (
    CONFIDENCE,
    METHOD,
    RANDOM,
    is_ours,
    method_sort_key,
    run_label,
    shared_options,
    task_description,
    task_name,
)
from esc_cli.analysis.verdicts import compare, comparisons, on_the_floor
from esc_cli.base.artifacts import Artifact, ArtifactWriter, EscError, open_artifact

RUN_COLUMNS = ("seed", "step", "success_rate", "mean_return")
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


@dataclass
class MethodCurves:
    """All seeds of one method: success[i, j] is seed ``seeds[i]`` at step ``steps[j]``."""

    method: str
    runs: list[Artifact]
    seeds: np.ndarray  # (n_seeds,) int64
    steps: np.ndarray  # (n_evals,) int64, increasing
    success: np.ndarray  # (n_seeds, n_evals) float64 in 0..1
    stats: dict = field(default_factory=dict)


# -- reading the runs ----------------------------------------------------------------------
def read_run_curves(run: Artifact, name: str = "curves.csv"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run's curves file as (seeds (n,), steps (e,), success (n, e)), every value checked."""
    path = run.path / name
    if not path.is_file():
        raise EscError(f"{run.path}: has no {name}; the run artifact is damaged")
    run.check_hash(name)
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        missing = [c for c in RUN_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise EscError(f"{path}: lacks the column(s) {', '.join(missing)}; "
                           f"expected {', '.join(RUN_COLUMNS)}")
        table: dict[int, dict[int, float]] = {}  # seed -> step -> success rate
        for line, row in enumerate(reader, start=2):
            try:
                seed, step = int(row["seed"]), int(row["step"])
                success = float(row["success_rate"])
            except (TypeError, ValueError):
                raise EscError(f"{path}:{line}: seed and step must be integers and "
                               "success_rate a number") from None
            if not (math.isfinite(success) and 0.0 <= success <= 1.0):
                raise EscError(f"{path}:{line}: success_rate {row['success_rate']} is not in 0..1")
            if step < 0:
                raise EscError(f"{path}:{line}: step {step} is negative")
            if step in table.setdefault(seed, {}):
                raise EscError(f"{path}:{line}: seed {seed} has step {step} twice")
            table[seed][step] = success
    if not table:
        raise EscError(f"{path}: has no evaluations; the run holds no curve to compare")
    seeds = sorted(table)
    steps = sorted(table[seeds[0]])
    for seed in seeds:
        if sorted(table[seed]) != steps:
            raise EscError(f"{path}: seed {seed} was evaluated at other steps than seed "
                           f"{seeds[0]}; every seed of a run needs the same evaluation steps")
    success = np.array([[table[s][t] for t in steps] for s in seeds], dtype=np.float64)
    return np.array(seeds, dtype=np.int64), np.array(steps, dtype=np.int64), success


def _pooling_key(run: Artifact) -> str:
    """What two runs of one method must share to be pooled: config but the seeds, inputs."""
    config = {k: v for k, v in run.config.items() if "seed" not in k}
    inputs = {k: ref.get("id") for k, ref in run.inputs.items()}
    return json.dumps({"config": config, "inputs": inputs}, sort_keys=True, default=str)


def load_runs(paths: list[Path], eps: float | None = None
              ) -> tuple[str, dict[str, MethodCurves]]:
    """Open and check the run artifacts; returns the task and each method's pooled seeds.

    ``eps``: read each run's curve scored at that epsilon (None: each run's first)."""
    if not paths:
        raise EscError("no runs given; pass one or more run artifacts: esc eval --runs RUN ...")
    runs: list[Artifact] = []
    seen: dict[str, Path] = {}
    for path in paths:
        run = open_artifact(path, kind="run")
        if run.id in seen:
            raise EscError(f"{path}: is the same run ({run.id[:12]}) as {seen[run.id]}; "
                           "pass each run once")
        seen[run.id] = path
        if not isinstance(run.config.get("method"), str):
            raise EscError(f"{path}: the run's config has no 'method'; the artifact is damaged")
        if not isinstance(run.config.get("task"), str | dict):
            raise EscError(f"{path}: the run's config has no 'task'; the artifact is damaged")
        runs.append(run)
    tasks = sorted({task_description(run.config) for run in runs})
    if len(tasks) > 1:
        by_task = "; ".join(
            f"{t}: {', '.join(str(r.path) for r in runs if task_description(r.config) == t)}"
            for t in tasks
        )
        raise EscError(f"the runs are of {len(tasks)} different tasks ({by_task}); "
                       "eval compares the runs of one task")
    curve_files = {run.id: curve_file(run, eps) for run in runs}
    scored = {eval_epsilon(run, eps) for run in runs} - {None}
    if len(scored) > 1:
        by_eps = "; ".join(
            f"{e:g}: {', '.join(str(r.path) for r in runs if eval_epsilon(r, eps) == e)}"
            for e in sorted(scored))
        raise EscError(f"the runs were scored with different --eval-epsilon ({by_eps}); "
                       "compare runs evaluated by the same policy, or pick one with "
                       "esc eval --eval-epsilon E where each run was scored at E")
    shared = shared_options(runs)
    methods: dict[str, MethodCurves] = {}
    for run in sorted(runs, key=lambda r: r.id):  # pooled seeds in an order that is fixed
        seeds, steps, success = read_run_curves(run, curve_files[run.id])
        method = run_label(run.config, shared)
        if method not in methods:
            methods[method] = MethodCurves(method, [run], seeds, steps, success)
            continue
        pooled = methods[method]
        first = pooled.runs[0]
        if _pooling_key(run) != _pooling_key(first):
            raise EscError(f"{run.path} and {first.path}: two {method} runs with different "
                           "configs or inputs; pass one of them (only seeds may differ)")
        common = sorted(set(seeds.tolist()) & set(pooled.seeds.tolist()))
        if common:
            raise EscError(f"{run.path} and {first.path}: both hold {method} seed {common[0]}; "
                           "pool only runs of disjoint seeds")
        if not np.array_equal(steps, pooled.steps):
            raise EscError(f"{run.path} and {first.path}: {method} runs evaluated at different "
                           "steps; pooled runs need the same evaluation steps")
        pooled.runs.append(run)
        pooled.seeds = np.concatenate([pooled.seeds, seeds])
        pooled.success = np.concatenate([pooled.success, success])
    for pooled in methods.values():  # by seed: runs of seeds 0-7 and 8-15 read as one of 0-15
        order = np.argsort(pooled.seeds, kind="stable")
        pooled.seeds, pooled.success = pooled.seeds[order], pooled.success[order]
    task = task_name(runs[0].config)
    return task, {m: methods[m] for m in sorted(methods, key=method_sort_key)}


# -- statistics ----------------------------------------------------------------------------
def method_rng(seed: int, method: str) -> np.random.Generator:
    """Each method's (and statistic's) own stream, so adding a run of another method
    changes no number."""
    return np.random.default_rng([seed, zlib.crc32(method.encode())])


def steps_to_threshold(steps: np.ndarray, mean: np.ndarray, threshold: float) -> int | None:
    """The first evaluation step where the mean success over seeds is >= threshold."""
    reached = np.flatnonzero(mean >= threshold)
    return int(steps[reached[0]]) if reached.size else None


def run_epsilons(run: Artifact) -> tuple[float, ...]:
    """The epsilons that scored the run, curves.csv's first (absent from its config: 0)."""
    eps = run.config.get("eval_epsilon", 0.0)
    return tuple(float(e) for e in eps) if isinstance(eps, list) else (float(eps),)


def eval_epsilon(run: Artifact, eps: float | None = None) -> float | None:
    """The epsilon of the curve read from the run: ``eps`` if given, else its first; None
    for ``random``, whose uniform policy is the same at every epsilon."""
    if run.config.get("method") == RANDOM:
        return None
    return run_epsilons(run)[0] if eps is None else eps


def curve_file(run: Artifact, eps: float | None) -> str:
    """The run's curves file scored at ``eps`` (None: its first, curves.csv); EscError if the
    run was not scored there."""
    if eps is None or run.config.get("method") == RANDOM:
        return "curves.csv"
    epsilons = run_epsilons(run)
    if eps not in epsilons:
        raise EscError(f"{run.path}: was scored at --eval-epsilon "
                       f"{','.join(f'{e:g}' for e in epsilons)}, not at {eps:g}; pass runs "
                       "scored there, or another --eval-epsilon")
    return "curves.csv" if eps == epsilons[0] else f"curves-eps{eps:g}.csv"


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
    if existing is not None:
        return existing, True
    method_summaries = {m: summarize_method(c, config) for m, c in methods.items()}
    if METHOD in method_summaries:
        method_summaries[METHOD]["prob_improvement"] = improvement(methods, config)
    against_random(methods, method_summaries, config)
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
    partial = writer.begin()
    rows = write_curves_csv(partial / "curves.csv", methods)
    plot_curves(partial / "curves.png", task, methods, config.threshold)
    plot_profiles(partial / "profiles.png", task, methods)
    (partial / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (partial / "summary.md").write_text(summary_markdown(summary))
    writer.metrics = {"task": task, "methods": len(methods)}
    for method, s in method_summaries.items():
        writer.metrics[f"{method}.final_success"] = s["final_success"]
        writer.metrics[f"{method}.auc"] = s["auc"]
    writer.shapes = {"curves.csv": [rows, len(CURVE_COLUMNS)]}
    writer.dtypes = {"curves.csv": "csv"}
    return writer.commit(), False
