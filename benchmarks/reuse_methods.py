"""The field's reuse methods against dqn, side by side: env steps/s of one finetune run each.

    python benchmarks/reuse_methods.py [--steps 3000] [--seeds 4] [--task put-near] \
        [--set pretrained/paper/set] [--fb pretrained/paper/fb] [--prior-set SET] \
        [--arms dqn-fb e3b-vae ...]

Times, in one process and one torch thread, the training loop (evaluation excluded) of:
``dqn`` (the reference), ``dqn-fb`` on ``--fb``, dqn with E3B's bonus over the set's VAE
(``bonus_over=e3b-vae``) and over its random-weight control (``e3b-random``), and, with
``--prior-set`` (a set whose dataset is here), dqn with half of each batch from the
dataset (``prior_ratio=0.5``, ``layer_norm``) and with ExPLORe's labels (``model+rnd``).
Prints each one's env steps/s (all seeds) and its ratio to dqn's; each timing is the best
of ``--repeats`` (the machine is shared: the fastest run is the least disturbed one).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from esc_cli.base.device import torch_threads
from esc_cli.downstream import finetune as ft
from esc_cli.downstream.pretrained import open_pretrained
from esc_cli.downstream.protocol import expand
from esc_cli.downstream.runner import Runner
from esc_cli.envs import resolve_task
from esc_cli.methods.registry import make_hyper


def rate(method: str, hp: dict, args, set_path: Path | None, fb: str | None) -> float:
    """Env steps/s (all seeds) of one run's loop, evaluation excluded."""
    _, hyper = expand("field", method, None, hp)
    config = ft.FinetuneConfig(task=args.task, method=method, seeds=args.seeds,
                               steps=args.steps, eval_every=args.steps, eval_episodes=1,
                               hyper=hyper, fb=fb)
    spec = resolve_task(config.task)
    h = make_hyper(method, config.hyper)
    best = 0.0
    for _ in range(args.repeats):
        runner = Runner(config, spec, h, open_pretrained(method, set_path, h, fb))
        t0 = time.perf_counter()
        ft.train(runner)
        seconds = time.perf_counter() - t0 - runner.eval_seconds
        best = max(best, args.steps * args.seeds / seconds)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--task", default="put-near")
    parser.add_argument("--set", type=Path, default=Path("pretrained/paper/set"))
    parser.add_argument("--fb", default="pretrained/paper/fb")
    parser.add_argument("--prior-set", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--arms", nargs="+", default=None,
                        help="time only these arms (dqn, the reference, always runs)")
    args = parser.parse_args()
    arms = [("dqn", "dqn", {}, None, None),
            ("dqn-fb", "dqn-fb", {}, None, args.fb),
            ("e3b-vae", "dqn", {"bonus": 0.05, "bonus_over": "e3b-vae"}, args.set, None),
            ("e3b-random", "dqn", {"bonus": 0.05, "bonus_over": "e3b-random"}, args.set, None)]
    if args.prior_set is not None:
        arms += [("rlpd", "dqn", {"prior_ratio": 0.5, "layer_norm": True}, args.prior_set, None),
                 ("explore", "dqn", {"prior_ratio": 0.5, "layer_norm": True,
                                     "prior_reward": "model+rnd"}, args.prior_set, None)]
    if args.arms:
        arms = [arm for arm in arms if arm[0] == "dqn" or arm[0] in args.arms]
    with torch_threads(1):
        rates = {name: rate(method, hp, args, s, fb) for name, method, hp, s, fb in arms}
    out = {name: {"env_steps_per_s": round(r, 1), "ratio_to_dqn": round(r / rates["dqn"], 3)}
           for name, r in rates.items()}
    print(json.dumps({"task": args.task, "seeds": args.seeds, "steps": args.steps,
                      "rates": out}, indent=2))


if __name__ == "__main__":
    main()
