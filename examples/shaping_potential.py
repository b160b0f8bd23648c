"""The potential of a ``dqn-embodied --hp v_role=shaping`` run, on the views its final policy
visits: Phi(x), max_a Q(x, a), Q + Phi, and the task's return-to-go actually observed.

    python examples/shaping_potential.py RUN --set SET [--episodes 30] [--seed 0]
    python examples/shaping_potential.py DQN_RUN [--episodes 30] [--seed 0]

A ``dqn`` run (no ``--set``) is measured the same way with Phi = 0: its Q's own bias
against the observed return-to-go, the reference a shaped run's bias is read against
(``argmax_v_differs`` and the prototype counts are then null).

With ``v_role=shaping`` Q learns DQN's target plus F = gamma^K Phi(x_{t+K}) - Phi(x_t),
Phi(x) = max_a V_proj(Pi(x, a)), so Q learns Q* - Phi and Q + Phi should approximate the
task's value, which V_proj learns too (over prototypes). RUN is a finished run with its
weights; SET the set it was trained with. Each seed plays N fresh episodes (env seeds of
their own, not training's nor evaluation's), epsilon-greedy at 0.05 as evaluation does.
Per seed it prints, over the visited views x_t (one per step):

- ``phi``, ``max_q``, ``q_plus_phi``, ``return_to_go`` (sum_k 0.99^k r_{t+k}): mean/min/max;
- ``error_q_plus_phi`` / ``error_phi``: mean of (estimate - return_to_go), and its mean |.|;
- ``argmax_v_differs``: the share of views where argmax_a V_proj(Pi(x, a)) is not
  argmax_a Q(x, a) (Q + Phi has Q's argmax: Phi does not depend on the action);
- ``prototypes_taken`` / ``prototypes_all_pairs``: distinct prototypes Pi(x_t, a_t) of the
  actions taken, and of all 6 pairs of the visited views (of ``prototypes_total``).

V_proj is the run's saved (online) net: the target net that gave Phi in training is not
saved; it lagged the online one by at most ``target_network_frequency`` steps.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from esc_cli.base.device import torch_threads
from esc_cli.base.seeding import EXAMPLE_EXPLORE, EXAMPLE_RESET, seed_rng, stream_seed
from esc_cli.envs import TaskEnv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from greedy_actions import load_runner  # noqa: E402 (examples/, next to this one)

EVAL_EPSILON = 0.05


def has_potential(runner) -> bool:
    """Whether the run is shaped (dqn-embodied); a dqn run is read with Phi = 0."""
    return runner.config.method != "dqn"


def shaping_runner(run_path: Path, set_path: Path | None):
    """greedy_actions' Runner (Q holds the run's weights), its V_proj (and target) too; a
    dqn run's Runner as it is (it has no potential)."""
    runner = load_runner(run_path, set_path)
    if not has_potential(runner):
        return runner
    if runner.config.method != "dqn-embodied" or runner.hyper.v_input != "prototype":
        raise SystemExit(f"error: {run_path}: needs a dqn-embodied run with V_proj over "
                         "prototypes")
    weights = load_file(str(run_path / "model.safetensors"))
    runner.agent.v.load_state_dict({k[len("v_proj."):]: v for k, v in weights.items()
                                    if k.startswith("v_proj.")})
    runner.agent.v.weights_changed()
    runner.agent.sync_targets()  # Phi reads v_target: now the saved V_proj
    return runner


@torch.no_grad()
def evaluate_views(runner, obs: np.ndarray, texts: list[str]) -> dict[str, np.ndarray]:
    """Q, Phi and V_proj's argmax at every seed's current view; obs (N, 7, 7, 3)."""
    agent = runner.agent
    obs_ids = torch.from_numpy(runner.views.ids(obs))  # (N,)
    text_ids = torch.from_numpy(runner._text_ids(texts))  # (N,)
    q = agent.q(agent.inputs(None, obs_ids[:, None], text_ids[:, None]))[:, 0]  # (N, 6)
    if not has_potential(runner):  # Phi = 0, no prototypes
        n = q.shape[0]
        return {"q": q.numpy(), "phi": np.zeros(n, np.float32), "v_argmax": np.full(n, -1),
                "keys": np.full((n, 6), -1)}
    keys = agent.v_keys(obs_ids)  # (N, 6): prototype of Pi(x, a) for each action
    phi = agent.potential(keys[:, None, :])[:, 0]  # (N,)
    v = agent.v_target_of_proto(keys)  # (N, 6): V_proj(Pi(x, a))
    return {"q": q.numpy(), "phi": phi.numpy(), "v_argmax": v.argmax(-1).numpy(),
            "keys": keys.numpy()}


def play(runner, episodes: int, seed: int) -> list[dict]:
    """Every seed's episodes, side by side; per seed its per-view arrays and successes."""
    n = len(runner.seeds)
    rngs = [seed_rng(s, EXAMPLE_EXPLORE, seed) for s in runner.seeds]  # exploration coins
    cols = ("phi", "max_q", "return_to_go", "v_differs", "taken", "all_pairs")
    per_seed = [{c: [] for c in cols} | {"success": []} for _ in range(n)]
    for j in range(episodes):
        envs = [TaskEnv(runner.spec) for _ in range(n)]
        first = [env.reset(seed=stream_seed(s, EXAMPLE_RESET, seed, j))
                 for env, s in zip(envs, runner.seeds, strict=True)]
        obs = np.stack([view for view, _ in first])  # (N, 7, 7, 3)
        texts = [text for _, text in first]
        active = np.ones(n, bool)
        rewards: list[list[float]] = [[] for _ in range(n)]
        while active.any():
            out = evaluate_views(runner, obs, texts)
            greedy = out["q"].argmax(-1)  # (N,)
            for i in np.flatnonzero(active):
                rng = rngs[i]
                action = int(rng.integers(0, 6)) if rng.random() < EVAL_EPSILON \
                    else int(greedy[i])
                row = per_seed[i]
                row["phi"].append(out["phi"][i])
                row["max_q"].append(out["q"][i].max())
                row["v_differs"].append(out["v_argmax"][i] != greedy[i])
                row["taken"].append(out["keys"][i, action])
                row["all_pairs"].extend(out["keys"][i].tolist())
                view, text, reward, term, trunc, info = envs[i].step(action)
                rewards[i].append(reward)
                obs[i], texts[i] = view, text
                if term or trunc:
                    active[i] = False
                    row["success"].append(float(info["success"]))
                    row["return_to_go"].extend(return_to_go(rewards[i], runner.hyper.gamma))
    return per_seed


def return_to_go(rewards: list[float], gamma: float) -> list[float]:
    """sum_k gamma^k r_{t+k} for every step t of one episode (T,) -> (T,)."""
    out, g = [], 0.0
    for r in reversed(rewards):
        g = r + gamma * g
        out.append(g)
    return out[::-1]


def spread(values: np.ndarray) -> dict[str, float]:
    return {"mean": round(float(values.mean()), 3), "min": round(float(values.min()), 3),
            "max": round(float(values.max()), 3)}


def error(estimate: np.ndarray, target: np.ndarray) -> dict[str, float]:
    diff = estimate - target
    return {"bias": round(float(diff.mean()), 3), "mae": round(float(np.abs(diff).mean()), 3)}


def summarise(seed: int, row: dict, shaped: bool) -> dict:
    phi, max_q = np.array(row["phi"]), np.array(row["max_q"])  # (T,) over visited views
    ret = np.array(row["return_to_go"])  # (T,)
    return {"seed": seed, "views": len(phi), "success": round(float(np.mean(row["success"])), 3),
            "phi": spread(phi), "max_q": spread(max_q), "q_plus_phi": spread(max_q + phi),
            "return_to_go": spread(ret), "error_q_plus_phi": error(max_q + phi, ret),
            "error_phi": error(phi, ret),
            "argmax_v_differs": round(float(np.mean(row["v_differs"])), 3) if shaped else None,
            "prototypes_taken": len(set(row["taken"])) if shaped else None,
            "prototypes_all_pairs": len(set(row["all_pairs"])) if shaped else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--set", type=Path, help="the run's set (dqn-embodied)")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0, help="the episodes' stream")
    args = parser.parse_args()
    with torch_threads(1):
        runner = shaping_runner(args.run, args.set)
        rows = play(runner, args.episodes, args.seed)
    shaped = has_potential(runner)
    per_seed = [summarise(s, row, shaped) for s, row in zip(runner.seeds, rows, strict=True)]
    print(json.dumps({"run": str(args.run), "method": runner.config.method,
                      "v_role": getattr(runner.hyper, "v_role", None),
                      "episodes_per_seed": args.episodes, "eval_epsilon": EVAL_EPSILON,
                      "gamma": runner.hyper.gamma,
                      "prototypes_total": len(runner.agent.prototypes) if shaped else None,
                      "per_seed": per_seed}))


if __name__ == "__main__":
    main()
