"""Wall time of `esc diagnose` (put-near, 400 greedy episodes, 2,000 replay episodes) by part,
against its 3-minute budget, and the tabular sweep against a plain per-transition loop.

    python benchmarks/diagnose.py --set SET [--episodes 400] [--replay-episodes 2000]

SET is a set artifact (the README uses a K = 10,000 set). One torch thread, as the stage
runs. The reference for the tabular solvers is the same Bellman sweep written as a Python
loop over the replay's transitions (what a first script would do); it is timed on a few
sweeps and the ratio is per sweep.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from esc_cli.analysis import diagnose as dg
from esc_cli.base.artifacts import open_artifact
from esc_cli.base.device import torch_threads
from esc_cli.envs import resolve_task
from esc_cli.pretrain.domains import N_ACTIONS
from esc_cli.pretrain.embodied_set import load_set
from esc_cli.pretrain.projection import Projection
from esc_cli.pretrain.sf import load_sf
from esc_cli.rl.tables import ViewTable, sf_projector

BUDGET_S = 180.0


def loop_sweep(replay: dg.FixedReplay, q: np.ndarray, gamma: float) -> np.ndarray:
    """One sweep of tabular Q-learning's fixed-point update, one transition at a time."""
    sums = np.zeros_like(q)
    counts = np.zeros_like(q)
    for s, a, r, s2, term in zip(replay.state, replay.action, replay.reward,
                                 replay.next_state, replay.terminated, strict=True):
        sums[s, a] += r + gamma * (1.0 - term) * q[s2].max()
        counts[s, a] += 1
    return np.where(counts > 0, sums / np.maximum(counts, 1), q)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", required=True, type=Path)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--replay-episodes", type=int, default=2000)
    parser.add_argument("--loop-sweeps", type=int, default=3)
    args = parser.parse_args()
    set_art = open_artifact(args.set, kind="set")
    config = dg.DiagnoseConfig(task="put-near", episodes=args.episodes,
                               replay_episodes=args.replay_episodes)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        art, _ = dg.diagnose(config, set_art.path, out=Path(tmp) / "d", quiet=True)
        total = time.perf_counter() - t0
    m = art.metrics
    print(f"esc diagnose, K = {m['k']:,}: {total:.1f} s wall ({total / BUDGET_S:.2f} of the "
          f"{BUDGET_S:.0f} s budget); parts {m['seconds']}; sweeps {m['iterations']}")

    with torch_threads(1):  # the solver alone, vectorised against the per-transition loop
        prototypes, _ = load_set(set_art)
        sf = load_sf(set_art.input_artifact("sf")).eval()
        views = ViewTable({"psi": sf, "protos": sf_projector(sf, Projection(prototypes))})
        replay = dg.collect_replay(resolve_task("put-near"), args.replay_episodes, 0, views)
        tab = dg.Tabular(replay, config.gamma, 50, 0.0)
        t0 = time.perf_counter()
        tab.q_learning()
        ours = (time.perf_counter() - t0) / 50
        q = np.zeros((replay.n_states, N_ACTIONS))
        t0 = time.perf_counter()
        for _ in range(args.loop_sweeps):
            q = loop_sweep(replay, q, config.gamma)
        loop = (time.perf_counter() - t0) / args.loop_sweeps
    print(f"one tabular sweep over {len(replay.state):,} transitions: {ours * 1e3:.1f} ms "
          f"vectorised, {loop * 1e3:.0f} ms as a Python loop ({loop / ours:.0f}x)")
    print(json.dumps({"k": m["k"], "total_s": round(total, 2), "parts_s": m["seconds"],
                      "budget_ratio": round(total / BUDGET_S, 3),
                      "sweep_ms": round(ours * 1e3, 2), "loop_sweep_ms": round(loop * 1e3, 1),
                      "sweep_speedup": round(loop / ours, 1)}))


if __name__ == "__main__":
    main()
