"""Why a greedy policy fails: what it does when stuck, what it carries, its Q values there,
and the task events (a destroyed target box, wrong pick-ups) of every episode.

    python examples/why_stuck.py RUN [--set SET] [--episodes 50]
    python examples/why_stuck.py --random --task pickup-grey-box [--episodes 400]
    python examples/why_stuck.py --checkpoint RUN.partial/checkpoint.pt --task goal \
        --seeds 8 --seed 100          # a dqn run still training, at its last evaluation

RUN is an esc finetune artifact with its weights. Episodes are fresh (env seeds of their
own) and played with epsilon = 0 (``--eval-epsilon E`` plays epsilon-greedy instead);
``--random`` plays the uniform policy. Per episode it records:

- ``stuck``: the episode timed out after 20 steps of one action on one unchanged view
  (examples/greedy_actions.py's rule), with the action, the carried object, and the Q gap
  there: Q(stuck action) - max over the other actions, against V = max_a Q;
- ``box_destroyed`` (pickup-grey-box): the target box was toggled away (MiniGrid's
  ``Box.toggle`` replaces a box by its contents, here nothing), so the episode cannot
  succeed any more but runs on to the step limit;
- ``wrong_pickup``: the agent picked up an object that is not the target.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from esc_cli.base.device import torch_threads
from esc_cli.base.seeding import EXAMPLE_RESET, stream_seed
from esc_cli.envs import TaskEnv, resolve_task

ACTIONS = ("left", "right", "forward", "pickup", "drop", "toggle")
STUCK_TAIL = 20


def target_gone(env) -> bool:
    """pickup-grey-box: the grey box is neither on the grid nor carried."""
    target = getattr(env, "target", None)
    if target is None:
        return False
    if env.carrying is target:
        return False
    return not any(cell is target for cell in env.grid.grid)


def play(spec, episodes: int, policy, seed: int = 9) -> dict:
    """``policy(view, text) -> (action, q or None)``; the episode events and their shares."""
    rows = []
    for j in range(episodes):
        task = TaskEnv(spec)
        view, text = task.reset(seed=stream_seed(seed, EXAMPLE_RESET, j))
        env = task.env
        history, events = [], Counter()
        gap, carried, stuck_action = None, None, None
        while True:
            action, q = policy(view, text)
            before = env.carrying
            history.append((action, view.tobytes() + text.encode(), q))
            view, text, _, term, trunc, info = task.step(action)
            if env.carrying is not None and env.carrying is not before and env.carrying is not \
                    getattr(env, "target", None):
                events["wrong_pickup"] += 1
            if not events["box_destroyed"] and target_gone(env):
                events["box_destroyed"] = 1
            if term or trunc:
                tail = history[-STUCK_TAIL:]
                stuck = (trunc and not term and len(tail) == STUCK_TAIL
                         and len({(a, o) for a, o, _ in tail}) == 1)
                if stuck:
                    stuck_action = ACTIONS[tail[-1][0]]
                    carried = text.rsplit(" and I have ", 1)[-1]
                    if tail[-1][2] is not None:
                        qs = tail[-1][2]
                        others = np.delete(qs, tail[-1][0])
                        gap = {"gap": float(qs[tail[-1][0]] - others.max()),
                               "v": float(qs.max())}
                rows.append({"success": bool(info["success"]), "stuck": bool(stuck),
                             "stuck_action": stuck_action, "carried_when_stuck": carried,
                             "q_gap": gap, "steps": len(history), **events})
                break
    return summarise(rows)


def summarise(rows: list[dict]) -> dict:
    n = len(rows)
    stuck = [r for r in rows if r["stuck"]]
    gaps = [r["q_gap"] for r in stuck if r["q_gap"] is not None]
    destroyed = [r for r in rows if r.get("box_destroyed")]
    out = {
        "episodes": n,
        "success": round(sum(r["success"] for r in rows) / n, 3),
        "stuck_share": round(len(stuck) / n, 3),
        "stuck_action": dict(Counter(r["stuck_action"] for r in stuck)),
        "carried_when_stuck": dict(Counter(r["carried_when_stuck"] for r in stuck)),
        "box_destroyed_share": round(len(destroyed) / n, 3),
        "stuck_after_box_destroyed": sum(1 for r in stuck if r.get("box_destroyed")),
        "wrong_pickup_share": round(sum(1 for r in rows if r.get("wrong_pickup")) / n, 3),
        "success_when_box_intact": round(
            sum(r["success"] for r in rows if not r.get("box_destroyed"))
            / max(1, n - len(destroyed)), 3),
    }
    if gaps:
        g = np.array([x["gap"] for x in gaps])
        v = np.array([x["v"] for x in gaps])
        out["stuck_q_gap"] = {"median": round(float(np.median(g)), 5),
                              "median_over_v": round(float(np.median(g / np.maximum(
                                  np.abs(v), 1e-9))), 4),
                              "median_v": round(float(np.median(v)), 4)}
    return out


def checkpoint_runner(path: Path, task: str, seeds: int, seed: int):
    """A dqn Runner (default hyperparameters) holding a checkpoint's Q and tables."""
    from esc_cli.downstream import finetune as ft
    from esc_cli.downstream.pretrained import Pretrained
    from esc_cli.downstream.runner import Runner
    from esc_cli.methods.registry import make_hyper

    config = ft.FinetuneConfig(task=task, method="dqn", seeds=seeds, eval_episodes=1,
                               seed=seed)
    runner = Runner(config, resolve_task(task), make_hyper("dqn", {}), Pretrained())
    saved = torch.load(path, weights_only=False)
    runner.agent.load_state(saved["agent"])
    runner.views.load_state(saved["views"])
    runner.texts.load_state(saved["texts"])
    return runner


def run_policy(runner, eval_epsilon: float, seed: int):
    """The runner's seeds' greedy (or epsilon-greedy) policies, one after another."""
    rng = np.random.default_rng(seed)

    def policies():
        for i in range(len(runner.seeds)):
            def policy(view, text, i=i):
                ids = torch.from_numpy(runner.views.ids(view[None]))
                text_ids = torch.from_numpy(runner._text_ids([text]))
                x = runner.agent.inputs(None, ids.repeat(len(runner.seeds), 1),
                                        text_ids.repeat(len(runner.seeds), 1))
                with torch.no_grad():
                    q = runner.agent.q(x)[i, 0].numpy()  # (6,) seed i's Q
                if eval_epsilon and rng.random() < eval_epsilon:
                    return int(rng.integers(0, 6)), q
                return int(q.argmax()), q
            yield policy

    return runner.spec, list(policies())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, nargs="?")
    parser.add_argument("--set", type=Path, default=None)
    parser.add_argument("--random", action="store_true")
    parser.add_argument("--task", default="pickup-grey-box")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-epsilon", type=float, default=0.0)
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    with torch_threads(1):
        if args.random:
            rng = np.random.default_rng(0)
            result = play(resolve_task(args.task), args.episodes,
                          lambda view, text: (int(rng.integers(0, 6)), None))
            print(json.dumps({"policy": "random", "task": args.task, **result}))
            return
        if args.checkpoint is not None:
            runner = checkpoint_runner(args.checkpoint, args.task, args.seeds, args.seed)
        else:
            from greedy_actions import load_runner

            runner = load_runner(args.run, args.set)
        spec, policies = run_policy(runner, args.eval_epsilon, 0)
        per_seed = [play(spec, args.episodes, policy) for policy in policies]
        keys = [k for k in per_seed[0] if isinstance(per_seed[0][k], float | int)]
        pooled = {k: round(float(np.mean([s[k] for s in per_seed])), 3) for k in keys}
        for k in ("stuck_action", "carried_when_stuck"):
            pooled[k] = dict(sum((Counter(s[k]) for s in per_seed), Counter()))
        gaps = [s["stuck_q_gap"] for s in per_seed if "stuck_q_gap" in s]
        if gaps:
            pooled["stuck_q_gap_median_over_v_per_seed"] = [g["median_over_v"] for g in gaps]
        print(json.dumps({"run": str(args.run or args.checkpoint),
                          "eval_epsilon": args.eval_epsilon,
                          "seeds": len(policies), **pooled}))


if __name__ == "__main__":
    main()
