"""--backend ray against --backend local on this machine, and the paper scale on N nodes.

    python benchmarks/ray_backend.py [--seeds 32] [--steps 5000] [--workers 2]
                                     [--domains 8] [--samples-per-domain 50000]

- finetune: dqn on put-near at its defaults, ``--seeds`` seeds for ``--steps`` steps. Local:
  one process, every seed side by side (as ``esc finetune``). Ray: a local instance of
  ``--workers`` CPUs, the seeds cut into ``--workers`` groups (``--seeds-per-task``).
- collect: ``--domains`` x ``--samples-per-domain``, ``--workers`` processes against as many
  Ray tasks. Both artifacts' files are checked equal.
Wall times include everything a user waits for (Ray's start and stop too). From the Ray
run's per-group throughput, the estimate for the paper's finetune (5 methods x 100 seeds x
300k steps, groups of 16) on N nodes of C cores is printed.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

from esc_cli.downstream import finetune as ft
from esc_cli.pretrain.collect import CollectConfig, collect
from esc_cli.runners import raybackend


def timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=32)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--domains", type=int, default=8)
    parser.add_argument("--samples-per-domain", type=int, default=50_000)
    parser.add_argument("--skip-collect", action="store_true")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="esc-ray-bench-"))
    config = ft.FinetuneConfig(task="put-near", method="dqn", seeds=args.seeds,
                               steps=args.steps, eval_every=args.steps, eval_episodes=5)
    per_task = math.ceil(args.seeds / args.workers)
    (local, _), local_s = timed(lambda: ft.finetune(config, out=root / "ft-local", quiet=True,
                                                    tensorboard=False))
    [(remote, _)], ray_s = timed(lambda: raybackend.finetune_runs(
        [(config, None, root / "ft-ray")], seeds_per_task=per_task, quiet=True,
        tensorboard=False, workers=args.workers))
    same = (local.path / "curves.csv").read_text() == (remote.path / "curves.csv").read_text()
    group_rate = sum(remote.metrics["group_env_steps_per_s"]) / len(
        remote.metrics["group_env_steps_per_s"])  # env steps/s of one group of per_task seeds
    row = {"stage": "finetune", "method": "dqn", "seeds": args.seeds, "steps": args.steps,
           "workers": args.workers, "seeds_per_task": per_task,
           "local_s": round(local_s, 1), "ray_s": round(ray_s, 1),
           "speedup": round(local_s / ray_s, 2), "curves_equal": same,
           "local_env_steps_per_s": local.metrics["env_steps_per_s"],
           "ray_group_env_steps_per_s": round(group_rate, 1)}
    print(json.dumps(row), flush=True)
    # the paper's finetune: 5 methods x 100 seeds x 300k steps, groups of 16 seeds
    groups = 5 * math.ceil(100 / 16)
    group_s = 16 * 300_000 / (group_rate * 16 / per_task)  # a 16-seed group at this rate
    for nodes, cores in ((1, 2), (4, 16), (8, 16), (16, 16)):
        waves = math.ceil(groups / (nodes * cores))
        print(json.dumps({"estimate": "paper finetune", "nodes": nodes, "cores_per_node": cores,
                          "groups": groups, "waves": waves,
                          "hours": round(waves * group_s / 3600, 1)}), flush=True)
    if args.skip_collect:
        return
    cc = CollectConfig(domains=args.domains, samples_per_domain=args.samples_per_domain,
                       episode_length=100)
    (a, _), local_c = timed(lambda: collect(cc, workers=args.workers, out=root / "ds-local",
                                            quiet=True))
    (b, _), ray_c = timed(lambda: collect(cc, workers=args.workers, out=root / "ds-ray",
                                          quiet=True, backend="ray"))
    print(json.dumps({"stage": "collect", "domains": args.domains,
                      "samples_per_domain": args.samples_per_domain, "workers": args.workers,
                      "local_s": round(local_c, 1), "ray_s": round(ray_c, 1),
                      "speedup": round(local_c / ray_c, 2),
                      "files_equal": a.manifest["files"] == b.manifest["files"]}), flush=True)


if __name__ == "__main__":
    main()
