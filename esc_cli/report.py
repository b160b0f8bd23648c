"""`esc eval`: compare the learning curves of runs of one task, with bootstrap intervals.

Each run artifact (made by ``esc finetune``) holds ``curves.csv``: one row per seed per
evaluation (``seed, step, success_rate, mean_return``). Runs are grouped by their method;
two different run artifacts of one method are pooled (their seeds are joined) when they
are the same experiment on different seeds. For every method the seeds form a matrix
``success (seeds, evals)``; its mean over seeds is the curve, and a percentile bootstrap
over seeds (resample the seeds with replacement, B times, fixed seed) gives the 95% band,
the interval of the final success and of the AUC.

The report artifact holds ``curves.png``, ``curves.csv``, ``summary.json`` and
``summary.md``. :func:`summary_markdown` turns a ``summary.json`` dict back into the
markdown (table and sentences), so the pipeline can print it.
"""

from __future__ import annotations

import csv
import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from esc_cli.artifacts import Artifact, ArtifactWriter, EscError, open_artifact

METHOD = "dqn-embodied"  # the method the sentences compare against each baseline
METHOD_ORDER = ["dqn-embodied", "dqn", "er", "dqn-vae", "dqn-no-text"]  # table and plot order
CONFIDENCE = 0.95  # two-sided percentile interval
RUN_COLUMNS = ("seed", "step", "success_rate", "mean_return")
CURVE_COLUMNS = ("method", "step", "mean", "ci_low", "ci_high", "seeds")
FILES = ("curves.png", "curves.csv", "summary.json", "summary.md")
# Run config keys that define the task: runs must agree on every one of them that is present
# (the task's name, or its resolved spec as a dict, and the task's size options).
TASK_KEYS = ("task", "task_params", "size", "room_size", "boxes", "max_steps",
             "max_episode_steps")


@dataclass(frozen=True)
class EvalConfig:
    threshold: float = 0.5  # success rate whose first crossing gives steps_to_threshold
    bootstrap_samples: int = 2000  # B, resamples of the seeds
    seed: int = 0  # seed of the bootstrap resampling

    def validate(self) -> None:
        if not (math.isfinite(self.threshold) and 0.0 <= self.threshold <= 1.0):
            raise EscError(f"--threshold {self.threshold}: must be a success rate in 0..1")
        if self.bootstrap_samples < 1:
            raise EscError(f"--bootstrap-samples {self.bootstrap_samples}: must be at least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")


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
def read_run_curves(run: Artifact) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run's curves.csv as (seeds (n,), steps (e,), success (n, e)), every value checked."""
    path = run.path / "curves.csv"
    if not path.is_file():
        raise EscError(f"{run.path}: has no curves.csv; the run artifact is damaged")
    run.check_hash("curves.csv")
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


def task_name(config: dict) -> str:
    task = config["task"]
    return task if isinstance(task, str) else str(task.get("name", task))


def task_description(config: dict) -> str:
    """The task's name and its size options as given in the run config, for messages."""
    options = [f"{k}={config[k]}" for k in TASK_KEYS[1:] if k in config]
    task = config["task"]
    if isinstance(task, dict):
        options = [f"{k}={v}" for k, v in sorted(task.items()) if k != "name"] + options
    return " ".join([task_name(config), *options])


def method_sort_key(method: str) -> tuple[int, str]:
    rank = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    return rank, method


def load_runs(paths: list[Path]) -> tuple[str, dict[str, MethodCurves]]:
    """Open and check the run artifacts; returns the task and each method's pooled seeds."""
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
    methods: dict[str, MethodCurves] = {}
    for run in sorted(runs, key=lambda r: r.id):  # pooled seeds in an order that is fixed
        seeds, steps, success = read_run_curves(run)
        method = run.config["method"]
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
    task = task_name(runs[0].config)
    return task, {m: methods[m] for m in sorted(methods, key=method_sort_key)}


# -- statistics ----------------------------------------------------------------------------
def bootstrap_seed_means(success: np.ndarray, samples: int, rng: np.random.Generator) -> np.ndarray:
    """Means over seeds of ``samples`` resamples of the seeds (rows), with replacement.

    success: (n_seeds, n_evals) -> (samples, n_evals). A resample is drawn as how often each
    seed is picked (a multinomial count), the same resample for every evaluation step.
    """
    n_seeds = success.shape[0]
    counts = rng.multinomial(n_seeds, np.full(n_seeds, 1.0 / n_seeds), size=samples)  # (B, n)
    return counts @ success / n_seeds  # (B, n_evals)


def percentile_interval(boot: np.ndarray, confidence: float = CONFIDENCE) -> tuple:
    """The percentile interval of bootstrap statistics along axis 0."""
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(boot, [tail, 100.0 - tail], axis=0)
    return low, high


def method_rng(seed: int, method: str) -> np.random.Generator:
    """Each method's own stream, so adding a run of another method changes no number."""
    return np.random.default_rng([seed, zlib.crc32(method.encode())])


def steps_to_threshold(steps: np.ndarray, mean: np.ndarray, threshold: float) -> int | None:
    """The first evaluation step where the mean success over seeds is >= threshold."""
    reached = np.flatnonzero(mean >= threshold)
    return int(steps[reached[0]]) if reached.size else None


def summarize_method(curves: MethodCurves, config: EvalConfig) -> dict:
    """Curve (mean and band per step) and the summary numbers of one method."""
    success = curves.success  # (n_seeds, n_evals)
    mean = success.mean(axis=0)  # (n_evals,)
    boot = bootstrap_seed_means(success, config.bootstrap_samples,
                                method_rng(config.seed, curves.method))  # (B, n_evals)
    low, high = percentile_interval(boot)  # (n_evals,) each
    auc_low, auc_high = percentile_interval(boot.mean(axis=1))
    curves.stats = {"mean": mean, "ci_low": low, "ci_high": high}
    return {
        "final_success": float(mean[-1]),
        "ci_low": float(low[-1]),
        "ci_high": float(high[-1]),
        "auc": float(mean.mean()),
        "auc_ci_low": float(auc_low),
        "auc_ci_high": float(auc_high),
        "steps_to_threshold": steps_to_threshold(curves.steps, mean, config.threshold),
        "seeds": int(success.shape[0]),
        "final_step": int(curves.steps[-1]),
        "evaluations": int(success.shape[1]),
        "runs": [run.id for run in curves.runs],
    }


def compare(method: dict, baseline: dict) -> str:
    """'ahead', 'behind' or 'not distinguishable' by the final-success intervals.

    Ahead or behind only when the two intervals do not overlap (touching counts as overlap);
    'too few seeds' when either side has one seed (its interval is a single point).
    """
    if method["seeds"] < 2 or baseline["seeds"] < 2:
        return "too few seeds"
    if method["ci_low"] > baseline["ci_high"]:
        return "ahead"
    if method["ci_high"] < baseline["ci_low"]:
        return "behind"
    return "not distinguishable"


def comparisons(summary: dict) -> dict[str, str]:
    """Baseline -> verdict of dqn-embodied against it (empty without dqn-embodied)."""
    methods = summary["methods"]
    if METHOD not in methods:
        return {}
    return {b: compare(methods[METHOD], s) for b, s in methods.items() if b != METHOD}


# -- markdown ------------------------------------------------------------------------------
def _interval(low: float, high: float) -> str:
    return f"[{low:.3f}, {high:.3f}]"


def markdown_table(summary: dict) -> str:
    """The summary as a markdown table, one row per method."""
    pct = round(100 * summary.get("confidence", CONFIDENCE))
    threshold = summary.get("threshold")
    rows = [
        f"| method | seeds | final success | {pct}% CI | AUC | AUC {pct}% CI "
        f"| steps to {threshold} |",
        "|---|---:|---:|---|---:|---|---:|",
    ]
    for method, s in summary["methods"].items():
        reached = "never" if s["steps_to_threshold"] is None else f"{s['steps_to_threshold']:,}"
        rows.append(
            f"| {method} | {s['seeds']} | {s['final_success']:.3f} "
            f"| {_interval(s['ci_low'], s['ci_high'])} | {s['auc']:.3f} "
            f"| {_interval(s['auc_ci_low'], s['auc_ci_high'])} | {reached} |"
        )
    return "\n".join(rows)


def comparison_sentences(summary: dict) -> list[str]:
    """One sentence per baseline: is dqn-embodied ahead, behind, or not distinguishable."""
    methods = summary["methods"]
    pct = round(100 * summary.get("confidence", CONFIDENCE))
    if METHOD not in methods:
        return [f"{METHOD} is not among the runs ({', '.join(methods)}), so it is compared "
                "with no baseline."]
    if len(methods) == 1:
        return [f"{METHOD} is the only method among the runs, so it is compared with no baseline."]
    ours = methods[METHOD]
    sentences = []
    for baseline, verdict in comparisons(summary).items():
        theirs = methods[baseline]
        numbers = (f"final success {ours['final_success']:.3f} "
                   f"{_interval(ours['ci_low'], ours['ci_high'])} against "
                   f"{theirs['final_success']:.3f} "
                   f"{_interval(theirs['ci_low'], theirs['ci_high'])}")
        apart = f"the {pct}% intervals do not overlap"
        text = {
            "ahead": f"{METHOD} is ahead of {baseline}: {numbers}; {apart}.",
            "behind": f"{METHOD} is behind {baseline}: {numbers}; {apart}.",
            "not distinguishable": f"{METHOD} is not distinguishable from {baseline}: "
                                   f"{numbers}; the {pct}% intervals overlap.",
            "too few seeds": f"{METHOD} and {baseline} cannot be compared: {numbers}, but one "
                             "of them has a single seed, so no interval.",
        }[verdict]
        sentences.append(text)
    return sentences


def summary_markdown(summary: dict) -> str:
    """summary.md: a title, the table, and the comparison sentences."""
    pct = round(100 * summary.get("confidence", CONFIDENCE))
    lines = [
        f"# {summary['task']}",
        "",
        markdown_table(summary),
        "",
        f"Final success is the mean over seeds at the last evaluation; AUC the mean success over "
        f"all evaluations; intervals are {pct}% percentile bootstrap intervals over seeds "
        f"({summary.get('bootstrap_samples')} resamples). Comparisons use the final-success "
        "intervals.",
        "",
    ]
    final_steps = {s["final_step"] for s in summary["methods"].values()}
    if len(final_steps) > 1:
        ends = ", ".join(f"{m} {s['final_step']:,}" for m, s in summary["methods"].items())
        lines += [f"Note: the methods end at different steps ({ends}).", ""]
    lines += [f"- {sentence}" for sentence in comparison_sentences(summary)]
    return "\n".join(lines) + "\n"


# -- files ---------------------------------------------------------------------------------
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


def plot_curves(path: Path, task: str, methods: dict[str, MethodCurves], threshold: float) -> None:
    """curves.png: mean success against steps per method, its bootstrap interval as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    colours = plt.get_cmap("tab10").colors
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120, layout="constrained")
    for method, curves in methods.items():
        rank = method_sort_key(method)[0]
        colour = colours[rank % len(colours)] if rank < len(METHOD_ORDER) else None
        st = curves.stats
        marker = "o" if len(curves.steps) <= 30 else None  # dots only where they can be told apart
        (line,) = ax.plot(curves.steps, st["mean"], marker=marker, markersize=3,
                          linewidth=2.2 if method == METHOD else 1.5, color=colour,
                          label=f"{method} ({len(curves.seeds)} seeds)")
        ax.fill_between(curves.steps, st["ci_low"], st["ci_high"], color=line.get_color(),
                        alpha=0.2, linewidth=0)
    ax.axhline(threshold, color="grey", linestyle="--", linewidth=1,
               label=f"threshold {threshold:g}")
    seeds = sorted({len(c.seeds) for c in methods.values()})
    seeds_text = (f"{seeds[0]} seeds" if len(seeds) == 1 else
                  f"{seeds[0]}–{seeds[-1]} seeds per method")
    pct = round(100 * CONFIDENCE)
    ax.set_title(f"{task}: success rate, mean over {seeds_text} with {pct}% bootstrap interval")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.grid(alpha=0.3)
    # below the axes, so it never hides a curve
    fig.legend(loc="outside lower center", ncol=3, fontsize=9, frameon=False)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)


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
) -> tuple[Artifact, bool]:
    """Run the stage; returns the report artifact and whether it already existed (skipped)."""
    config.validate()
    task, methods = load_runs(run_paths)
    writer = ArtifactWriter("report", asdict(config), inputs=input_names(methods), out=out,
                            force=force)
    existing = writer.existing()
    if existing is not None:
        return existing, True
    method_summaries = {m: summarize_method(c, config) for m, c in methods.items()}
    summary = {
        "task": task,
        "threshold": config.threshold,
        "confidence": CONFIDENCE,
        "bootstrap_samples": config.bootstrap_samples,
        "seed": config.seed,
        "methods": method_summaries,
    }
    summary["comparisons"] = comparisons(summary)
    partial = writer.begin()
    rows = write_curves_csv(partial / "curves.csv", methods)
    plot_curves(partial / "curves.png", task, methods, config.threshold)
    (partial / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (partial / "summary.md").write_text(summary_markdown(summary))
    writer.metrics = {"task": task, "methods": len(methods)}
    for method, s in method_summaries.items():
        writer.metrics[f"{method}.final_success"] = s["final_success"]
        writer.metrics[f"{method}.auc"] = s["auc"]
    writer.shapes = {"curves.csv": [rows, len(CURVE_COLUMNS)]}
    writer.dtypes = {"curves.csv": "csv"}
    writer.extra = {"files": list(FILES)}
    return writer.commit(), False
