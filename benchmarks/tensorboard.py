"""The cost of finetune's TensorBoard logging: the same run with and without it, side by side.

    python benchmarks/tensorboard.py [--seeds 16] [--steps 2000] [--pairs 2] [--method dqn]

Runs ``esc finetune`` (the stage itself, artifact written; put-near with its defaults, one
torch thread) with logging on and off in pairs, A/B then B/A (``--pairs`` pairs, after one
uncounted warm-up run, as the first run of a process is slower), each into its own fresh
directory, and reports each run's env steps/s (the manifest's
``env_steps_per_s``: every seed's steps over the training time, evaluations left out),
the on/off ratio of each pair and of the totals, and, measured inside the logged runs, the
seconds spent in the logging calls themselves (a direct, noise-free share of the training
time; tensorboardX's background writer thread is not in it, but is in the A/B ratio).
The goal: logging costs under 3 % of finetune's steps/s. On a shared machine the A/B
ratio swings by a few percent either way from run to run; the direct share does not.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from esc_cli.base.device import torch_threads
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.runlog import RunLog


class Timed:
    """Wraps RunLog's two callbacks and adds up the seconds spent in them."""

    def __init__(self):
        self.seconds = 0.0
        self.plain = (RunLog.on_step, RunLog.on_eval)

    def __enter__(self):
        on_step, on_eval = self.plain

        def timed(fn):
            def wrapper(*args, **kwargs):
                t0 = time.perf_counter()
                try:
                    return fn(*args, **kwargs)
                finally:
                    self.seconds += time.perf_counter() - t0
            return wrapper

        RunLog.on_step, RunLog.on_eval = timed(on_step), timed(on_eval)
        return self

    def __exit__(self, *exc):
        RunLog.on_step, RunLog.on_eval = self.plain


def one_run(args, tensorboard: bool, out: Path) -> dict:
    config = ft.FinetuneConfig(task="put-near", method=args.method, seeds=args.seeds,
                               steps=args.steps, eval_every=args.eval_every,
                               eval_episodes=args.eval_episodes)
    with Timed() as timer, torch_threads(1):
        run, _ = ft.finetune(config, args.set, out=out, quiet=True, tensorboard=tensorboard)
    m = run.metrics
    train_seconds = m["seconds"] - m["eval_seconds"]
    return {"tensorboard": tensorboard, "env_steps_per_s": m["env_steps_per_s"],
            "train_seconds": round(train_seconds, 3),
            "logging_seconds": round(timer.seconds, 4),
            "logging_share": round(timer.seconds / train_seconds, 5)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--method", default="dqn")
    parser.add_argument("--set", default=None, help="a set artifact, for methods that need one")
    args = parser.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        one_run(args, False, Path(tmp) / "warm-up")  # not counted: the first run of a process
        for pair in range(args.pairs):  # A/B, B/A, ...: a drift in load hits both alike
            for tensorboard in (True, False) if pair % 2 == 0 else (False, True):
                row = one_run(args, tensorboard, Path(tmp) / f"{pair}-{tensorboard}")
                runs.append(row)
                print(json.dumps(row), flush=True)
    on = [r for r in runs if r["tensorboard"]]
    off = [r for r in runs if not r["tensorboard"]]
    steps = args.seeds * args.steps
    total_on = len(on) * steps / sum(r["train_seconds"] for r in on)
    total_off = len(off) * steps / sum(r["train_seconds"] for r in off)
    print(json.dumps({
        "method": args.method, "seeds": args.seeds, "steps": args.steps,
        "pair_ratios_on_over_off": [round(a["env_steps_per_s"] / b["env_steps_per_s"], 4)
                                    for a, b in zip(on, off, strict=True)],
        "logging_seconds_on": round(sum(r["logging_seconds"] for r in on), 4),
        "logging_seconds_off": round(sum(r["logging_seconds"] for r in off), 4),
        "total_steps_per_s_on": round(total_on, 1), "total_steps_per_s_off": round(total_off, 1),
        "ratio_on_over_off": round(total_on / total_off, 4),
        "logging_share_of_training_time": round(
            sum(r["logging_seconds"] for r in on) / sum(r["train_seconds"] for r in on), 5),
    }), flush=True)


if __name__ == "__main__":
    main()
