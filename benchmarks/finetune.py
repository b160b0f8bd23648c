"""Finetune's side-by-side seeds against a plain one-seed CleanRL-style DQN loop.

    python benchmarks/finetune.py [--steps 5000] [--seeds 16] [--task MiniGrid-Empty-8x8-v0]

Times, in one process and one torch thread each (``--threads`` for more), denormals flushed
to zero as ``esc finetune`` trains (:func:`esc_cli.base.device.torch_threads`):
- ``plain``: the reference, a DQN loop as CleanRL writes it (nn.Sequential MLP 147->128->128
  ->6, batch 32, numpy replay, MiniGrid's own env and view), one seed;
- ``esc 1`` and ``esc N``: esc finetune's loop (dqn-no-text with the same network, batch and
  update rate) with 1 and N seeds side by side;
for training every env step and every 4th. Env steps/s count every seed's steps; the goal
is N = 16 seeds in at most 4x the wall time of one. ``--put-near`` adds the defaults of
``esc finetune --task put-near --method dqn`` (text, MLP 2x256, batch 64, every 2nd step),
and ``--set PATH`` the same for ``dqn-embodied`` on that set (its per-view projections
cached and batched across seeds).
``--precision`` instead times ``--precision fp32`` against ``bf16`` at the put-near defaults
(dqn, and dqn-embodied with ``--set``), N seeds: env steps/s end to end, and one update
(Q's forward, backward and Adam step on one batch) alone, with ``torch.autocast`` as a third
column for the route the flag did not take.
``--text`` times the text input's two routes at the defaults of ``esc finetune --method dqn``
on ``--text-task`` (pickup-grey-box), N seeds: the first layer projecting each distinct text
once (``TextInput``, today's route) against the previous one, every row's 384 text numbers
joined to x before one matmul (reproduced by handing Q the joined tensor). Env steps/s end
to end and one update alone; the ratio is the speedup.
Evaluation is not timed (one 1-episode evaluation at the end, subtracted). Each timing is
the best of ``--repeats`` runs (the machine is shared: the fastest run is the least
disturbed one).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import time

import gymnasium as gym
import minigrid  # noqa: F401  (registers the MiniGrid ids)
import numpy as np
import torch
from torch import nn

from esc_cli.base.device import torch_threads
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.pretrained import open_pretrained
from esc_cli.downstream.runner import Runner
from esc_cli.envs import resolve_task
from esc_cli.methods.dqn import DQN as Agent
from esc_cli.methods.dqn import DQNHyper
from esc_cli.methods.dqn_embodied import EmbodiedHyper
from esc_cli.methods.registry import make_hyper


def plain_dqn(task: str, steps: int, train_frequency: int, seed: int = 0) -> float:
    """Env steps/s of a plain CleanRL-style DQN on one seed (the reference)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    env = gym.make(task)
    q = nn.Sequential(nn.Linear(147, 128), nn.ReLU(), nn.Linear(128, 128), nn.ReLU(),
                      nn.Linear(128, 6))
    target = nn.Sequential(*[type(m)(*m.weight.shape[::-1]) if isinstance(m, nn.Linear) else m
                             for m in q])
    target.load_state_dict(q.state_dict())
    opt = torch.optim.Adam(q.parameters(), lr=2.5e-4)
    size = min(100_000, steps)
    obs_buf = np.zeros((size, 147), np.float32)
    next_buf = np.zeros((size, 147), np.float32)
    act_buf = np.zeros(size, np.int64)
    rew_buf = np.zeros(size, np.float32)
    done_buf = np.zeros(size, np.float32)
    obs, _ = env.reset(seed=seed)
    x = obs["image"].reshape(-1).astype(np.float32)
    start = time.perf_counter()
    for global_step in range(steps):
        epsilon = max(1.0 - 0.95 * global_step / (0.4 * steps), 0.05)
        if random.random() < epsilon:
            action = random.randrange(6)
        else:
            with torch.no_grad():
                action = int(q(torch.from_numpy(x)).argmax())
        obs, reward, terminated, truncated, _ = env.step(action)
        next_x = obs["image"].reshape(-1).astype(np.float32)
        i = global_step % size
        obs_buf[i], next_buf[i], act_buf[i], rew_buf[i], done_buf[i] = (
            x, next_x, action, reward, terminated)
        x = next_x
        if terminated or truncated:
            obs, _ = env.reset()
            x = obs["image"].reshape(-1).astype(np.float32)
        if global_step >= 1000 and global_step % train_frequency == 0:
            idx = np.random.randint(0, min(global_step + 1, size), 32)
            with torch.no_grad():
                target_max = target(torch.from_numpy(next_buf[idx])).max(dim=1).values
                td_target = torch.from_numpy(rew_buf[idx]) + 0.99 * target_max * (
                    1 - torch.from_numpy(done_buf[idx]))
            old_val = q(torch.from_numpy(obs_buf[idx])).gather(
                1, torch.from_numpy(act_buf[idx])[:, None]).squeeze()
            loss = nn.functional.mse_loss(td_target, old_val)
            opt.zero_grad()
            loss.backward()
            opt.step()
        if global_step % 1000 == 0:
            target.load_state_dict(q.state_dict())
    return steps / (time.perf_counter() - start)


def esc_run(task: str, method: str, seeds: int, steps: int, hyper: dict,
            set_path: str | None = None, precision: str = "fp32") -> tuple[float, float]:
    """(wall seconds of training, env steps/s over all seeds) of esc finetune's loop."""
    config = ft.FinetuneConfig(task=task, method=method, seeds=seeds, steps=steps,
                               eval_every=steps, eval_episodes=1, hyper=hyper,
                               precision=precision)
    runner = Runner(config, resolve_task(task), make_hyper(method, hyper),
                       open_pretrained(method, set_path))
    _, metrics = ft.train(runner)
    seconds = metrics["seconds"] - metrics["eval_seconds"]
    return seconds, metrics["env_steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--task", default="MiniGrid-Empty-8x8-v0")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--put-near", action="store_true")
    parser.add_argument("--set", default=None, help="a set artifact: also time dqn-embodied")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--precision", action="store_true",
                        help="time fp32 against bf16 at the put-near defaults instead")
    parser.add_argument("--text", action="store_true",
                        help="time the text input projected once per text against joined")
    parser.add_argument("--text-task", default="pickup-grey-box")
    args = parser.parse_args()
    with torch_threads(args.threads):
        if args.text:
            text_cases(args)
        else:
            precision_cases(args) if args.precision else run_cases(args)


@contextlib.contextmanager
def joined_text_input():
    """The previous route: Q's input as one (N, B, 147 + 384) tensor, text joined to x."""
    projected = Agent.inputs

    def joined(self, *args):
        inputs = projected(self, *args)
        return inputs.joined() if hasattr(inputs, "joined") else inputs

    Agent.inputs = joined
    try:
        yield
    finally:
        Agent.inputs = projected


def text_cases(args: argparse.Namespace) -> None:
    row = {"task": args.text_task, "method": "dqn", "seeds": args.seeds, "steps": args.steps,
           "threads": args.threads}
    for route in ("joined", "projected"):
        with joined_text_input() if route == "joined" else contextlib.nullcontext():
            _, rate = min(esc_run(args.text_task, "dqn", args.seeds, args.steps, {})
                          for _ in range(args.repeats))
            row[f"{route}_steps_per_s"] = round(rate, 1)
            row[f"{route}_update_ms"] = round(update_ms("dqn", args.seeds, "fp32", None,
                                                        task=args.text_task), 2)
    row["end_to_end_ratio"] = round(row["projected_steps_per_s"] / row["joined_steps_per_s"], 2)
    row["update_ratio"] = round(row["joined_update_ms"] / row["projected_update_ms"], 2)
    print(json.dumps(row), flush=True)


def update_ms(method: str, seeds: int, precision: str, set_path: str | None,
              autocast: bool = False, updates: int = 100, task: str = "put-near") -> float:
    """Milliseconds of one Agent.update on a fixed replay batch (best of 3 blocks)."""
    config = ft.FinetuneConfig(task=task, method=method, seeds=seeds, steps=2000,
                               eval_every=2000, eval_episodes=1, precision=precision)
    runner = Runner(config, resolve_task(task), make_hyper(method),
                       open_pretrained(method, set_path))
    for t in range(1000):  # fill the replay with real transitions
        runner.env_step(runner.act(t))
        runner.step = t + 1
    batch = runner.sample()
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(updates):
            with torch.autocast("cpu", torch.bfloat16, enabled=autocast):
                runner.agent.update(batch)
        best = min(best, (time.perf_counter() - start) / updates * 1e3)
    return best


def precision_cases(args: argparse.Namespace) -> None:
    methods = ["dqn"] + (["dqn-embodied"] if args.set else [])
    for method in methods:
        row = {"task": "put-near", "method": method, "seeds": args.seeds, "steps": args.steps,
               "threads": args.threads}
        for precision in ("fp32", "bf16"):
            _, rate = min(esc_run("put-near", method, args.seeds, args.steps, {}, args.set,
                                  precision) for _ in range(args.repeats))
            row[f"{precision}_steps_per_s"] = round(rate, 1)
            row[f"{precision}_update_ms"] = round(update_ms(method, args.seeds, precision,
                                                            args.set), 2)
        row["autocast_update_ms"] = round(update_ms(method, args.seeds, "fp32", args.set,
                                                    autocast=True), 2)
        row["end_to_end_ratio"] = round(row["bf16_steps_per_s"] / row["fp32_steps_per_s"], 2)
        row["update_ratio"] = round(row["fp32_update_ms"] / row["bf16_update_ms"], 2)
        print(json.dumps(row), flush=True)


def run_cases(args: argparse.Namespace) -> None:
    results = []
    small = {"hidden": (128, 128), "batch_size": 32, "learning_starts": 1000}
    cases = [(args.task, "dqn-no-text", {**small, "train_frequency": f}, f) for f in (1, 4)]
    if args.put_near:
        cases.append(("put-near", "dqn", {}, DQNHyper().train_frequency))
    if args.set:
        cases.append(("put-near", "dqn-embodied", {}, EmbodiedHyper().train_frequency))
    for task, method, hyper, every in cases:
        row = {"task": task, "method": method, "train_every": every, "steps": args.steps,
               "threads": args.threads}
        if task == args.task:  # the fastest repeat of each: the least disturbed
            row["plain_steps_per_s"] = round(max(plain_dqn(task, args.steps, every)
                                                 for _ in range(args.repeats)), 1)
        one_s, one_rate = min(esc_run(task, method, 1, args.steps, hyper, args.set)
                              for _ in range(args.repeats))
        many_s, many_rate = min(esc_run(task, method, args.seeds, args.steps, hyper, args.set)
                                for _ in range(args.repeats))
        row.update({"esc_1_seed_steps_per_s": round(one_rate, 1),
                    f"esc_{args.seeds}_seeds_steps_per_s": round(many_rate, 1),
                    "esc_1_seed_s": round(one_s, 2), f"esc_{args.seeds}_seeds_s": round(many_s, 2),
                    "wall_ratio": round(many_s / one_s, 2)})
        results.append(row)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
