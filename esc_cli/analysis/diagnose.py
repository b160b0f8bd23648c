"""`esc diagnose`: can this set carry value for this task? Minutes, before hours of runs.

A set helps Algorithm 2 only if its prototypes group (x, a) pairs of similar task value:
V_proj can be no sharper than the grouping Pi imposes, and Q's target passes through V_proj.
Everything here is measured on the task's own transitions under a uniform random policy,
kept as one fixed replay (``replay_episodes`` episodes):

- **coverage**: distinct pairs and views, prototypes hit, pairs per prototype, and the
  median distance ||psi(x, a) - Pi(x, a)|| on the task against the same on held-out samples
  of the set's own dataset (the out-of-distribution gap);
- **value alignment**: a reference Q from tabular Q-learning over states, iterated to
  convergence on the replay; each transition's value is its one-step target under it,
  r + gamma * max_a' Q*(x', a'), whose mean over a pair's transitions is Q*(x, a).
  ``value_r2_prototype`` / ``value_r2_pair`` is the share of that value's variance over the
  replay explained by grouping transitions by prototype / by pair (between-group variance
  over total, one-way ANOVA's eta squared);
- **offline Algorithm 2**: Q a table over states, V_proj a table over groups, iterated with
  exactly Algorithm 2's two targets (:mod:`esc_cli.methods.dqn_embodied`, both from the previous
  iteration's tables) on the replay, then greedy success on ``episodes`` fresh episodes;
  beside three controls on the same replay and episodes: tabular Q-learning alone, V_proj
  over random groups (as many as prototypes hit), and V_proj over one group per pair.

A *state* is the view with its text; on the built-in tasks the text is read from the view,
so states are views. Pi uses the view alone, as in finetune, computed by the same
:class:`~esc_cli.rl.tables.ViewTable` feature in the same blocks, so Pi here is
finetune's Pi.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from esc_cli.analysis.offline import (
    SHAPING_SWEEPS,
    FixedReplay,
    Tabular,
    collect_replay,
    explained_share,
    greedy_success,
    shaping_offline,
    split_offline,
)
from esc_cli.base.artifacts import Artifact, EscError, input_paths, open_artifact
from esc_cli.base.console import progress
from esc_cli.base.device import torch_threads
from esc_cli.base.seeding import OFFLINE, OFFLINE_INIT, OFFLINE_SPLIT, stream_seed
from esc_cli.base.writer import ArtifactWriter
from esc_cli.envs import TaskSpec, resolve_task
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.rl.tables import ViewTable, sf_projector

RESULT_FILE = "diagnosis.json"
REPORT_FILE = "diagnosis.md"
POLICIES = ("embodied", "q", "random_groups", "identity")  # offline_success_<name>
SHAPING_POLICIES = ("q", "shaping", "return_shaping", "oracle_shaping")  # ..._<name>_k<sweeps>


@dataclass(frozen=True)
class DiagnoseConfig:
    task: str
    episodes: int = 400  # fresh greedy episodes per offline policy
    replay_episodes: int = 2000  # uniform-random episodes of the fixed replay
    seed: int = 0
    room_size: int | None = None
    boxes: int | None = None
    max_episode_steps: int | None = None
    gamma: float = 0.99  # the downstream discount (finetune's default)
    # sweeps of the tabular iterations at most: tabular Q-learning converges in ~100 on
    # put-near; Algorithm 2 over coarse groups can settle into an oscillation of greedy
    # actions instead (measured: the same amplitude from sweep ~300 to 1,500), so it stops
    # here and the manifest says it did not converge
    max_iterations: int = 500
    q_max_iterations: int = 20_000  # tabular Q-learning is a gamma-contraction: it converges
    tol: float = 1e-5  # stop when no table entry moves by more than this
    pretrain_samples: int = 20_000  # held-out dataset samples for distance_median_pretrain

    def validate(self) -> None:
        for name in ("episodes", "replay_episodes", "max_iterations", "q_max_iterations",
                     "pretrain_samples"):
            if getattr(self, name) < 1:
                raise EscError(f"--{name.replace('_', '-')} {getattr(self, name)}: must be at "
                               "least 1")
        if self.seed < 0:
            raise EscError(f"--seed {self.seed}: must be 0 or more")
        if not 0 <= self.gamma < 1:
            raise EscError(f"--gamma {self.gamma}: must be in [0, 1)")
        if not self.tol > 0:
            raise EscError(f"--tol {self.tol}: must be positive")


# -- coverage ------------------------------------------------------------------------------
def pretrain_distance(set_art: Artifact, sf_net, projection, samples: int) -> float | None:
    """Median ||psi(x, a) - Pi(x, a)|| over the distinct pairs of up to ``samples`` samples
    held out from the sf's training (its --holdout rows, spread over every domain), or None
    when the set's dataset is not found."""
    from esc_cli.base.data import open_dataset
    from esc_cli.pretrain.embodied_set import distinct
    from esc_cli.pretrain.vae import dataset_layout, eval_ranges, read_ranges

    sf_art = set_art.input_artifact("sf")
    ref = sf_art.inputs.get("dataset")
    if ref is None or not input_paths(sf_art.path, ref):
        return None  # the dataset is elsewhere: the gap is not measured (a damaged one is refused)
    dataset = sf_art.input_artifact("dataset")
    n_domains, _, _, heldout = dataset_layout(dataset, float(sf_art.config["holdout"]))
    per_domain = -(-samples // n_domains)
    held = read_ranges(open_dataset(dataset), eval_ranges(heldout, per_domain),
                       ("obs", "action"))
    _, obs, action, _ = distinct(held)
    with torch.no_grad():
        psi = sf_net.psi(torch.from_numpy(obs), torch.from_numpy(action).long())  # (U, d)
        _, sq_dist = projection.nearest_index(psi)
    return float(sq_dist.sqrt().median())


def coverage(replay: FixedReplay, prototypes: torch.Tensor) -> dict:
    """Coverage of the set by the replay's distinct pairs."""
    pair = np.unique(replay.pair())  # distinct (state, action) pairs taken
    state, action = pair // N_ACTIONS, pair % N_ACTIONS
    view_rows = replay.state_view[state]
    protos = replay.views.values["protos"][view_rows, action].numpy()  # (P,) Pi(x, a)
    psi = replay.views.values["psi"][view_rows, action]  # (P, d)
    distance = (psi - prototypes[protos]).norm(dim=1)  # (P,)
    per_proto = np.bincount(protos)
    per_proto = per_proto[per_proto > 0]
    return {
        "pairs": int(len(pair)),
        "views": int(len(np.unique(replay.state_view[replay.state]))),
        "transitions": int(len(replay.state)),
        "prototypes_hit": int(len(per_proto)),
        "k": int(len(prototypes)),
        "pairs_per_prototype_median": float(np.median(per_proto)),
        "pairs_per_prototype_max": int(per_proto.max()),
        "distance_median_task": float(distance.median()),
    }


# -- the verdict ---------------------------------------------------------------------------
def differs(p1: float, p2: float, n: int) -> bool:
    """Two success rates over n episodes each differ at 95 % (two-proportion z-test)."""
    pooled = (p1 + p2) / 2
    se = (pooled * (1 - pooled) * 2 / n) ** 0.5
    return abs(p1 - p2) > 1.96 * se if se > 0 else p1 != p2


def verdict(m: dict, episodes: int) -> str:
    """One plain sentence: can this set carry value for this task, against the controls."""
    emb, rnd = m["offline_success_embodied"], m["offline_success_random_groups"]
    ident, q = m["offline_success_identity"], m["offline_success_q"]
    top = max(ident, q)
    if not differs(top, rnd, episodes) and not differs(top, emb, episodes):
        return (f"The test cannot tell: on this replay even one group per pair ({ident:.2f}) "
                f"and tabular Q ({q:.2f}) do no better than random groups ({rnd:.2f}); "
                "collect more --replay-episodes.")
    above_random = emb > rnd and differs(emb, rnd, episodes)
    below_top = emb < top and differs(emb, top, episodes)
    if above_random and not below_top:
        return (f"This set can carry value for this task: offline Algorithm 2 on it reaches "
                f"{emb:.2f}, as well as one group per pair ({ident:.2f}) and tabular Q "
                f"({q:.2f}), and above random groups ({rnd:.2f}).")
    if above_random:
        return (f"This set carries some value for this task: offline Algorithm 2 on it "
                f"reaches {emb:.2f}, above random groups ({rnd:.2f}) but below one group "
                f"per pair ({ident:.2f}) and tabular Q ({q:.2f}).")
    return (f"This set cannot carry value for this task: offline Algorithm 2 on it reaches "
            f"{emb:.2f}, no better than random groups of the same number ({rnd:.2f}), "
            f"against {ident:.2f} with one group per pair and {q:.2f} for tabular Q.")


MD_ROWS = (
    ("pairs", "distinct (x, a) pairs in the replay"),
    ("prototypes_hit", "prototypes hit (of k)"),
    ("pairs_per_prototype_median", "pairs per prototype, median"),
    ("pairs_per_prototype_max", "pairs per prototype, max"),
    ("distance_median_task", "median ||psi - Pi|| on the task"),
    ("distance_median_pretrain", "median ||psi - Pi|| on held-out pre-training samples"),
    ("value_r2_prototype", "value variance explained by prototype"),
    ("value_r2_pair", "value variance explained by (x, a)"),
    ("offline_success_embodied", "offline Algorithm 2 on this set"),
    ("offline_success_q", "tabular Q-learning (no V_proj)"),
    ("offline_success_random_groups", "V_proj over random groups"),
    ("offline_success_identity", "V_proj over one group per pair"),
    ("random_policy_success", "the uniform-random policy (the replay's episodes)"),
    ("fb_zero_shot", "FB's zero-shot pi_z, z from the replay's first 20 rewarded episodes"),
    ("fb_zero_shot_rewarded_episodes", "rewarded episodes z was inferred from"),
    *((f"offline_success_{name}_k{k}", f"{label}, {k} sweeps")
      for k in SHAPING_SWEEPS for name, label in (
          ("q", "tabular Q-iteration, unshaped"),
          ("shaping", "shaped by the set's V_proj (ours)"),
          ("return_shaping", "shaped by the set's mean returns (ours, v_target=return)"),
          ("oracle_shaping", "shaped by the oracle potential over the set (ceiling)"))),
    ("offline_success_split", "Algorithm 2, each prototype split at its V_proj targets' "
     "median (ours)"),
    ("offline_success_split_random", "Algorithm 2, each prototype split at random"),
    ("offline_success_split_oracle", "Algorithm 2, each prototype split at Q*'s median "
     "(ceiling)"),
    ("value_r2_split", "value variance explained by the split prototypes"),
    ("value_r2_split_random", "value variance explained by the random split"),
    ("value_r2_split_oracle", "value variance explained by the oracle split"),
)


def markdown(result: dict) -> str:
    m, c = result["metrics"], result["config"]
    lines = [f"# Diagnosis: set {result['set_id'][:12]} on {c['task']}", "",
             f"{m['transitions']:,} random-policy transitions ({c['replay_episodes']} episodes) "
             f"as a fixed replay; greedy success over {c['episodes']} fresh episodes.", "",
             "| metric | value |", "|---|---:|"]
    for key, label in MD_ROWS:
        if key not in m:  # a diagnosis made before the row existed
            continue
        value = m[key]
        if key == "prototypes_hit":
            text = f"{value:,} of {m['k']:,}"
        elif value is None:
            text = "n/a (dataset not found)"
        elif isinstance(value, float):
            text = f"{value:.3f}"
        else:
            text = f"{value:,}"
        lines.append(f"| {label} (`{key}`) | {text} |")
    return "\n".join([*lines, "", result["verdict"], ""])


# -- the stage -----------------------------------------------------------------------------
def read_report(artifact: Artifact) -> str:
    return (artifact.path / REPORT_FILE).read_text()


def open_inputs(set_path: Path) -> tuple[Artifact, Artifact, Artifact]:
    """The set and, through its lineage, its sf and vae (EscError if one is missing)."""
    set_art = open_artifact(set_path, kind="set")
    sf_art = set_art.input_artifact("sf")
    vae_art = set_art.input_artifact("vae") if "vae" in set_art.inputs else \
        sf_art.input_artifact("vae")
    return set_art, sf_art, vae_art


def diagnose(config: DiagnoseConfig, set_path: Path, out: Path | None = None,
             force: bool = False, quiet: bool = False, threads: int = 1,
             fb_path: Path | None = None) -> tuple[Artifact, bool]:
    """Run the stage; returns the diagnosis artifact and whether it already existed.
    ``fb_path``: an fb artifact whose zero-shot policy is scored too (``fb_zero_shot``)."""
    config.validate()
    spec = resolve_task(config.task, config.room_size, config.boxes, config.max_episode_steps)
    set_art, sf_art, vae_art = open_inputs(Path(set_path))
    inputs = {"set": set_art, "sf": sf_art, "vae": vae_art}
    if fb_path is not None:
        inputs["fb"] = open_artifact(Path(fb_path), kind="fb")
    resolved = {**asdict(config), "task_params": spec.params()}
    writer = ArtifactWriter("diagnosis", resolved, out=out, force=force, inputs=inputs,
                            runtime={"threads": threads})
    if (existing := writer.existing()) is not None:
        return existing, True
    with torch_threads(threads):
        result = _diagnose(config, spec, set_art, sf_art, quiet, inputs.get("fb"))
    writer.metrics = result["metrics"]
    partial = writer.begin()
    (partial / RESULT_FILE).write_text(json.dumps(result, indent=2) + "\n")
    (partial / REPORT_FILE).write_text(markdown(result))
    writer.extra = {"verdict": result["verdict"]}
    return writer.commit(), False


def _solve(tab, proto_groups, n_prototypes: int, metrics: dict, config: DiagnoseConfig, bar
           ) -> tuple[dict, torch.Tensor]:
    """Tabular Q-learning (the reference), the value shares explained by prototypes and by
    pairs (into ``metrics``), and offline Algorithm 2 over the prototypes and its two
    groupings of control; each solver by name, and the reference's transition values."""
    solve = bar.add_task("tabular solvers", total=4, status="q-learning")
    reference = tab.q_learning()
    values = tab.transition_values(reference.q)  # (T,)
    taken_proto = proto_groups.reshape(-1)[tab.pair]
    metrics["value_r2_prototype"] = explained_share(values, taken_proto)
    metrics["value_r2_pair"] = explained_share(values, tab.pair)
    gen = torch.Generator().manual_seed(stream_seed(config.seed, OFFLINE, OFFLINE_INIT, 0))
    n_random = metrics["prototypes_hit"]
    groupings = {
        "embodied": (proto_groups, n_prototypes),
        "random_groups": (torch.randint(0, n_random, proto_groups.shape, generator=gen),
                          n_random),
        "identity": (torch.arange(tab.n_pairs).view(-1, N_ACTIONS), tab.n_pairs),
    }
    solved = {"q": reference}
    for name, (groups, n_groups) in groupings.items():
        bar.update(solve, advance=1, status=name)
        solved[name] = tab.algorithm2(groups, n_groups)
    bar.update(solve, advance=1, status="done")
    return solved, values


def _rounded(metrics: dict, solved: dict, seconds: dict, total: float) -> dict:
    """The metrics rounded, with each solver's iterations and convergence and the times."""
    metrics = {k: round(v, 6) if isinstance(v, float) else v for k, v in metrics.items()}
    metrics["iterations"] = {name: s.iterations for name, s in solved.items()}
    metrics["converged"] = {name: s.converged for name, s in solved.items()}
    metrics["last_change"] = {name: round(s.last_change, 6) for name, s in solved.items()}
    metrics["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
    metrics["seconds_total"] = round(total, 3)
    return metrics


def _diagnose(config: DiagnoseConfig, spec: TaskSpec, set_art: Artifact, sf_art: Artifact,
              quiet: bool, fb_art: Artifact | None = None) -> dict:
    from esc_cli.pretrain.embodied_set import load_set
    from esc_cli.pretrain.projection import Projection
    from esc_cli.pretrain.sf import load_sf

    prototypes, _ = load_set(set_art)
    sf_net = load_sf(sf_art, "cpu").eval()
    projection = Projection(prototypes.float())
    views = ViewTable({"psi": sf_net, "protos": sf_projector(sf_net, projection)})
    seconds = {}
    t0 = time.perf_counter()
    with progress(quiet) as bar:
        task = bar.add_task("random replay", total=config.replay_episodes, status="")
        replay = collect_replay(spec, config.replay_episodes, config.seed, views,
                                on_episode=lambda: bar.advance(task))
        seconds["replay"] = time.perf_counter() - t0
        bar.update(task, status=f"{len(replay.state):,} transitions, {len(views):,} views")
        metrics = coverage(replay, projection.prototypes)
        metrics["random_policy_success"] = replay.successes / replay.episodes
        metrics["distance_median_pretrain"] = pretrain_distance(
            set_art, sf_net, projection, config.pretrain_samples)
        seconds["coverage"] = time.perf_counter() - t0 - seconds["replay"]

        tab = Tabular(replay, config.gamma, config.max_iterations, config.tol,
                      config.q_max_iterations)
        proto_groups = views.values["protos"][torch.from_numpy(replay.state_view)]  # (S, 6)
        solved, values = _solve(tab, proto_groups, len(prototypes), metrics, config, bar)
        reference = solved["q"]
        seconds["solve"] = time.perf_counter() - t0 - seconds["replay"] - seconds["coverage"]
        evaluate = bar.add_task("greedy episodes", total=len(POLICIES), status="")
        for name in POLICIES:
            bar.update(evaluate, status=name)
            metrics[f"offline_success_{name}"] = greedy_success(
                spec, solved[name].q, replay, config.episodes, config.seed)
            bar.advance(evaluate)
        metrics |= shaping_offline(spec, tab, replay, reference, solved["embodied"],
                                   proto_groups, config)
        split_seed = stream_seed(config.seed, OFFLINE, OFFLINE_SPLIT, 0)
        split_gen = torch.Generator().manual_seed(split_seed)
        metrics |= split_offline(spec, tab, replay, reference, values, solved["embodied"],
                                 proto_groups, len(prototypes), split_gen, config)
        if fb_art is not None:
            from esc_cli.analysis.fbzeroshot import fb_zero_shot
            from esc_cli.pretrain.fb import load_fb

            metrics |= fb_zero_shot(load_fb(fb_art), spec, replay, config.episodes,
                                    config.seed)
    seconds["evaluate"] = time.perf_counter() - t0 - sum(seconds.values())
    metrics = _rounded(metrics, solved, seconds, time.perf_counter() - t0)
    result = {"set_id": set_art.id, "config": {**asdict(config), "task_params": spec.params()},
              "metrics": metrics}
    result["verdict"] = verdict(metrics, config.episodes)
    return result
